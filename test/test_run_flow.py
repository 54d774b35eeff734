"""The localisation run's whole operator flow without ROS: the run (run/localize_run.py) on the
fake transport (a fake clock, the pure mock PSM, the simulated probe, a scripted operator).

Localising runs of scan and hybrid mode with their complete record and the retract; the
controller's decisions bit-identical to the batched evaluation's controller fed the same
observations; each prompt, and a "no" there holding the arm (exit 3); Ctrl+C and Ctrl+D at a
prompt, Ctrl+C during the move to the start pose (CRTK hold) and during Phase I; a dry run that
commands nothing; the run loads without ROS, and the ROS edge's arm client and transport
provide the run's interfaces.
"""
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from dvrk_radioguide import paths
from dvrk_radioguide.control.controller import Observation
from dvrk_radioguide.control.enveloped import EnvelopedController
from dvrk_radioguide.control.modes import MODES
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.run import transport
from dvrk_radioguide.run.fake_transport import FakeTransport
from dvrk_radioguide.run.outcomes import EXIT_BAD_PARAMS, EXIT_LOCALIZED, EXIT_NOT_LOCALIZED, EXIT_OPERATOR
from dvrk_radioguide.run.run_record import file_sha256
from dvrk_radioguide.sim import evaluation
from dvrk_radioguide.sim.episodes import EpisodeSetup

from run_support import Run, TARGET, keep_torch_threads, record_is_complete, spy_decisions  # noqa: F401 - keep_torch_threads: autouse

RADIUS_M = 1e-3 * EpisodeSetup.from_config().radius_mm


# -- localising runs -------------------------------------------------------------------------------

def test_a_scan_run_localises_with_a_complete_record_then_retracts(tmp_path):
    r = Run(tmp_path)
    assert r.go() == EXIT_LOCALIZED
    s = r.summary
    assert s["outcome"] == "localized" and s["mode"] == "scan" and s["phase2_steps"] == 0
    assert s["steps"] == s["phase1_steps"] > 0 and record_is_complete(r.run.record_dir)
    # The controller's own stop rule, checked against the truth: the tip within the success radius.
    assert np.linalg.norm(np.array(s["final_tip_position"]) - TARGET) <= RADIUS_M
    # The flow, in order, and every decision streamed at the servo rate.
    states = r.states()
    order = ["connecting", "confirm_enable", "confirm_home", "homing", "confirm_start_pose", "moving_to_start",
             "confirm_run", "running", "holding", "localized", "confirm_retract", "retracting"]
    assert [st for i, st in enumerate(states) if i == 0 or st != states[i - 1]] == order
    arm = r.fake.fake_arm
    assert arm.sent["servo_jp"] == r.setup.ticks * (s["steps"] + 1) == s["safety"]["setpoints_checked"]
    assert [c[2] for c in r.commands(kinds=("state_command",))] == ["enable", "home"]
    # The bag: opened in the record folder before anything was published, closed at the end.
    assert r.fake.bag_path == os.path.join(r.run.record_dir, "run.bag") and r.fake.bag_closed
    assert r.fake.bag[0][1] == "~status" and s["files"]["bag"] == "run.bag"
    # The retract: one move_jp, after the run, 20 mm back along the probe axis.
    last_servo = max(i for i, c in enumerate(arm.commands) if c[1] == "servo_jp")
    assert [c[1] for c in arm.commands[last_servo + 1:]] == ["move_jp"]
    tip, axis = r.setup.kdl.probe_tip_axis(arm.mock.position)
    np.testing.assert_allclose(tip, np.array(s["final_tip_position"]) - 0.02 * axis, atol=1e-3)


