#!/usr/bin/env python3
"""rostest node (localize_no_confirm.test): without auto_confirm and without stdin the node waits.

In order: the node reaches its first prompt (enable) and says on ~status that it waits; for the
next 5 s nothing reaches the mock PSM (no state_command, servo_jp or move_jp) and the arm stays
DISABLED; a 'no' on ~confirm aborts the run; its record folder holds a valid summary.json
(outcome aborted, the reason naming the answer), a rosbag that reads back, steps.csv and report.png.
On the lockstep simulated clock (``lockstep.py``), so that the 5 s are the node's 5 s however busy
the machine is; the clock must have dropped no participant.
"""
import json
import os
import sys
import unittest

import rospy
import rostest
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.crtk import StringStamped
from dvrk_radioguide.run.run_record import read_summary

from rostest_helpers import Recorder, lockstep_report, wait_until

#: How long the node must wait at its prompt with nothing sent (simulated s).
QUIET_S = 5.0

PKG = "dvrk_radioguide"


def status_of(msg):
    return json.loads(msg.data)


class TestNoConfirm(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_localize_no_confirm")
        lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        cls.status = Recorder("/hybrid_localize/status", String)
        cls.commands = [Recorder("/PSM1/servo_jp", JointState), Recorder("/PSM1/move_jp", JointState),
                        Recorder("/PSM1/state_command", StringStamped)]
        cls.arm = ArmClient("PSM1")
        cls.record_base = rospy.get_param("/record_dir")

    def test_01_waits_at_the_first_prompt(self):
        msg = self.status.wait_for(lambda m: status_of(m)["state"] == "confirm_enable", 60.0)
        self.assertIsNotNone(msg, "the node never reached its enable prompt")
        quiet_until = rospy.get_rostime() + rospy.Duration(QUIET_S)
        self.assertTrue(wait_until(lambda: rospy.get_rostime() >= quiet_until, 120.0))
        for rec in self.commands:
            self.assertEqual(len(rec), 0, "%s reached the mock while the node waited" % rec.topic)
        self.assertEqual(self.arm.operating_state()[0], "DISABLED")
        self.assertEqual(status_of(self.status.messages()[-1])["state"], "confirm_enable")

    def test_02_no_aborts_with_a_complete_record(self):
        pub = rospy.Publisher("/hybrid_localize/confirm", String, queue_size=1, latch=True)
        pub.publish(String("no"))
        done = self.status.wait_for(lambda m: status_of(m)["state"] == "aborted", 30.0)
        self.assertIsNotNone(done, "the node did not abort after 'no'")
        folder = status_of(done)["record"]
        self.assertTrue(wait_until(lambda: os.path.isfile(os.path.join(folder, "report.png")), 20.0))
        summary = read_summary(folder)
        self.assertEqual(summary["outcome"], "aborted")
        self.assertIn("operator answered no", summary["abort_reason"])
        self.assertEqual((summary["phase1_steps"], summary["phase2_steps"]), (0, 0))
        for rec in self.commands:
            self.assertEqual(len(rec), 0, "%s reached the mock" % rec.topic)
        import rosbag

        bag_path = os.path.join(folder, "run.bag")
        self.assertTrue(wait_until(lambda: os.path.isfile(bag_path), 20.0), "no closed run.bag")
        with rosbag.Bag(bag_path) as bag:
            topics = set(bag.get_type_and_topic_info().topics)
        self.assertIn("/hybrid_localize/status", topics)
        self.assertIn("/PSM1/operating_state", topics)
        self.assertTrue(os.path.isfile(os.path.join(folder, "steps.csv")))
        self.assertEqual(os.path.dirname(folder), os.path.abspath(self.record_base))


    def test_99_no_participant_dropped(self):
        report = lockstep_report()
        self.assertIsNotNone(report, "no report of the lockstep clock")
        self.assertEqual(report["dropped"], [], "the lockstep clock dropped a participant")


if __name__ == "__main__":
    rostest.rosrun(PKG, "localize_no_confirm", TestNoConfirm, sys.argv)
