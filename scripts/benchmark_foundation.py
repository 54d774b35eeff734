#!/usr/bin/env python3
"""The foundation's figures in one run (`make bench`): kinematics, probe model, mock PSM rate.

Starts its own ROS master on a free loopback port and a mock PSM for the rate measurement.
Speed figures live here, never in timed unit tests.
"""
import importlib.util
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(HERE, name + ".py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mock_rate(seconds):
    port = _free_port()
    env = dict(os.environ, ROS_MASTER_URI="http://localhost:%d" % port, ROS_HOSTNAME="localhost")
    env.pop("ROS_IP", None)
    os.environ.update(ROS_MASTER_URI=env["ROS_MASTER_URI"], ROS_HOSTNAME="localhost")
    procs = [subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        time.sleep(3.0)
        procs.append(subprocess.Popen(["rosrun", "dvrk_radioguide", "mock_psm.py"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        return _load("bench_mock_rate").run(seconds=seconds)
    finally:
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(10)


def main():
    print("== kinematics")
    _load("bench_kinematics").run()
    print("== probe model and Kalman filter")
    _load("bench_probe_model").run()
    print("== mock PSM")
    mock_rate(seconds=10.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
