#!/usr/bin/env python3
"""rostest node (mock_psm_crtk.test): the mock PSM driven as crtk_python_client drives a dVRK arm.

The steps run in order (test_01 ... test_14) on one arm, PSM1, as a user's session would:
connect, find it DISABLED and silent, enable, home, move, servo, fault and recover. PSM2 runs with
the dVRK 2.3 joint names.
"""
import math
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.dh_kinematics import fk_dh
from dvrk_radioguide.robot.kinematics import rotation_angle
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.crtk import OperatingState

from rostest_helpers import Recorder, by_stamp, pose_matrix_of, state_tuples, wait_for_text, wait_until

PKG = "dvrk_radioguide"
HOME = psm_model.HOME_JP
POSE = np.array([0.3, -0.2, 0.15, 0.5, 0.2, -0.2])
#: A pose where the jaw-tip orientation is a rotation by exactly 180 deg (quaternion w = 0).
HALF_TURN_POSE = np.array([1.0, 0.5, 0.12, -math.pi, -0.5, 0.0])
#: move_jp arrival: the dVRK's 3 deg goal tolerance on the revolute joints, 3 mm on the insertion.
GOAL_TOL = np.array([math.radians(3)] * 2 + [0.003] + [math.radians(3)] * 3)
#: measured_js rate: 100 Hz nominal; over one second we accept 85..110 messages (a loaded
#: 2-core test machine runs rospy.Rate a little late, never early by more than a message).
RATE_RANGE = (85, 110)
MAX_AGE = 0.1  # s: a header stamp must be this recent when the message arrives


