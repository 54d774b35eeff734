#!/usr/bin/env python3
"""rostest node (load_1khz.test): the node keeps its rate while the mock publishes at 1 kHz.

The test measures the rate the mock actually reaches (measured_js and measured_cp, printed: on
this 2-core machine the Python mock tops out at 450-750 Hz, so the floor checked is 400 Hz), runs
``hybrid_localize.py`` in scan mode for ``STEPS`` decisions (exit 1: step limit, or 0 if it
localises first) and checks from its summary.json that nothing aborted the run (no watchdog
fired, no joint sample was rejected) and that the decisions went on at the probe's pace: at
least every second reading used on average (mean period under 200 ms) and never a gap of five.
The measured period is printed and written to load_figures.json: it is NOT held to 100 ms here,
because on this machine it is not (about 150 ms at 1 kHz: a decision that starts late skips a
reading rather than compress its setpoint ramp; docs/safety.md).
"""
import json
import os
import subprocess
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.run_record import read_summary

from rostest_helpers import Recorder, wait_until

PKG = "dvrk_radioguide"
STEPS = 60


def rate_hz(recorder, start):
    items = recorder.items(start)
    if len(items) < 2:
        return 0.0
    return (len(items) - 1) / max((items[-1][0] - items[0][0]).to_sec(), 1e-9)


class TestLoad1kHz(unittest.TestCase):
    def test_node_keeps_its_rate(self):
        rospy.init_node("rostest_load_1khz")
        record_base = rospy.get_param("/record_dir")
        if not os.path.isdir(record_base):
            os.makedirs(record_base)
        arm = ArmClient("PSM1")
        self.assertEqual(arm.wait_for_connections(timeout=30.0), [])
        js, cp = Recorder("/PSM1/measured_js", JointState), Recorder("/PSM1/measured_cp", PoseStamped)
        log = open(os.path.join(record_base, "node.log"), "w")
        proc = subprocess.Popen(["rosrun", PKG, "hybrid_localize.py", "_mode:=scan", "_auto_confirm:=true",
                                 "_record_dir:=%s" % record_base, "_retract_mm:=0", "_max_steps:=%d" % STEPS],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        status = Recorder("/hybrid_localize/status", String)
        try:
            running = status.wait_for(lambda m: json.loads(m.data).get("state") == "running", 120.0)
            self.assertIsNotNone(running, "the node never started its run (see node.log)")
            js_start, cp_start = len(js), len(cp)
            deadline = time.time() + 120.0
            while proc.poll() is None and time.time() < deadline:
                time.sleep(0.05)
            js_rate, cp_rate = rate_hz(js, js_start), rate_hz(cp, cp_start)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        final = status.wait_for(lambda m: json.loads(m.data).get("record"), 10.0)
        self.assertIsNotNone(final)
        folder = json.loads(final.data)["record"]
        self.assertTrue(wait_until(lambda: os.path.isfile(os.path.join(folder, "summary.json")), 10.0))
        summary = read_summary(folder)
        period = summary["cycle_period"]
        print("\nmock measured_js %.0f Hz, measured_cp %.0f Hz during the run; node decisions: period mean %.1f ms, "
              "std %.1f, p99 %.1f, max %.1f ms over %d cycles; decision time p99 %.2f ms; exit %d, outcome %s"
              % (js_rate, cp_rate, period["mean"], period["std"], period["p99"], period["max"], period["n"],
                 summary["decision_time"]["p99"], proc.returncode, summary["outcome"]))
        with open(os.path.join(record_base, "load_figures.json"), "w") as stream:
            json.dump({"measured_js_hz": js_rate, "measured_cp_hz": cp_rate, "cycle_period_ms": period,
                       "decision_time_ms": summary["decision_time"], "exit": proc.returncode}, stream, indent=1)
        self.assertIn(proc.returncode, (0, 1), "the run ended with %s: %s" % (proc.returncode, summary["abort_reason"]))
        self.assertNotEqual(summary["outcome"], "aborted")
        self.assertGreaterEqual(js_rate, 400.0, "the mock published measured_js at %.0f Hz only" % js_rate)
        rejected = {k: v for k, v in (summary.get("rejected_js") or {}).items() if k != "accepted_js"}
        self.assertEqual(sum(rejected.values()), 0, "samples were rejected: %s" % rejected)
        self.assertGreaterEqual(period["n"], 20)
        self.assertLess(period["mean"], 200.0, "decision period %.1f ms: fewer than every second reading used"
                        % period["mean"])
        self.assertLess(period["max"], 500.0)
        self.assertTrue(np.isfinite(period["max"]))


if __name__ == "__main__":
    rostest.rosrun(PKG, "load_1khz", TestLoad1kHz, sys.argv)
