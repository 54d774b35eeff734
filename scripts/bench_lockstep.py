#!/usr/bin/env python3
"""Speed of the lockstep bench: simulated seconds per wall second.

Starts ``sim_stack.launch sim_time:=true lockstep:=true`` on a master of its own (``--port``),
measures the idle bench (mock PSM and simulated probe only) for ``--idle-s`` wall seconds, then
runs ``hybrid_localize.py`` in ``--mode`` for ``--steps`` decisions and prints, for the
localisation itself, simulated and wall seconds per decision (from the record's steps.csv).
Prints only: no threshold.
"""
import argparse
import glob
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=11623)
    p.add_argument("--mode", default="scan")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--idle-s", type=float, default=10.0)
    args = p.parse_args(argv)
    env = dict(os.environ, ROS_MASTER_URI="http://127.0.0.1:%d" % args.port, ROS_HOSTNAME="127.0.0.1")
    env.pop("ROS_IP", None)
    os.environ.update({"ROS_MASTER_URI": env["ROS_MASTER_URI"], "ROS_HOSTNAME": env["ROS_HOSTNAME"]})
    out = tempfile.mkdtemp(prefix="bench_lockstep_")
    stack = subprocess.Popen(["roslaunch", "-p", str(args.port), "dvrk_radioguide", "sim_stack.launch",
                              "sim_time:=true", "lockstep:=true"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    try:
        import rospy

        deadline = time.time() + 60
        while True:
            try:
                import rosgraph

                if rosgraph.Master("/bench_lockstep").is_online():
                    break
            except Exception:  # noqa: BLE001 - the master is not up yet
                pass
            if time.time() > deadline:
                raise RuntimeError("no master")
            time.sleep(0.5)
        rospy.init_node("bench_lockstep", disable_signals=True)
        while rospy.get_rostime().to_sec() == 0 or len(_participants()) < 2:
            time.sleep(0.2)
        t0, w0 = rospy.get_rostime().to_sec(), time.time()
        time.sleep(args.idle_s)
        t1, w1 = rospy.get_rostime().to_sec(), time.time()
        print("idle bench (mock PSM + probe, the arm disabled): %.1f simulated s in %.1f wall s: %.2f x real time"
              % (t1 - t0, w1 - w0, (t1 - t0) / (w1 - w0)))
        w0 = time.time()
        code = subprocess.call(["rosrun", "dvrk_radioguide", "hybrid_localize.py", "_mode:=%s" % args.mode,
                                "_auto_confirm:=true", "_record_dir:=%s" % out, "_retract_mm:=0",
                                "_max_steps:=%d" % args.steps, "_print_every:=1000"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        w1 = time.time()
        steps_csv = glob.glob(os.path.join(out, "*", "steps.csv"))
        if not steps_csv:
            raise RuntimeError("the node (exit %d) left no steps.csv in %s" % (code, out))
        from dvrk_radioguide.run.run_record import read_steps

        s = read_steps(steps_csv[0])
        sim = np.diff(s["t_decision"])
        wall = np.diff(s["wall_decision"])
        print("localisation (%s, %d decisions): %.1f ms simulated and %.1f ms wall per decision (median %.1f): "
              "%.2f x real time; the node's run %.1f wall s in all (its start-up included)"
              % (args.mode, len(s["step"]), 1e3 * sim.mean(), 1e3 * wall.mean(), 1e3 * np.median(wall),
                 sim.sum() / wall.sum(), w1 - w0))
    finally:
        stack.send_signal(signal.SIGINT)
        try:
            stack.wait(timeout=30)
        except subprocess.TimeoutExpired:
            stack.kill()
    return 0


def _participants():
    import json

    import rospy
    from std_msgs.msg import String

    try:
        msg = rospy.wait_for_message("/lockstep/participants", String, timeout=2.0)
    except rospy.ROSException:
        return []
    return json.loads(msg.data)["names"]


if __name__ == "__main__":
    sys.exit(main())