class TestMockPsmCrtk(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_mock_psm_crtk")
        cls.states = Recorder("/PSM1/operating_state", OperatingState)
        cls.js = Recorder("/PSM1/measured_js", JointState)
        cls.cp = Recorder("/PSM1/measured_cp", PoseStamped)
        cls.setpoint_js = Recorder("/PSM1/setpoint_js", JointState)
        cls.setpoint_cp = Recorder("/PSM1/setpoint_cp", PoseStamped)
        cls.local_cp = Recorder("/PSM1/local/measured_cp", PoseStamped)
        cls.arm = ArmClient("PSM1")

    # -- helpers --------------------------------------------------------------------------------
    def assert_fresh(self, recorder, start=0):
        """Every message from ``start`` on was stamped less than MAX_AGE before it arrived."""
        items = recorder.items(start)
        self.assertTrue(items, "no message on %s" % recorder.topic)
        ages = [(arrival - m.header.stamp).to_sec() for arrival, m in items]
        self.assertLess(max(ages), MAX_AGE, "%s: a header is %.3f s old on arrival" % (recorder.topic, max(ages)))
        self.assertGreater(min(ages), -0.01, "%s: a header is stamped in the future" % recorder.topic)

    def assert_each_change_twice(self, start):
        """operating_state messages from ``start`` on come in identical pairs."""
        msgs = self.states.messages(start)
        self.assertTrue(msgs and len(msgs) % 2 == 0, "odd number of operating_state messages: %s"
                        % state_tuples(msgs))
        for a, b in zip(msgs[0::2], msgs[1::2]):
            self.assertEqual((a.state, a.is_homed, a.is_busy, a.header.stamp),
                             (b.state, b.is_homed, b.is_busy, b.header.stamp))

    def wait_settled(self, q, tol=1e-3, timeout=3.0):
        ok = wait_until(lambda: np.all(np.abs(self.arm.measured_jp(max_age=0.1) - q) < tol), timeout)
        self.assertTrue(ok, "arm at %s, expected %s" % (self.arm.measured_jp(), q))

    # -- the session ----------------------------------------------------------------------------
    def test_01_connects_and_starts_disabled(self):
        self.assertEqual(self.arm.wait_for_connections(timeout=20.0), [])
        self.assertEqual(self.arm.operating_state(), ("DISABLED", False, False))
        self.assertTrue(self.states.wait_count(1, 5.0))
        self.assertEqual(self.states.messages()[-1].state, "DISABLED")

    def test_02_no_measured_js_while_disabled(self):
        time.sleep(0.5)
        self.assertEqual(len(self.js), 0, "measured_js arrived while the arm is DISABLED")
        self.assertEqual(len(self.cp), 0, "measured_cp arrived while the arm is DISABLED")

    def test_03_servo_jp_while_disabled_is_refused_with_a_warning(self):
        start = len(self.arm.warnings)
        self.arm.servo_jp(HOME)
        self.assertTrue(wait_for_text(self.arm.warnings, "PSM1: servo_jp, arm not ready", 2.0, start),
                        "warnings: %s" % self.arm.warnings[start:])
        self.assertEqual(self.arm.operating_state()[0], "DISABLED")

    def test_04_enable(self):
        start = len(self.states)
        self.assertTrue(self.arm.enable(timeout=5.0))
        self.assertTrue(self.states.wait_count(2, 2.0, start))
        self.assertEqual(state_tuples(self.states.messages(start)), [("ENABLED", False, False)] * 2)
        self.assert_each_change_twice(start)
        self.assert_fresh(self.states, start)

    def test_05_measured_js_at_100_hz_with_fresh_stamps(self):
        self.assertTrue(self.js.wait_count(1, 2.0), "no measured_js after enable")
        start = len(self.js)
        time.sleep(1.0)
        count = len(self.js) - start
        rospy.loginfo("measured_js: %d messages in 1 s", count)
        self.assertTrue(RATE_RANGE[0] <= count <= RATE_RANGE[1],
                        "%d measured_js in 1 s, expected %d..%d" % (count, RATE_RANGE[0], RATE_RANGE[1]))
        self.assert_fresh(self.js, start)
        self.assert_fresh(self.cp, max(len(self.cp) - 50, 0))
        names = self.js.messages()[-1].name
        self.assertEqual(list(names), list(psm_model.JOINT_NAMES))

    def test_06_home(self):
        start = len(self.states)
        self.assertTrue(self.arm.home(timeout=10.0))
        self.assertEqual(self.arm.operating_state(), ("ENABLED", True, False))
        np.testing.assert_allclose(self.arm.setpoint_jp(max_age=0.1), HOME, atol=1e-12)
        self.wait_settled(HOME)
        # homed at once, busy toggling true/false/true as homing starts, idle at the end
        seen = state_tuples(self.states.messages(start))
        distinct = [s for i, s in enumerate(seen) if i == 0 or s != seen[i - 1]]
        self.assertEqual(distinct, [("ENABLED", True, True), ("ENABLED", True, False), ("ENABLED", True, True),
                                    ("ENABLED", True, False)])
        self.assert_each_change_twice(start)

    def test_07_move_jp_busy_then_idle(self):
        start = len(self.states)
        self.assertTrue(self.arm.move_jp(POSE).wait(timeout=10.0))
        self.states.wait_count(4, 1.0, start)  # the duplicate of the last one may still be on its way
        self.assertEqual(state_tuples(self.states.messages(start)),
                         [("ENABLED", True, True)] * 2 + [("ENABLED", True, False)] * 2)
        error = np.abs(self.arm.measured_jp(max_age=0.1) - POSE)
        self.assertTrue(np.all(error <= GOAL_TOL), "arrived %s from the goal" % error)
        self.wait_settled(POSE)

    def test_08_zero_move_is_still_busy_then_idle(self):
        start = len(self.states)
        self.assertTrue(self.arm.move_jp(self.arm.setpoint_jp(max_age=0.1)).wait(timeout=5.0))
        self.states.wait_count(4, 1.0, start)
        self.assertEqual(state_tuples(self.states.messages(start)),
                         [("ENABLED", True, True)] * 2 + [("ENABLED", True, False)] * 2)

    def test_09_small_servo_steps_are_followed(self):
        q = self.arm.setpoint_jp(max_age=0.1)
        step = np.array([1e-3, -1e-3, 2e-4, 2e-3, 1e-3, -1e-3])  # per 10 ms
        rate = rospy.Rate(100)
        for _ in range(50):
            q = q + step
            self.arm.servo_jp(q)
            rate.sleep()
        self.wait_settled(q)
        self.assertEqual(self.arm.operating_state(), ("ENABLED", True, False))
        self.assertEqual(self.arm.errors, [])

    def test_10_cartesian_poses_are_the_dh_forward_kinematics_of_the_joints(self):
        # End on a pose whose orientation is a 180 deg rotation: a quaternion conversion that
        # takes signs from rounding noise gets it wrong (the setpoint lands on it exactly).
        self.assertTrue(self.arm.move_jp(HALF_TURN_POSE).wait(timeout=10.0))
        self.assertTrue(self.cp.wait_count(30, 2.0, len(self.cp)))
        for joints_rec, poses_rec in ((self.js, self.cp), (self.setpoint_js, self.setpoint_cp)):
            joints, poses = by_stamp(joints_rec), by_stamp(poses_rec)
            common = sorted(set(joints) & set(poses))[-400:]  # the servo steps and the move
            self.assertGreater(len(common), 100)
            self.assertEqual({m.header.frame_id for m in poses_rec.messages()}, {"PSM1_base"})
            worst_p = worst_r = 0.0
            for stamp in common:
                q = np.asarray(joints[stamp].position)[psm_model.joint_order(joints[stamp].name)]
                expected, got = fk_dh(q), pose_matrix_of(poses[stamp])
                worst_p = max(worst_p, float(np.linalg.norm(expected[:3, 3] - got[:3, 3])))
                worst_r = max(worst_r, rotation_angle(expected[:3, :3], got[:3, :3]))
            self.assertLess(worst_p, 1e-6, poses_rec.topic)
            self.assertLess(worst_r, 1e-6, poses_rec.topic)
        np.testing.assert_allclose(self.arm.setpoint_jp(max_age=0.1), HALF_TURN_POSE, atol=1e-12)

    def test_11_local_measured_cp_equals_measured_cp_with_an_identity_base(self):
        poses, local = by_stamp(self.cp), by_stamp(self.local_cp)
        common = sorted(set(poses) & set(local))
        self.assertGreater(len(common), 50)
        for stamp in common:
            np.testing.assert_allclose(pose_matrix_of(local[stamp]), pose_matrix_of(poses[stamp]), atol=1e-12)

    def test_12_unsupported_command_gives_the_dvrk_warning(self):
        start = len(self.arm.warnings)
        self.arm.state_command("resume")
        text = 'PSM1: command "resume" is not supported in state "ENABLED (HOMED)"'
        self.assertTrue(wait_for_text(self.arm.warnings, text, 2.0, start),
                        "warnings: %s" % self.arm.warnings[start:])
        self.assertEqual(self.arm.operating_state(), ("ENABLED", True, False))

    def test_13_far_servo_jp_faults_with_a_tracking_error(self):
        start_states, start_errors = len(self.states), len(self.arm.errors)
        self.arm.servo_jp(self.arm.setpoint_jp(max_age=0.1) + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
        self.assertTrue(wait_until(lambda: self.arm.operating_state()[0] == "FAULT", 2.0))
        self.assertTrue(wait_for_text(self.arm.errors, "tracking error", 2.0, start_errors),
                        "errors: %s" % self.arm.errors[start_errors:])
        self.assertTrue(self.arm.errors[-1].startswith("PSM1: received [PSM1-PID: tracking error, mask"))
        self.assertTrue(self.states.wait_count(2, 1.0, start_states))
        self.assertEqual(state_tuples(self.states.messages(start_states)), [("FAULT", True, False)] * 2)
        self.assert_each_change_twice(start_states)
        # in FAULT, homing is refused with the dVRK's text
        start = len(self.arm.warnings)
        self.arm.state_command("home")
        self.assertTrue(wait_for_text(self.arm.warnings,
                                      'PSM1: command "home" is not supported in state "FAULT (FAULT)"', 2.0, start))

    def test_14_recovery_is_disable_enable_home(self):
        self.assertTrue(self.arm.disable(timeout=5.0))
        self.assertEqual(self.arm.operating_state(), ("DISABLED", False, False))
        self.assertTrue(self.arm.enable(timeout=5.0))
        self.assertTrue(self.arm.home(timeout=10.0))
        self.wait_settled(HOME)
        self.assertEqual(self.arm.operating_state(), ("ENABLED", True, False))
        self.assertTrue(self.arm.home(timeout=1.0), "home when already homed returns at once")

    # -- a second arm with the 2.3 joint names --------------------------------------------------
    def test_20_joint_names_23(self):
        arm = ArmClient("PSM2")
        js = Recorder("/PSM2/measured_js", JointState)
        self.assertEqual(arm.wait_for_connections(timeout=10.0), [])
        self.assertTrue(arm.enable(timeout=5.0) and arm.home(timeout=10.0))
        self.assertTrue(js.wait_count(1, 2.0))
        names = list(js.messages()[-1].name)
        self.assertEqual(names, list(psm_model.JOINT_NAMES_23))
        self.assertEqual(psm_model.joint_order(names), list(range(6)))
        wait_until(lambda: np.all(np.abs(arm.measured_jp(max_age=0.1) - HOME) < 1e-3), 3.0)
        np.testing.assert_allclose(arm.measured_jp(max_age=0.1), HOME, atol=1e-3)
        # a move in the 2.2 names (what ArmClient sends) is understood by the 2.3 arm too
        self.assertTrue(arm.move_jp(HOME + np.array([0.1, 0.0, 0.01, 0.0, 0.0, 0.0])).wait(timeout=5.0))
        self.assertLess(abs(arm.measured_jp(max_age=0.1)[0] - 0.1), GOAL_TOL[0])


if __name__ == "__main__":
    rostest.rosrun(PKG, "mock_psm_crtk", TestMockPsmCrtk, sys.argv)
