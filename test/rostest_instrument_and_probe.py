#!/usr/bin/env python3
"""rostest node (instrument_and_probe.test): the node against a console with another instrument
and a probe of other parameters, on the lockstep simulated clock.

The mock PSM runs the Large Needle Driver 420006 (``~instrument``: its measured_cp and
local/measured_cp are that chain's FK) and the simulated probe ``test/probe_other.yaml``
(``~probe_config``: l, C1, C2 and r unlike config/probe.yaml's).

- The node with its default instrument (the ProGrasp 420093, whose wrist-yaw a differs by 1.6 mm)
  must be refused at start-up by its kinematics check: exit 2, abort kind ``kinematics``, the
  reason naming the console's instrument, and nothing moved: no servo_jp, move_jp or hold, and no
  state command but the ``enable`` the check needs (the dVRK sends no joint states while
  disabled).
- The node with the console's instrument and the probe's file as ``~probe_config`` must pass the
  check and localise the source in scan mode (the tip within 5 mm of the ground truth, the
  stop rule's radius), and its record must name both: the instrument, a passed kinematics check,
  and the probe file's SHA-256. A node that believed another probe model than the one simulated
  would fit the wrong response to its readings.
- The two agree on the probe: the readings the node recorded (steps.csv: the raw cps at each
  decision's tip pose) follow the file's model, not config/probe.yaml's. The paper noise is 2 %
  of the rate (plus 0.01 cps), whose median absolute deviation is 1.35 % of the rate; the bound,
  a median of ``AGREE`` relative to the model, leaves room for the tip moving by a fraction of a
  step between the reading's dwell and the pose recorded with it, and the default model, whose
  l, C1, C2 and r are 17-55 % off the file's, must be further off than that.
"""
import hashlib
import json
import os
import subprocess
import sys
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Empty, String

from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.crtk import StringStamped
from dvrk_radioguide.ros.probe_sim_node import GROUND_TRUTH_TOPIC
from dvrk_radioguide.ros.stack_episodes import hold_until_joined, wait_node
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps
from dvrk_radioguide.run.run_record import read_steps, read_summary

from rostest_helpers import Recorder, end_process, lockstep_report, wait_until

PKG = "dvrk_radioguide"
CONSOLE = "LARGE_NEEDLE_DRIVER:420006"
RADIUS_MM = 5.0  # the stop rule's radius: a declaration must have the tip this close
AGREE = 0.05     # median |reading - model| / model of a probe the node and the simulation agree on


def status_of(msg):
    try:
        return json.loads(msg.data)
    except ValueError:
        return {}


