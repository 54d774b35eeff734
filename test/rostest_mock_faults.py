#!/usr/bin/env python3
"""rostest node (mock_faults.test): each fault-injection parameter does what it says.

PSM1 ``~fault/stop_publishing_at``, PSM2 ``~fault/fault_at``, PSM3 ``~fault/nan_at``, PSM4
``~fault/joint_noise_std``, PSM5 ``~fault/repeat_stamps`` with ``~instrument`` the Large Needle
Driver 420006, an unknown ``~instrument`` (exit 2), and the simulated probe's ``~stop_at`` (on
PSM4). The times come from
the parameter server and count from each node's start: for a mock, the stamp of its latched
start-up operating_state; for the probe, the stamp of its first ground-truth message.
"""
import math
import subprocess
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PointStamped, PoseStamped
from sensor_msgs.msg import JointState

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.dh_kinematics import fk_dh
from dvrk_radioguide.msg import ProbeReading
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.crtk import OperatingState
from dvrk_radioguide.ros.probe_sim_node import GROUND_TRUTH_TOPIC, READING_TOPIC

from rostest_helpers import Recorder, by_stamp, pose_matrix_of, state_tuples, wait_for_text, wait_until

PKG = "dvrk_radioguide"
ARMS = ("PSM1", "PSM2", "PSM3", "PSM4", "PSM5")
NEEDLE_DRIVER = "LARGE_NEEDLE_DRIVER:420006"
#: How long a stopped stream must stay silent to count as stopped (s).
SILENCE = 1.0


def joints(msg):
    return np.asarray(msg.position, dtype=float)[psm_model.joint_order(msg.name)]