def test_a_hybrid_run_uses_the_shipped_policy_and_localises(tmp_path):
    # No skip: a missing policy is a failure of this test (RunSetup raises StartupError).
    r = Run(tmp_path, mode="hybrid", retract_mm=0)
    assert r.go() == EXIT_LOCALIZED
    s = r.summary
    assert s["phase1_steps"] > 0 and s["phase2_steps"] > 0 and record_is_complete(r.run.record_dir)
    assert s["policy_sha256"] == file_sha256(paths.package_file("policies", "hybrid_ppo.pt"))
    assert np.linalg.norm(np.array(s["final_tip_position"]) - TARGET) <= RADIUS_M
    assert "phase II (policy)" in {st.get("phase") for _, st in r.fake.statuses}


@pytest.mark.parametrize("mode", ["scan", "hybrid"])
def test_the_run_decides_exactly_as_the_evaluations_controller(tmp_path, mode):
    r = Run(tmp_path, mode=mode, retract_mm=0, max_steps=120)
    controller = r.run.controller
    assert isinstance(controller, EnvelopedController) and type(controller.inner) is MODES[mode]
    seen = spy_decisions(controller)
    assert r.go() in (EXIT_LOCALIZED, EXIT_NOT_LOCALIZED)
    assert len(seen) > 10 and seen[0][1] is None and all(d is not None for _, d in seen[1:])
    # The batched evaluation's controller (its own factory, fresh kinematics), fed the same observations.
    kin = BatchedPsmKinematics.from_kinematics(PsmKinematics.from_config(), dtype=torch.float64, device="cpu")
    setting = EpisodeSetup.from_config().noise_setting(NoiseModel.from_config().kind)
    fresh = evaluation.make_mode_controller(mode, 1, kin, setting, "cpu")
    fresh.reset(seen[0][0])
    for obs, decision in seen[1:]:
        again = fresh.act(Observation(*obs))
        for name, a, b in zip(decision._fields, decision, again):
            assert torch.equal(torch.as_tensor(a), torch.as_tensor(b)), name


# -- the operator ------------------------------------------------------------------------------------

PROMPTS = ["Enable PSM1?", "Home PSM1?", "Touch registration", "Move PSM1 to the start pose", "Start the localisation"]


@pytest.mark.parametrize("k", range(len(PROMPTS)))
def test_each_prompt_asks_and_a_no_holds_the_arm(tmp_path, k):
    r = Run(tmp_path, answers=["y"] * k + ["n"], register_target=True)
    assert r.go() == EXIT_OPERATOR
    asked = r.operator.prompts
    assert len(asked) == k + 1 and all(p in q for p, q in zip(PROMPTS, asked))
    s = r.summary
    assert s["abort_kind"] == "operator" and "operator answered no" in s["abort_reason"]
    assert PROMPTS[k] in s["abort_reason"] and record_is_complete(r.run.record_dir)
    # Nothing commanded after the answer; before it, only what the answered prompts allowed.
    assert r.commands(after=s["t_abort"]) == []
    allowed = [["state_command"] * min(k, 2), ["move_jp"] if k > 3 else []]
    assert [c[1] for c in r.commands()] == allowed[0] + allowed[1]
    assert r.fake.status["state"] == "aborted"
    assert ("/gamma_probe_sim/target" in r.fake.params) == (k > 2)  # registered once its prompt had a yes


def test_every_prompt_says_what_moves_how_far_and_how_to_stop_in_labelled_units(tmp_path):
    r = Run(tmp_path, answers=["y"] * 7, register_target=True, max_steps=3, retract_mm=20)
    r.go()
    asked = dict(zip(PROMPTS + ["Retract"], r.operator.prompts))
    for question in r.operator.prompts:
        assert ("NOTHING MOVES" in question or "THE ARM MOVES" in question or "moves nothing" in question), question
        assert "Ctrl+C" in question, question
        assert not re.search(r"\[ *-?[0-9]", question), question  # no bare lists of numbers: values have units
    assert "insertion 80.0 mm" in asked["Move PSM1 to the start pose"] and "deg" in asked["Move PSM1 to the start pose"]
    assert re.search(r"to \([-0-9., ]+\) mm \([0-9.]+ mm away\)", asked["Move PSM1 to the start pose"])
    assert "-0.0" not in " ".join(r.operator.prompts)
    assert "insertion goes from 0.0 mm to 120.0 mm" in asked["Home PSM1?"]
    assert re.search(r"Retract the probe 20.0 mm .* from \([-0-9., ]+\) mm to \([-0-9., ]+\) mm", r.operator.prompts[-1])


