#!/usr/bin/env python3
"""rostest node (fault_injection.test): the localisation node's reaction to injected faults.

One mock PSM and one simulated probe run for the whole test, on the lockstep simulated clock
(``lockstep.py``: time advances when every node, this one included, has done its step), so the
reactions measured do not depend on the machine's load. Each scenario starts a fresh
``hybrid_localize.py`` (auto_confirm, the wall-clock age limits ``~max_js_age`` 0.2 s and
``~reading_timeout`` 1 s given explicitly), waits until the node's ``~status`` shows the phase
named, injects one fault on ``/mock_psm/fault/inject`` or ``/gamma_probe_sim/fault/inject`` in the
same turn, and checks:

- the node exits with the expected code, and its summary.json names the abort (``abort_kind``
  and ``abort_reason``);
- the reaction bound: the last ``servo_jp`` the mock received came at most ``bound`` seconds
  after the fault took effect (the mock's ``~fault/onset`` stamp);
- nothing was commanded after the abort (no ``servo_jp``/``move_jp`` stamped after ``t_abort``);
- the record is whole: steps.csv, report.png, and a run.bag that reads back with the node's
  status and the arm's operating_state in it.

Between scenarios the mock is restored (``resume``; after a FAULT: disable, enable, home).
Measured reaction times are printed as a table and written to
``<record_dir>/fault_injection_figures.json``. The lockstep clock must have dropped no
participant.
"""
import json
import os
import subprocess
import sys
import time
import unittest

import rospy
import rostest
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.arm_client import ArmClient
from dvrk_radioguide.ros.crtk import StringStamped
from dvrk_radioguide.ros.stack_episodes import hold_until_joined, wait_node
from dvrk_radioguide.run.run_record import read_summary

from rostest_helpers import Recorder, end_process, lockstep_report, wait_until

PKG = "dvrk_radioguide"
PERIOD = 0.1  # the node's control period (~rate 10 Hz)
PHASE_I, PHASE_II = "phase I (scan)", "phase II (policy)"

# name, mode, where to inject (status state/phase, minimum step), (node, fault), expected exit
# code, expected abort kinds (None: the run must end without an abort), reaction bound (s) from
# the fault's onset to the last servo_jp the mock received.
# Bounds: data older than the node's age limit (~max_js_age / ~max_cp_age, 0.2 s on a wall clock)
# must stop the commands within 3 control periods; a FAULT within 3 periods of its arrival; a
# probe that stops within 2 (the decision in flight finishes its stream, then nothing moves).
MAX_AGE = 0.2
READING_TIMEOUT = 1.0
STALE_BOUND = MAX_AGE + 3 * PERIOD
SCENARIOS = [
    ("p1_stop_publishing", "scan", ("running", PHASE_I, 5), ("mock", "stop_publishing"), 4,
     ("stale_js", "stale_cp"), STALE_BOUND),
    ("p1_stop_measured_cp", "scan", ("running", PHASE_I, 5), ("mock", "stop_measured_cp"), 4, ("stale_cp",),
     STALE_BOUND),
    ("p1_fault", "scan", ("running", PHASE_I, 5), ("mock", "fault"), 4, ("arm_state",), 3 * PERIOD),
    ("p1_nan_persist", "scan", ("running", PHASE_I, 5), ("mock", "nan_persist"), 4, ("bad_js",), STALE_BOUND),
    ("p1_wrong_names", "scan", ("running", PHASE_I, 5), ("mock", "wrong_names"), 4, ("bad_js",), STALE_BOUND),
    ("p1_time_backwards", "scan", ("running", PHASE_I, 5), ("mock", "time_backwards"), 4,
     ("time_backwards", "bad_js"), STALE_BOUND),
    ("p1_cps_stops", "scan", ("running", PHASE_I, 5), ("probe", "stop"), 4, ("stale_cps",), 2 * PERIOD),
    ("p1_one_nan_sample", "scan", ("running", PHASE_I, 5), ("mock", "nan"), 1, None, None),
    ("p1_joint_noise", "scan", ("running", PHASE_I, 5), ("mock", "noise 0.0002"), 1, None, None),
    # The dVRK bridge's repeats: each measured_js state twice, stamps equal up to 0.4 us.
    ("p1_repeat_stamps", "scan", ("running", PHASE_I, 5), ("mock", "repeat_stamps"), 1, None, None),
    ("p2_stop_publishing", "hybrid", ("running", PHASE_II, 2), ("mock", "stop_publishing"), 4,
     ("stale_js", "stale_cp"), STALE_BOUND),
    ("p2_fault", "hybrid", ("running", PHASE_II, 2), ("mock", "fault"), 4, ("arm_state",), 3 * PERIOD),
    ("p2_cps_stops", "hybrid", ("running", PHASE_II, 2), ("probe", "stop"), 4, ("stale_cps",), 2 * PERIOD),
    ("start_move_fault", "scan", ("moving_to_start", None, 0), ("mock", "fault"), 4, ("arm_state",), None),
]
# Runs that must go on after a benign fault stop at this many steps (exit 1: step limit).
CONTINUE_STEPS = 40


