#!/usr/bin/env python3
"""Measure the mock PSM's publishing rate and jitter (needs a ROS master and a running mock).

Enables and homes the arm, then records /<arm>/measured_js for --seconds and prints the
achieved rate, the period's mean, standard deviation, p99 and max (arrival times, wall clock)
and the stamp-to-arrival latency. `run(...) -> dict` is used by benchmark_foundation.py.
"""
import argparse
import time

import numpy as np


def run(arm="PSM1", seconds=5.0, print_fn=print):
    import rospy
    from sensor_msgs.msg import JointState
    from dvrk_radioguide.ros.arm_client import ArmClient

    rospy.init_node("bench_mock_rate", anonymous=True, disable_signals=True)
    client = ArmClient(arm)
    if client.wait_for_connections(10.0) or not (client.enable(5.0) and client.home(10.0)):
        raise RuntimeError("the mock PSM %s did not come up (enable/home failed)" % arm)
    arrivals, latencies = [], []

    def callback(msg):
        arrivals.append(time.time())
        latencies.append(rospy.get_rostime().to_sec() - msg.header.stamp.to_sec())

    sub = rospy.Subscriber("/%s/measured_js" % arm, JointState, callback, queue_size=100)
    time.sleep(seconds)
    sub.unregister()
    periods = np.diff(np.asarray(arrivals)) * 1e3
    result = {
        "rate_hz": len(arrivals) / seconds,
        "period_mean_ms": float(periods.mean()),
        "period_std_ms": float(periods.std()),
        "period_p99_ms": float(np.percentile(periods, 99)),
        "period_max_ms": float(periods.max()),
        "latency_mean_ms": 1e3 * float(np.mean(latencies)),
    }
    print_fn("mock PSM measured_js over %.0f s: %.1f Hz; period %.2f +- %.2f ms (p99 %.2f, max %.2f); "
             "stamp-to-arrival %.2f ms" % (seconds, result["rate_hz"], result["period_mean_ms"],
                                          result["period_std_ms"], result["period_p99_ms"],
                                          result["period_max_ms"], result["latency_mean_ms"]))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arm", default="PSM1")
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    run(args.arm, args.seconds)
