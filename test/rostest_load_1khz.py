#!/usr/bin/env python3
"""rostest node (load_1khz.test): the node holds its run while the mock publishes at 1 kHz.

Wall time, on purpose: this test is about the machine. The mock is asked for measured_js,
setpoint_js and measured_cp at 1 kHz; ``hybrid_localize.py`` runs in scan mode for ``STEPS``
decisions (exit 1: step limit, or 0 if it localises first). What the node must hold, however
fast the machine lets the mock publish:

- the run ends without an abort (no watchdog fired) and no joint sample was rejected;
- the record is whole: summary.json, steps.csv with one row per step, report.png, and a
  run.bag that reads back with the node's status and the arm's operating_state in it;
- the decisions keep pace with what was delivered: each decision uses a reading newer than the
  previous one, and over the cycles in which the node got the CPU it needs (its decision took
  less than a probe period, as the node measures it) it decided on at least every second reading
  the probe published (the probe reads only while the mock's measured_cp comes in, so a mock that
  delivers less gives fewer readings, not a failure). The node times each stream to end before
  the next reading and a decision late by up to one probe period takes the reading after it:
  more than two readings to such a cycle means the node fell behind with the CPU it had. A cycle
  whose decision alone outlasted a probe period is the machine's load, which the printed figures
  show, not the node's pace.

The rates (what the mock reached, the decision period, the share of cycles on the very next
reading, decision times) are printed and written to load_figures.json; they are figures of the
machine, not pass marks (docs/safety.md has them, ``scripts/bench_mock_rate.py`` measures the
mock alone).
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

from rostest_helpers import Recorder, end_process, wait_until

PKG = "dvrk_radioguide"
STEPS = 60


def rate_hz(recorder, start):
    items = recorder.items(start)
    if len(items) < 2:
        return 0.0
    return (len(items) - 1) / max((items[-1][0] - items[0][0]).to_sec(), 1e-9)


class TestLoad1kHz(unittest.TestCase):
    def test_node_holds_its_run(self):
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
            end_process(proc)
        final = status.wait_for(lambda m: json.loads(m.data).get("record"), 10.0)
        self.assertIsNotNone(final)
        folder = json.loads(final.data)["record"]
        self.assertTrue(wait_until(lambda: os.path.isfile(os.path.join(folder, "summary.json")), 10.0))
        summary = read_summary(folder)
        period = summary["cycle_period"]
        steps = read_steps(os.path.join(folder, "steps.csv"))
        cycles = np.diff(steps["t_decision"]) * 1e3
        on_pace = float(np.mean(cycles < 150.0)) if cycles.size else 0.0
        print("\nmock asked for 1 kHz: measured_js %.0f Hz, measured_cp %.0f Hz during the run; node decisions: "
              "period mean %.1f ms, std %.1f, p99 %.1f, max %.1f ms over %d cycles, %.0f %% of them on the next "
              "reading; decision time p99 %.2f ms; %s setpoint streams re-timed; exit %d, outcome %s"
              % (js_rate, cp_rate, period["mean"], period["std"], period["p99"], period["max"], period["n"],
                 100 * on_pace, summary["decision_time"]["p99"], (summary.get("safety") or {}).get("stream_retimed"),
                 proc.returncode, summary["outcome"]))
        with open(os.path.join(record_base, "load_figures.json"), "w") as stream:
            json.dump({"measured_js_hz": js_rate, "measured_cp_hz": cp_rate, "cycle_period_ms": period,
                       "on_next_reading": on_pace, "decision_time_ms": summary["decision_time"],
                       "exit": proc.returncode}, stream, indent=1)
        self.assertIn(proc.returncode, (0, 1), "the run ended with %s: %s" % (proc.returncode, summary["abort_reason"]))
        self.assertNotEqual(summary["outcome"], "aborted")
        # Counts of rejections only: accepted samples and the dVRK bridge's repeats are not.
        rejected = {k: v for k, v in (summary.get("rejected_js") or {}).items()
                    if k not in ("accepted_js", "repeated_js")}
        self.assertEqual(sum(rejected.values()), 0, "samples were rejected: %s" % rejected)
        # The record.
        self.assertEqual(len(steps["step"]), summary["steps"])
        with open(os.path.join(folder, "report.png"), "rb") as f:
            self.assertEqual(f.read(8), b"\x89PNG\r\n\x1a\n")
        import rosbag

        with rosbag.Bag(os.path.join(folder, "run.bag")) as bag:
            topics = set(bag.get_type_and_topic_info().topics)
            reading_stamps = [m.header.stamp.to_sec() for _, m, _ in bag.read_messages(topics=["/gamma_probe/reading"])]
        self.assertIn("/hybrid_localize/status", topics)
        self.assertIn("/PSM1/operating_state", topics)
        # The pace, against the readings the probe actually published during the run.
        t_obs = np.asarray(steps["t_obs"], dtype=float)
        self.assertGreaterEqual(t_obs.size, 2, "the node made %d decisions" % t_obs.size)
        self.assertTrue(np.all(np.diff(t_obs) > 0), "a decision reused a reading")
        stamps = np.asarray(reading_stamps, dtype=float)
        decision_ms = np.asarray(steps["decision_ms"], dtype=float)
        probe_period_ms = 1e3 * float(np.median(np.diff(stamps))) if stamps.size > 2 else 100.0
        # Cycle i ends with the reading of decision i + 1; it had the CPU when that decision took
        # less than a probe period.
        per_cycle = [int(np.sum((stamps > a) & (stamps <= b))) for a, b in zip(t_obs[:-1], t_obs[1:])]
        fed = [n for n, ms in zip(per_cycle, decision_ms[1:]) if ms < probe_period_ms]
        print("readings per cycle %s; %d of %d cycles had the CPU they need (decision under %.0f ms)"
              % (per_cycle, len(fed), len(per_cycle), probe_period_ms))
        self.assertLessEqual(sum(fed), 2 * len(fed),
                             "the node decided on %d of the %d readings published in the cycles it had the CPU"
                             % (len(fed), sum(fed)))

if __name__ == "__main__":
    rostest.rosrun(PKG, "load_1khz", TestLoad1kHz, sys.argv)