class TestInstrumentAndProbe(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_instrument_and_probe")
        lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        cls.record_base = rospy.get_param("/record_dir")
        cls.probe_config = rospy.get_param("/probe_config")
        os.makedirs(cls.record_base, exist_ok=True)
        cls.arm = ArmClient("PSM1")
        cls.commands = {topic: Recorder("/PSM1/" + topic, kind) for topic, kind in
                        (("servo_jp", JointState), ("move_jp", JointState), ("hold", Empty),
                         ("state_command", StringStamped))}
        cls.truth = Recorder(GROUND_TRUTH_TOPIC, PointStamped)
        assert not cls.arm.wait_for_connections(timeout=30.0), "the mock PSM does not answer"
        assert cls.truth.wait_count(1, 20.0), "no ground truth from the simulated probe"

    def run_node(self, name, extra):
        """Run hybrid_localize.py (scan, auto_confirm) to its end: (exit code, summary)."""
        record_dir = os.path.join(self.record_base, name)
        status = Recorder("/hl_%s/status" % name, String)
        log = open(os.path.join(self.record_base, name + ".log"), "w")
        proc = subprocess.Popen(["rosrun", PKG, "hybrid_localize.py", "__name:=hl_%s" % name, "_mode:=scan",
                                 "_auto_confirm:=true", "_record_dir:=%s" % record_dir, "_retract_mm:=0",
                                 "_probe_config:=%s" % self.probe_config] + extra,
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        try:
            self.assertTrue(hold_until_joined(proc, "/hl_%s" % name, 120.0),
                            "%s: the node never joined the lockstep (see %s.log)" % (name, name))
            code = wait_node(proc, "/hl_%s" % name, 300.0)
        finally:
            end_process(proc)
        final = status.wait_for(lambda m: status_of(m).get("record"), 10.0)
        self.assertIsNotNone(final, "%s: no final status with the record folder (see %s.log)" % (name, name))
        folder = status_of(final)["record"]
        self.assertTrue(wait_until(lambda: os.path.isfile(os.path.join(folder, "summary.json")), 10.0))
        return code, read_summary(folder), folder

    def test_1_the_default_instrument_is_refused_before_anything_moves(self):
        before = {topic: len(r) for topic, r in self.commands.items()}
        code, summary, _ = self.run_node("prograsp", [])
        self.assertEqual(code, 2, "exit %s: %s" % (code, summary.get("abort_reason")))
        self.assertEqual((summary["outcome"], summary["abort_kind"]), ("aborted", "kinematics"))
        self.assertIn(CONSOLE, summary["abort_reason"])
        self.assertIs(summary["kinematics_check"]["ok"], False)
        for topic in ("servo_jp", "move_jp", "hold"):
            self.assertEqual(self.commands[topic].messages(before[topic]), [], "%s sent" % topic)
        sent = [m.string for m in self.commands["state_command"].messages(before["state_command"])]
        self.assertEqual(sent, ["enable"])
        state = self.arm.operating_state()
        self.assertFalse(state is not None and state[1], "the arm was homed: %s" % (state,))

    def test_2_the_console_s_instrument_and_the_probe_s_file_localise(self):
        code, summary, folder = self.run_node("needle_driver", ["_instrument:=%s" % CONSOLE])
        self.assertEqual(code, 0, "exit %s: %s, %s" % (code, summary["outcome"], summary.get("abort_reason")))
        self.assertEqual(summary["outcome"], "localized")
        self.assertEqual(summary["instrument"], CONSOLE)
        self.assertIs(summary["kinematics_check"]["ok"], True)
        with open(self.probe_config, "rb") as f:
            self.assertEqual(summary["probe_config_sha256"], hashlib.sha256(f.read()).hexdigest())
        p = self.truth.messages()[-1].point
        tip = np.asarray(summary["final_tip_position"], dtype=float)
        distance_mm = 1e3 * float(np.linalg.norm(tip - [p.x, p.y, p.z]))
        print("\n%s with %s: localised in %d steps, tip %.2f mm from the source"
              % (CONSOLE, os.path.basename(self.probe_config), summary["steps"], distance_mm))
        self.assertLessEqual(distance_mm, RADIUS_MM)
        steps = read_steps(os.path.join(folder, "steps.csv"))
        tips = np.stack([steps["tip_x"], steps["tip_y"], steps["tip_z"]], axis=1).astype(float)
        axes = np.stack([steps["axis_x"], steps["axis_y"], steps["axis_z"]], axis=1).astype(float)
        cps = np.asarray(steps["cps_raw"], dtype=float)
        source = np.array([p.x, p.y, p.z])
        off = {}
        for name, path in (("file", self.probe_config), ("default", None)):
            params = ProbeParams.from_config(path)
            model = np.array([float(np.ravel(expected_cps(t, a, source, params=params))[0])
                              for t, a in zip(tips, axes)])
            off[name] = float(np.median(np.abs(cps - model) / np.maximum(model, 1e-9)))
        print("readings against the file's model: median %.1f %% off; against config/probe.yaml's: %.1f %%"
              % (100 * off["file"], 100 * off["default"]))
        self.assertLessEqual(off["file"], AGREE)
        self.assertGreater(off["default"], AGREE)

    def test_99_no_participant_dropped(self):
        report = lockstep_report()
        self.assertIsNotNone(report, "no report of the lockstep clock")
        self.assertEqual(report["dropped"], [], "the lockstep clock dropped a participant")


if __name__ == "__main__":
    rostest.rosrun(PKG, "instrument_and_probe", TestInstrumentAndProbe, sys.argv)