@pytest.mark.parametrize("mode, phase, cap", [("scan", "phase I (scan)", 600), ("hybrid", "phase II (policy)", 150)])
def test_the_start_prompt_gives_the_step_counter_s_caps(tmp_path, mode, phase, cap):
    """The start prompt's "at most N" for a phase is the N of that phase's "step k/N" lines."""
    r = Run(tmp_path, answers=["y"] * 4, mode=mode, retract_mm=0)
    r.go()
    start = [q for q in r.operator.prompts if "Start the localisation" in q][0]
    counted = {int(m.group(1)) for line in r.lines if line.startswith("[" + phase)
               for m in [re.search(r"step +\d+/(\d+)", line)] if m}
    assert counted == {cap}
    assert ("%s at most %d" % (phase.split(" (")[0], cap)) in start


def test_touch_registration_writes_the_tip_to_the_parameter(tmp_path):
    r = Run(tmp_path, register_target=True, max_steps=2, retract_mm=0)
    assert r.go() == EXIT_NOT_LOCALIZED
    registered = r.fake.params["/gamma_probe_sim/target"]
    assert r.summary["registered_target"] == pytest.approx(registered)
    # Registered at the home pose, before the move to the start pose.
    np.testing.assert_allclose(registered, r.setup.kdl.probe_tip_axis([0, 0, 0.12, 0, 0, 0])[0], atol=1e-3)


def test_without_a_console_the_prompts_wait_for_remote_answers(tmp_path):
    r = Run(tmp_path, console=False, max_steps=2, retract_mm=0)
    t0 = r.fake.t
    r.fake.at(t0 + 3.0, lambda: r.fake.answer(True))  # enable, after 3 s of waiting
    r.fake.when(lambda f: f.status.get("state") == "confirm_home", lambda: r.fake.answer(False))
    assert r.go() == EXIT_OPERATOR
    assert any("waiting: no console on stdin" in line and "/hybrid_localize/confirm" in line for line in r.lines)
    enable = r.commands(kinds=("state_command",))
    assert [c[2] for c in enable] == ["enable"] and enable[0][0] >= t0 + 3.0
    assert "Home PSM1?" in r.summary["abort_reason"]


def test_retract_asked_after_the_run_a_no_keeps_the_outcome(tmp_path):
    r = Run(tmp_path, answers=["y", "y", "y", "y", "n"], max_steps=3)
    assert r.go() == EXIT_NOT_LOCALIZED
    assert "Retract the probe 20.0 mm" in r.operator.prompts[-1]
    assert r.summary["outcome"] == "not_localized" and "step limit" in r.summary["abort_reason"]
    assert r.fake.fake_arm.commands[-1][1] == "servo_jp"  # no move_jp after the run
    assert any("retract not done (operator)" in line for line in r.lines)


@pytest.mark.parametrize("key, words", [(KeyboardInterrupt, "Ctrl+C at the prompt"),
                                        (EOFError, "end of input (Ctrl+D)")])
def test_ctrl_c_and_ctrl_d_at_a_prompt(tmp_path, key, words):
    r = Run(tmp_path, answers=["y", key])
    assert r.go() == EXIT_OPERATOR
    s = r.summary
    assert s["abort_kind"] == "operator" and words in s["abort_reason"] and "Home PSM1?" in s["abort_reason"]
    assert [c[2] for c in r.commands()] == ["enable"]


