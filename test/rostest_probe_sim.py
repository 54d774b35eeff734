#!/usr/bin/env python3
"""rostest node (probe_sim.test): the simulated gamma probe on the mock PSM, noise ``none``.

In order: the ground truth is the ``~target`` parameter; no reading while the arm is DISABLED;
readings at 10 Hz once enabled; the CPS is the probe model's rate for the probe pose and rises as
the probe tip approaches the target along a line, pointing at it; moving ``~target`` at run time
moves the ground truth and the readings with it.
"""
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PointStamped

from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.msg import ProbeReading
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.probe_sim_node import GROUND_TRUTH_TOPIC, READING_TOPIC

from rostest_helpers import Recorder

PKG = "dvrk_radioguide"
TARGET_PARAM = "/gamma_probe_sim/target"
#: Probe-tip distances to the target along the approach line (m), far to near.
DISTANCES = (0.04, 0.025, 0.015, 0.008)
#: 10 Hz nominal: over 2 s we accept 17..22 readings.
READING_RANGE = (17, 22)


def look_along(z):
    """A rotation whose z axis is ``z`` (normalised); x kept in the base x-z plane."""
    z = np.asarray(z, dtype=float) / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def point(msg):
    return np.array([msg.point.x, msg.point.y, msg.point.z])


class TestProbeSim(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_probe_sim")
        cls.readings = Recorder(READING_TOPIC, ProbeReading)
        cls.truth = Recorder(GROUND_TRUTH_TOPIC, PointStamped)
        cls.arm = ArmClient("PSM1")
        cls.kin = PsmKinematics.from_config()
        cls.params = ProbeParams.from_config()

    def expected_now(self, target):
        """The probe model's rate for the arm's current measured joints."""
        tip, axis = self.kin.probe_tip_axis(self.arm.measured_jp(max_age=0.1))
        return float(expected_cps(tip, axis, np.asarray(target), self.params))

    def readings_for(self, seconds):
        start = len(self.readings)
        time.sleep(seconds)
        return [m.cps for m in self.readings.messages(start)]

    def test_01_ground_truth_is_the_target_parameter(self):
        self.assertTrue(self.truth.wait_count(1, 20.0), "no ground truth from gamma_probe_sim")
        msg = self.truth.messages()[-1]
        np.testing.assert_allclose(point(msg), rospy.get_param(TARGET_PARAM), atol=1e-12)
        self.assertEqual(msg.header.frame_id, "PSM1_base")

    def test_02_no_reading_while_the_arm_is_disabled(self):
        self.assertEqual(self.arm.wait_for_connections(timeout=10.0), [])
        self.assertEqual(self.arm.operating_state()[0], "DISABLED")
        time.sleep(1.0)  # the probe node is up (test_01): ten of its cycles without a pose
        self.assertEqual(len(self.readings), 0, "a reading arrived while the arm was DISABLED")

    def test_03_readings_at_10_hz_once_enabled(self):
        self.assertTrue(self.arm.enable(timeout=5.0) and self.arm.home(timeout=10.0))
        self.assertTrue(self.readings.wait_count(1, 2.0), "no reading after enable")
        start = len(self.readings)
        time.sleep(2.0)
        items = self.readings.items(start)
        self.assertTrue(READING_RANGE[0] <= len(items) <= READING_RANGE[1],
                        "%d readings in 2 s, expected %d..%d" % ((len(items),) + READING_RANGE))
        ages = [(arrival - m.header.stamp).to_sec() for arrival, m in items]
        self.assertLess(max(ages), 0.1)
        self.assertTrue(all(m.dwell_s == 0.1 for _, m in items))
        expected = self.expected_now(rospy.get_param(TARGET_PARAM))
        for _, m in items:
            self.assertAlmostEqual(m.cps, expected, delta=1e-6 * max(expected, 1.0))

    def test_04_cps_rises_as_the_probe_approaches_the_target(self):
        target = np.asarray(rospy.get_param(TARGET_PARAM), dtype=float)
        tip, _ = self.kin.probe_tip_axis(self.arm.measured_jp(max_age=0.1))
        away = (tip - target) / np.linalg.norm(tip - target)  # approach along the line tip -> target
        q = self.arm.setpoint_jp(max_age=0.1)
        means = []
        for d in DISTANCES:
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = look_along(-away), target + d * away
            q = self.kin.ik_probe(pose, q)
            self.assertTrue(self.arm.move_jp(q).wait(timeout=10.0))
            time.sleep(0.3)  # settle, and let the probe see the settled pose
            cps = self.readings_for(0.5)
            self.assertGreaterEqual(len(cps), 3)
            expected = self.expected_now(target)
            np.testing.assert_allclose(cps, expected, rtol=1e-4)
            means.append(float(np.mean(cps)))
        rospy.loginfo("CPS at %s mm: %s", [1e3 * d for d in DISTANCES], np.round(means, 3).tolist())
        self.assertTrue(all(b > 1.5 * a for a, b in zip(means, means[1:])), "CPS %s not rising" % means)

    def test_05_moving_the_target_at_run_time(self):
        tip, axis = self.kin.probe_tip_axis(self.arm.measured_jp(max_age=0.1))
        new_target = tip + 0.003 * axis  # 3 mm in front of the probe tip, from 8 mm
        start = len(self.truth)
        before = self.readings_for(0.3)
        rospy.set_param(TARGET_PARAM, new_target.tolist())
        msg = self.truth.wait_for(lambda m: np.allclose(point(m), new_target, atol=1e-12), 3.0, start)
        self.assertIsNotNone(msg, "ground truth did not move to %s" % new_target.tolist())
        time.sleep(0.2)
        after = self.readings_for(0.5)
        np.testing.assert_allclose(after, self.expected_now(new_target), rtol=1e-4)
        self.assertGreater(min(after), 1.5 * max(before))


if __name__ == "__main__":
    rostest.rosrun(PKG, "probe_sim", TestProbeSim, sys.argv)
