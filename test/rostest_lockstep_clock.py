#!/usr/bin/env python3
"""rostest node (lockstep_clock.test): what the lockstep clock guarantees, on the mock PSM and the
simulated probe (noise none), this node taking part in the observers' phase.

In order: while a participant holds its turn simulated time stands still; at each of this node's
turns every measured_js the mock published up to that tick has arrived and none later (a message
reaches its subscriber in the tick it was published, and the mock publishes one per 1/rate of
simulated time); the probe's reading of a tick is computed from the pose the mock published in
that same tick (the phases order each tick); a participant that holds the clock for longer than
``~participant_timeout`` is dropped with a reason, and one whose process is killed too, and time
runs on after each.
"""
import os
import signal
import subprocess
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from dvrk_radioguide.msg import ProbeReading
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.probe_model import ProbeParams
from dvrk_radioguide.probe.simulated_probe import SimulatedProbe
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.arm_client import ArmClient, pose_to_matrix
from dvrk_radioguide.ros.probe_sim_node import READING_TOPIC

from rostest_helpers import Recorder, lockstep_report, wait_until

PKG = "dvrk_radioguide"
MOCK_PERIOD_NS = 10000000   # the mock at 100 Hz
TARGET = [0.015, 0.01, -0.235]


def stamp_ns(msg):
    return msg.header.stamp.to_nsec()


class TestLockstepClock(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_lockstep_clock")
        cls.me = lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        cls.js = Recorder("/PSM1/measured_js", JointState)
        cls.cp = Recorder("/PSM1/measured_cp", PoseStamped)
        cls.readings = Recorder(READING_TOPIC, ProbeReading)
        cls.arm = ArmClient("PSM1")
        assert cls.me.active, "no lockstep clock (lockstep_clock.test)"
        assert not cls.arm.wait_for_connections(timeout=30.0), "the mock PSM does not answer"
        assert cls.arm.enable(timeout=10.0) and cls.arm.home(timeout=30.0), "the mock did not enable and home"
        assert cls.readings.wait_count(1, 30.0), "no probe reading"

    def test_01_time_stands_still_while_a_participant_holds_its_turn(self):
        t0, n0 = rospy.get_rostime(), len(self.js)
        time.sleep(1.0)  # on the wall clock, holding this node's turn
        self.assertEqual(rospy.get_rostime(), t0)
        self.assertEqual(len(self.js), n0, "the mock published while this node held the clock")

    def test_02_a_message_arrives_in_the_tick_it_was_published(self):
        first = None
        for _ in range(200):  # 200 of this node's turns, one tick apart at least
            lockstep.wait(None, 0.005)
            now = rospy.get_rostime().to_nsec()
            last_tick = now // MOCK_PERIOD_NS * MOCK_PERIOD_NS
            stamps = [stamp_ns(m) for m in self.js.messages()]
            self.assertEqual(stamps[-1], last_tick, "at t = %d ns the latest measured_js is stamped %d" % (
                now, stamps[-1]))
            if first is None:
                first = (len(stamps), last_tick)
        n = len(self.js.messages()) - first[0]
        self.assertEqual(n, (last_tick - first[1]) // MOCK_PERIOD_NS,
                         "measured_js: %d messages over %.2f simulated s" % (n, (last_tick - first[1]) * 1e-9))

    def test_03_the_probe_reads_the_pose_published_in_its_tick(self):
        kin = PsmKinematics.from_config()
        probe = SimulatedProbe(kin.probe_transform, ProbeParams.from_config(), NoiseModel("none", dwell_s=0.1))
        q = self.arm.measured_jp(max_age=1.0)
        goal = q + np.array([0.15, -0.1, 0.02, 0.0, 0.1, 0.0])
        start = len(self.readings)
        handle = self.arm.move_jp(goal)  # readings while the arm moves: each tick's pose differs
        self.assertTrue(handle.wait(timeout=30.0))
        poses = {stamp_ns(m): m for m in self.cp.messages()}
        moving = 0
        for m in self.readings.messages(start):
            pose = poses.get(stamp_ns(m))
            self.assertIsNotNone(pose, "no measured_cp stamped like the reading at %d ns" % stamp_ns(m))
            expected, _, _ = probe.read(pose_to_matrix(pose.pose), np.asarray(TARGET))
            self.assertAlmostEqual(m.cps, expected, delta=1e-9 * max(expected, 1.0))
            before = poses.get(stamp_ns(m) - MOCK_PERIOD_NS)
            if before is not None and not np.allclose(pose_to_matrix(before.pose), pose_to_matrix(pose.pose)):
                moving += 1
        self.assertGreater(moving, 0, "the arm did not move during the readings: the check proves nothing")

    def start_participant(self):
        before = set(self.me.participants())
        proc = subprocess.Popen(["rosrun", PKG, "lockstep_participant.py"], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        deadline = time.time() + 60.0
        while time.time() < deadline and proc.poll() is None:
            new = set(self.me.participants()) - before
            if new:
                return proc, new.pop()
            time.sleep(0.01)  # holding the clock while it starts
        proc.kill()
        self.fail("the participant did not join")

    def wait_dropped(self, name, timeout):
        """The clock's drop entry for ``name`` (idle meanwhile: the clock may run)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            report = lockstep_report()
            entries = [d for d in (report or {}).get("dropped", []) if d["name"] == name]
            if entries:
                return entries[0]
            lockstep.wait(None, 0.05)
        return None

    def test_04_a_participant_that_holds_the_clock_is_dropped(self):
        timeout = float(rospy.get_param("/sim_clock/participant_timeout"))
        proc, name = self.start_participant()
        try:
            t0 = rospy.get_rostime()
            entry = self.wait_dropped(name, 10 * timeout + 30.0)
            self.assertIsNotNone(entry, "%s held the clock and was not dropped" % name)
            self.assertIn("no acknowledgement", entry["reason"])
            self.assertTrue(wait_until(lambda: rospy.get_rostime() > t0, 30.0), "time did not run on")
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)

    def test_05_a_participant_whose_process_ends_is_dropped(self):
        proc, name = self.start_participant()
        os.kill(proc.pid, signal.SIGKILL)  # holding the clock, and gone without a word
        proc.wait(timeout=30)
        t0 = rospy.get_rostime()
        entry = self.wait_dropped(name, 60.0)
        self.assertIsNotNone(entry, "%s died and was not dropped" % name)
        self.assertIn("ended", entry["reason"])
        self.assertTrue(wait_until(lambda: rospy.get_rostime() > t0, 30.0), "time did not run on")


if __name__ == "__main__":
    rostest.rosrun(PKG, "lockstep_clock", TestLockstepClock, sys.argv)