def test_ctrl_c_during_the_move_to_the_start_pose_holds_the_arm(tmp_path):
    r = Run(tmp_path)
    arm = r.fake.fake_arm
    r.fake.when(lambda f: arm.sent["move_jp"] and f.t >= arm.commands[-1][0] + 0.2, r.fake.ctrl_c)
    assert r.go() == EXIT_OPERATOR
    s = r.summary
    assert s["abort_kind"] == "operator" and "the move to the start pose" in s["abort_reason"]
    # The shutdown hook sent CRTK hold while the move ran: the arm stopped short of the start pose.
    assert arm.sent["hold"] == 1 and not arm.mock.sm.is_busy
    assert 0.085 < arm.mock.position[2] < 0.12 - 1e-3
    assert any("sent hold at the shutdown" in line for line in r.lines)
    assert r.commands(after=s["t_abort"]) == [] and s["steps"] == 0


def test_ctrl_c_during_phase_one_stops_the_stream(tmp_path):
    r = Run(tmp_path)
    r.fake.when(lambda f: f.status.get("state") == "running" and f.status["step"] >= 3, r.fake.ctrl_c)
    assert r.go() == EXIT_OPERATOR
    s = r.summary
    assert s["abort_kind"] == "operator" and "shutdown (Ctrl+C)" in s["abort_reason"]
    assert s["phase1_steps"] >= 3 and record_is_complete(r.run.record_dir)
    assert r.commands(after=s["t_abort"]) == [] and r.fake.fake_arm.sent["hold"] == 0  # no move_jp ran
    assert r.fake.status["state"] == "aborted" and r.fake.status["abort_kind"] == "operator"


# -- dry run ---------------------------------------------------------------------------------------

def test_a_dry_run_commands_nothing(tmp_path):
    r = Run(tmp_path, dry_run=True, max_steps=5, fake={"arm_state": "homed"})
    q_before = r.fake.fake_arm.mock.position
    assert r.go() == EXIT_NOT_LOCALIZED
    s = r.summary
    arm = r.fake.fake_arm
    assert s["dry_run"] and arm.commands == [] and sum(arm.sent.values()) == 0
    assert len(r.fake.dry_setpoints) == s["safety"]["dry_run_setpoints"] == r.setup.ticks * s["steps"]
    np.testing.assert_allclose(arm.mock.position, q_before, atol=1e-12)
    assert any("DRY RUN" in line for line in r.lines) and s["t_last_command"] is None
    with pytest.raises(transport.CommandsDisabled):
        arm.servo_jp(q_before)


def test_a_dry_run_needs_an_enabled_homed_arm(tmp_path):
    r = Run(tmp_path, dry_run=True)
    assert r.go() == EXIT_BAD_PARAMS
    s = r.summary
    assert s["abort_kind"] == "dry_run_not_ready" and "enable and home the arm" in s["abort_reason"]
    assert r.fake.fake_arm.commands == []


# -- the transports ------------------------------------------------------------------------------------

def test_the_run_needs_no_ros():
    # The whole run and its fake world load without rospy (or the simulator and the training).
    code = ("import sys, dvrk_radioguide.run.localize_run, dvrk_radioguide.run.fake_transport\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rospy', 'rosbag', 'genpy') or "
            "m.startswith(('dvrk_radioguide.ros', 'dvrk_radioguide.sim', 'dvrk_radioguide.learning'))))")
    out = subprocess.run([sys.executable, "-c", code], check=True, stdout=subprocess.PIPE, universal_newlines=True)
    assert out.stdout.strip() == "[]"


def test_both_transports_provide_the_run_interface():
    from dvrk_radioguide.ros.arm_client import ArmClient
    from dvrk_radioguide.ros.localize_node import RosTransport

    for cls, base in ((ArmClient, transport.Arm), (RosTransport, transport.Transport)):
        missing = [name for name in base.__abstractmethods__ if not callable(getattr(cls, name, None))]
        assert missing == [], (cls.__name__, missing)
        assert issubclass(cls, base)
    assert not FakeTransport.__abstractmethods__
