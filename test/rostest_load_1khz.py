#!/usr/bin/env python3
"""rostest node (load_1khz.test): the node keeps its rate while the mock publishes at 1 kHz.

The test measures the rate the mock actually reaches (measured_js and measured_cp, counted as
raw messages so that the measurement adds little load; printed: on this 2-core machine the
Python mock tops out at 450-750 Hz, so the floor checked is 400 Hz), runs ``hybrid_localize.py``
in scan mode for ``STEPS`` decisions (exit 1: step limit, or 0 if it localises first) and checks
from its record that nothing aborted the run (no watchdog fired, no joint sample was rejected)
and that the decisions kept to the probe's 10 Hz pace: at least 65 % of the cycles took the very
next reading (a cycle under 150 ms), the mean period is under 140 ms and no cycle missed more
than three readings (under 450 ms). On this 2-core machine the mock alone takes one core, so the
node shares the other with the probe simulator and this test: fourteen runs took the next reading
in 76-92 % of the cycles (mean period 107-125 ms, max 200-314 ms). The figures are printed and
written to load_figures.json; docs/safety.md has them.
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
from std_msgs.msg import String

from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.run.run_record import read_steps, read_summary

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
        js, cp = Recorder("/PSM1/measured_js", rospy.AnyMsg), Recorder("/PSM1/measured_cp", rospy.AnyMsg)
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
        steps = read_steps(os.path.join(folder, "steps.csv"))
        cycles = np.diff(steps["t_decision"]) * 1e3
        on_pace = float(np.mean(cycles < 150.0)) if cycles.size else 0.0
        print("\nmock measured_js %.0f Hz, measured_cp %.0f Hz during the run; node decisions: period mean %.1f ms, "
              "std %.1f, p99 %.1f, max %.1f ms over %d cycles, %.0f %% of them on the next reading; decision time "
              "p99 %.2f ms; %s setpoint streams re-timed; exit %d, outcome %s"
              % (js_rate, cp_rate, period["mean"], period["std"], period["p99"], period["max"], period["n"],
                 100 * on_pace, summary["decision_time"]["p99"], (summary.get("safety") or {}).get("stream_retimed"),
                 proc.returncode, summary["outcome"]))
        with open(os.path.join(record_base, "load_figures.json"), "w") as stream:
            json.dump({"measured_js_hz": js_rate, "measured_cp_hz": cp_rate, "cycle_period_ms": period,
                       "on_next_reading": on_pace, "decision_time_ms": summary["decision_time"],
                       "exit": proc.returncode}, stream, indent=1)
        self.assertIn(proc.returncode, (0, 1), "the run ended with %s: %s" % (proc.returncode, summary["abort_reason"]))
        self.assertNotEqual(summary["outcome"], "aborted")
        self.assertGreaterEqual(js_rate, 400.0, "the mock published measured_js at %.0f Hz only" % js_rate)
        rejected = {k: v for k, v in (summary.get("rejected_js") or {}).items() if k != "accepted_js"}
        self.assertEqual(sum(rejected.values()), 0, "samples were rejected: %s" % rejected)
        self.assertGreaterEqual(period["n"], 20)
        self.assertGreaterEqual(on_pace, 0.65, "only %.0f %% of the cycles took the next reading" % (100 * on_pace))
        self.assertLess(period["mean"], 140.0, "decision period %.1f ms at a 10 Hz probe" % period["mean"])
        self.assertLess(period["max"], 450.0, "a cycle of %.1f ms missed more than three readings" % period["max"])


if __name__ == "__main__":
    rostest.rosrun(PKG, "load_1khz", TestLoad1kHz, sys.argv)