def status_of(msg):
    try:
        return json.loads(msg.data)
    except ValueError:
        return {}


class TestFaultInjection(unittest.TestCase):
    figures = []

    @classmethod
    def setUpClass(cls):
        rospy.init_node("rostest_fault_injection")
        lockstep.join(lockstep.OBSERVERS)
        lockstep_report()  # subscribed before any wait
        cls.record_base = rospy.get_param("/record_dir")
        if not os.path.isdir(cls.record_base):
            os.makedirs(cls.record_base)
        cls.arm = ArmClient("PSM1")
        cls.servo = Recorder("/PSM1/servo_jp", JointState)
        cls.move = Recorder("/PSM1/move_jp", JointState)
        cls.state_cmd = Recorder("/PSM1/state_command", StringStamped)
        cls.inject = {"mock": rospy.Publisher("/mock_psm/fault/inject", String, queue_size=5),
                      "probe": rospy.Publisher("/gamma_probe_sim/fault/inject", String, queue_size=5)}
        cls.onset = {"mock": Recorder("/mock_psm/fault/onset", String),
                     "probe": Recorder("/gamma_probe_sim/fault/onset", String)}
        assert not cls.arm.wait_for_connections(timeout=30.0), "the mock PSM does not answer"
        for pub in cls.inject.values():
            assert wait_until(lambda: pub.get_num_connections() > 0, 20.0), "no fault injection subscriber"

    def test_99_no_participant_dropped(self):
        report = lockstep_report()
        self.assertIsNotNone(report, "no report of the lockstep clock")
        self.assertEqual(report["dropped"], [], "the lockstep clock dropped a participant")

    @classmethod
    def tearDownClass(cls):
        path = os.path.join(cls.record_base, "fault_injection_figures.json")
        with open(path, "w") as stream:
            json.dump(cls.figures, stream, indent=1)
        print("\nfault | phase | exit | abort kind | reaction (ms) | bound (ms) | commands after abort | record")
        for f in cls.figures:
            print("%s | %s | %s | %s | %s | %s | %s | %s" % (
                f["name"], f["phase"], f["exit"], f["abort_kind"],
                "-" if f["reaction_s"] is None else "%.0f" % (1e3 * f["reaction_s"]),
                "-" if f["bound_s"] is None else "%.0f" % (1e3 * f["bound_s"]),
                f["commands_after_abort"], "intact" if f["record_intact"] else "BROKEN"))
        print("figures written to %s" % path)

    # -- helpers ----------------------------------------------------------------------------
    def restore_arm(self):
        """Clear injected faults; bring the arm back to ENABLED and homed (as an operator would)."""
        for node in ("mock", "probe"):
            self.inject[node].publish(String("resume"))
        time.sleep(0.3)
        state = self.arm.operating_state()
        if state is None or state[0] != "ENABLED" or not state[1]:
            if state is not None and state[0] == "FAULT":
                self.arm.disable(timeout=5.0)
            self.assertTrue(self.arm.enable(timeout=10.0), "the mock did not enable again")
            self.assertTrue(self.arm.home(timeout=30.0), "the mock did not home again")

    def start_node(self, name, mode, extra):
        record_dir = os.path.join(self.record_base, name)
        args = ["rosrun", PKG, "hybrid_localize.py", "__name:=hl_%s" % name, "_mode:=%s" % mode,
                "_auto_confirm:=true", "_record_dir:=%s" % record_dir, "_retract_mm:=0",
                "_max_js_age:=%g" % MAX_AGE, "_reading_timeout:=%g" % READING_TIMEOUT] + extra
        log = open(os.path.join(self.record_base, name + ".log"), "w")
        status = Recorder("/hl_%s/status" % name, String)
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        self.assertTrue(hold_until_joined(proc, "/hl_%s" % name, 120.0), "%s: the node never joined the lockstep "
                                                                      "(see %s.log)" % (name, name))
        return proc, status

    def run_scenario(self, name, mode, where, fault, code, kinds, bound):
        self.restore_arm()
        extra = ["_max_steps:=%d" % CONTINUE_STEPS] if kinds is None else []
        proc, status = self.start_node(name, mode, extra)
        state, phase, min_step = where
        try:
            def reached(m):
                s = status_of(m)
                return s.get("state") == state and (phase is None or s.get("phase") == phase) \
                    and int(s.get("step") or 0) >= min_step

            msg = status.wait_for(reached, 180.0)
            self.assertIsNotNone(msg, "%s: the node never reached %s (last status %s; see %s.log)" % (
                name, where, status.messages()[-1].data if len(status) else None, name))
            node_name, kind = fault
            onsets_before = len(self.onset[node_name])
            self.inject[node_name].publish(String(kind))
            self.assertTrue(self.onset[node_name].wait_count(1, 10.0, start=onsets_before), "no fault onset")
            t_onset = json.loads(self.onset[node_name].messages(onsets_before)[0].data)["t"]
            wait_node(proc, "/hl_%s" % name, 120.0)
            self.assertIsNotNone(proc.poll(), "%s: the node did not exit within 120 s of the fault" % name)
        finally:
            end_process(proc)
        final = status.wait_for(lambda m: status_of(m).get("record"), 10.0)
        self.assertIsNotNone(final, "%s: no final status with the record folder" % name)
        folder = status_of(final)["record"]
        self.assertTrue(wait_until(lambda: os.path.isfile(os.path.join(folder, "summary.json")), 10.0))
        summary = read_summary(folder)
        figure = {"name": name, "phase": phase or state, "exit": proc.returncode,
                  "abort_kind": summary.get("abort_kind"), "abort_reason": summary.get("abort_reason"),
                  "reaction_s": None, "bound_s": bound, "commands_after_abort": 0, "record_intact": False}
        self.figures.append(figure)
        self.assertEqual(proc.returncode, code, "%s: exit code %s, summary %s" % (
            name, proc.returncode, {k: summary.get(k) for k in ("outcome", "abort_kind", "abort_reason")}))
        if kinds is None:
            self.assertNotEqual(summary["outcome"], "aborted", "%s: aborted: %s" % (name, summary["abort_reason"]))
            if fault[1] == "repeat_stamps":
                # Ridden through: the repeats counted, none taken for a clock going backwards.
                rejected = summary["rejected_js"]
                self.assertGreater(rejected["repeated_js"], 0, "%s: no repeat seen: %s" % (name, rejected))
                self.assertEqual(rejected["time_backwards"], 0, "%s: %s" % (name, rejected))
        else:
            self.assertEqual(summary["outcome"], "aborted")
            self.assertIn(summary.get("abort_kind"), kinds, "%s: abort %s: %s" % (
                name, summary.get("abort_kind"), summary.get("abort_reason")))
            self.assertTrue(summary.get("abort_reason"))
            t_abort = summary["t_abort"]
            # Nothing commanded after the abort (stamps are set as each command is published).
            late = [m for m in self.servo.messages() + self.move.messages()
                    if m.header.stamp.to_sec() > t_abort + 1e-6]
            late += [m for m in self.state_cmd.messages() if m.header.stamp.to_sec() > t_abort + 1e-6]
            figure["commands_after_abort"] = len(late)
            self.assertEqual(late, [], "%s: %d commands after the abort" % (name, len(late)))
            if bound is not None:
                sent = [m.header.stamp.to_sec() for m in self.servo.messages() if m.header.stamp.to_sec() >= t_onset]
                reaction = (max(sent) - t_onset) if sent else 0.0
                figure["reaction_s"] = reaction
                self.assertLessEqual(reaction, bound, "%s: servo_jp went on %.3f s after the fault (bound %.3f s)"
                                     % (name, reaction, bound))
        figure["record_intact"] = self.record_intact(folder)
        self.assertTrue(figure["record_intact"], "%s: the record in %s is not whole" % (name, folder))

    def record_intact(self, folder):
        import rosbag

        for name in ("steps.csv", "report.png", "summary.json"):
            if not wait_until(lambda: os.path.isfile(os.path.join(folder, name)), 10.0):
                return False
        try:
            with rosbag.Bag(os.path.join(folder, "run.bag")) as bag:
                topics = set(bag.get_type_and_topic_info().topics)
                count = bag.get_message_count()
        except Exception:  # noqa: BLE001 - any failure to read the bag means the record is broken
            return False
        return count > 0 and "/PSM1/operating_state" in topics and any(t.endswith("/status") for t in topics)


def _make_test(scenario):
    def test(self):
        self.run_scenario(*scenario)
    test.__name__ = "test_%02d_%s" % (SCENARIOS.index(scenario), scenario[0])
    return test


for _scenario in SCENARIOS:
    _t = _make_test(_scenario)
    setattr(TestFaultInjection, _t.__name__, _t)


if __name__ == "__main__":
    rostest.rosrun(PKG, "fault_injection", TestFaultInjection, sys.argv)