class TestMockFaults(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_mock_faults")
        cls.rec = {}
        for arm in ARMS:
            ns = "/%s/" % arm
            cls.rec[arm] = {
                "state": Recorder(ns + "operating_state", OperatingState),
                "js": Recorder(ns + "measured_js", JointState),
                "setpoint_js": Recorder(ns + "setpoint_js", JointState),
                "cp": Recorder(ns + "measured_cp", PoseStamped),
            }
        cls.readings = Recorder(READING_TOPIC, ProbeReading)
        cls.truth = Recorder(GROUND_TRUTH_TOPIC, PointStamped)
        cls.arms = {arm: ArmClient(arm) for arm in ARMS}
        cls.setup_error = None
        for arm, client in cls.arms.items():
            missing = client.wait_for_connections(timeout=20.0)
            if missing or not client.enable(timeout=5.0):
                cls.setup_error = "%s: could not connect and enable (missing %s)" % (arm, missing)
                return
        cls.enabled_at = rospy.get_rostime()

    def setUp(self):
        self.assertIsNone(self.setup_error)

    # -- helpers --------------------------------------------------------------------------------
    def start_of(self, arm):
        """ROS time at which the mock of ``arm`` started (its start-up DISABLED message)."""
        first = self.rec[arm]["state"].messages()[0]
        self.assertEqual((first.state, first.is_homed, first.is_busy), ("DISABLED", False, False))
        return first.header.stamp

    def fault_time(self, node, name):
        return float(rospy.get_param("/%s/%s" % (node, name)))

    def wait_past(self, stamp, seconds):
        """Sleep until ROS time is ``seconds`` after ``stamp``."""
        wait_until(lambda: (rospy.get_rostime() - stamp).to_sec() >= seconds, seconds + 30.0)

    def assert_enabled_before(self, arm, at):
        """The injection must come after this test enabled the arm, or it tests nothing."""
        margin = at - (self.enabled_at - self.start_of(arm)).to_sec()
        rospy.loginfo("%s enabled %.2f s before its fault time", arm, margin)
        self.assertGreater(margin, 0.5, "%s enabled only %.2f s before its fault time: the test "
                                        "node came up too late" % (arm, margin))

    def assert_stream_stopped(self, recorder, start, at, period):
        """``recorder`` had messages, the last one stamped just before ``at`` s after ``start``."""
        items = recorder.items()
        self.assertGreater(len(items), 10, "%s never published" % recorder.topic)
        last_arrival, last = items[-1]
        offset = (last.header.stamp - start).to_sec()
        self.assertTrue(at - period - 0.1 <= offset <= at + 0.05,
                        "%s: last message %.3f s after start, expected just before %.1f"
                        % (recorder.topic, offset, at))
        self.assertGreater((rospy.get_rostime() - last_arrival).to_sec(), SILENCE)

    # -- the faults -----------------------------------------------------------------------------
    def test_stop_publishing_at(self):
        at = self.fault_time("mock_psm1", "fault/stop_publishing_at")
        start = self.start_of("PSM1")
        self.assert_enabled_before("PSM1", at)
        self.wait_past(start, at + SILENCE + 0.2)
        for topic in ("js", "setpoint_js", "cp"):
            self.assert_stream_stopped(self.rec["PSM1"][topic], start, at, 0.01)
        # silently: the arm still reports ENABLED, with no error
        self.assertEqual(state_tuples(self.rec["PSM1"]["state"].messages())[-1], ("ENABLED", False, False))
        self.assertEqual(self.arms["PSM1"].errors, [])

    def test_fault_at(self):
        at = self.fault_time("mock_psm2", "fault/fault_at")
        start = self.start_of("PSM2")
        self.assert_enabled_before("PSM2", at)
        states = self.rec["PSM2"]["state"]
        msg = states.wait_for(lambda m: m.state == "FAULT", at + 10.0)
        self.assertIsNotNone(msg, "PSM2 never went to FAULT")
        offset = (msg.header.stamp - start).to_sec()
        self.assertTrue(at <= offset <= at + 0.1, "FAULT %.3f s after start, expected at %.1f" % (offset, at))
        self.assertTrue(wait_for_text(self.arms["PSM2"].errors, "PSM2: fault injected by ~fault/fault_at", 2.0))
        time.sleep(0.5)
        faults = [m for m in states.messages() if m.state == "FAULT"]
        self.assertEqual(len(faults), 2, "one FAULT change, sent twice")
        self.assertEqual(self.arms["PSM2"].operating_state(), ("FAULT", False, False))

    def test_nan_at(self):
        at = self.fault_time("mock_psm3", "fault/nan_at")
        start = self.start_of("PSM3")
        self.assert_enabled_before("PSM3", at)
        self.wait_past(start, at + 0.5)
        msgs = self.rec["PSM3"]["js"].messages()
        bad = [i for i, m in enumerate(msgs) if not np.all(np.isfinite(m.position))]
        self.assertEqual(len(bad), 1, "expected exactly one non-finite measured_js, got %d" % len(bad))
        nan_msg = msgs[bad[0]]
        self.assertTrue(np.all(np.isnan(nan_msg.position)))
        offset = (nan_msg.header.stamp - start).to_sec()
        self.assertTrue(at <= offset <= at + 0.1, "NaN sample %.3f s after start, expected at %.1f" % (offset, at))
        self.assertGreater(bad[0], 10)
        self.assertGreater(len(msgs) - bad[0], 10, "measured_js goes on after the NaN sample")
        # only measured_js is corrupted: the pose of that tick is finite, and the arm stays ENABLED
        poses = by_stamp(self.rec["PSM3"]["cp"])
        pose = poses.get(nan_msg.header.stamp.to_nsec())
        self.assertIsNotNone(pose)
        self.assertTrue(np.all(np.isfinite(pose_matrix_of(pose))))
        self.assertEqual(self.arms["PSM3"].operating_state(), ("ENABLED", False, False))

    def test_joint_noise_std(self):
        std = self.fault_time("mock_psm4", "fault/joint_noise_std")
        rec = self.rec["PSM4"]
        self.assertTrue(rec["js"].wait_count(150, 5.0))
        measured, setpoints = by_stamp(rec["js"]), by_stamp(rec["setpoint_js"])
        common = sorted(set(measured) & set(setpoints))
        self.assertGreater(len(common), 100)
        residual = np.array([joints(measured[s]) - joints(setpoints[s]) for s in common])
        pooled = float(residual.std())
        rospy.loginfo("PSM4 measured_js noise: std %.6f over %d samples x 6 joints", pooled, len(common))
        # a pooled std over >= 600 normal draws is within 15 % of the true one (> 5 sigma)
        self.assertAlmostEqual(pooled, std, delta=0.15 * std)
        self.assertTrue(np.all(np.abs(residual.mean(axis=0)) < 5 * std / math.sqrt(len(common))))
        # the setpoint carries no noise, and measured_cp is the FK of the noisy joints, as on a dVRK
        self.assertEqual(len({tuple(setpoints[s].position) for s in common}), 1)
        poses = by_stamp(rec["cp"])
        worst = max(np.linalg.norm(fk_dh(joints(measured[s]))[:3, 3] - pose_matrix_of(poses[s])[:3, 3])
                    for s in common if s in poses)
        self.assertLess(worst, 1e-6)
        # without the parameter the measured joints are exactly the setpoint at rest (PSM1)
        m1, s1 = by_stamp(self.rec["PSM1"]["js"]), by_stamp(self.rec["PSM1"]["setpoint_js"])
        both = sorted(set(m1) & set(s1))[-50:]
        self.assertTrue(both)
        self.assertEqual(max(float(np.abs(joints(m1[s]) - joints(s1[s])).max()) for s in both), 0.0)

    def test_repeat_stamps_and_the_instrument(self):
        rec = self.rec["PSM5"]
        self.assertTrue(rec["js"].wait_count(200, 5.0))
        msgs = rec["js"].messages()[-200:]
        # Each state twice: the second of a pair has the first's joints, its stamp 0.4 us off.
        pairs = [(a, b) for a, b in zip(msgs[:-1], msgs[1:]) if a.position == b.position
                 and 0 < abs((b.header.stamp - a.header.stamp).to_nsec()) < 1000]
        self.assertGreaterEqual(len(pairs), 99, "%d repeated pairs in 200 samples" % len(pairs))
        # measured_cp is the FK of the mock's instrument (the base transform is the identity here).
        measured, poses = by_stamp(rec["js"]), by_stamp(rec["cp"])
        common = [s for s in poses if s in measured]
        self.assertGreater(len(common), 50)
        for s in common[-20:]:
            q, p = joints(measured[s]), pose_matrix_of(poses[s])[:3, 3]
            self.assertLess(np.linalg.norm(fk_dh(q, NEEDLE_DRIVER)[:3, 3] - p), 1e-6)
            self.assertGreater(np.linalg.norm(fk_dh(q)[:3, 3] - p), 1e-3)  # not the ProGrasp's

    def test_an_unknown_instrument_is_refused_with_exit_2(self):
        proc = subprocess.run(["rosrun", PKG, "mock_psm.py", "__name:=mock_bad", "_arm:=PSM9",
                               "_instrument:=NO_SUCH_TOOL:1"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, universal_newlines=True, timeout=60)
        self.assertEqual(proc.returncode, 2, proc.stdout)
        self.assertIn("~instrument: unknown instrument 'NO_SUCH_TOOL:1'; known: ", proc.stdout)
        self.assertIn(NEEDLE_DRIVER, proc.stdout)

    def test_probe_stop_at(self):
        at = float(rospy.get_param("/gamma_probe_sim/stop_at"))
        self.assertTrue(self.truth.wait_count(1, 5.0))
        start = self.truth.messages()[0].header.stamp
        self.wait_past(start, at + SILENCE + 0.2)
        self.assert_stream_stopped(self.readings, start, at, 0.1)
        # the arm still publishes its pose: the silence is the probe's
        self.assertLess((rospy.get_rostime() - self.rec["PSM4"]["cp"].items()[-1][0]).to_sec(), 0.1)


if __name__ == "__main__":
    rostest.rosrun(PKG, "mock_faults", TestMockFaults, sys.argv)
