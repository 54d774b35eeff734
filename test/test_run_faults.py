"""Fail-closed runs without ROS: the run (run/localize_run.py) on the fake transport with faults.

A watchdog abort for each fault kind injected during Phase I (exit 4, the abort kind in
summary.json, no command after the abort, the commands stopping within the documented bound of
the fault, the record whole); benign faults the run rides through; a FAULT during the move to
the start pose; the connection check naming what is missing (exit 2); bad parameters and files
exiting 2, with one message naming the fix, before any transport is made (nothing moves).
"""
import os

import pytest

from dvrk_radioguide import paths
from dvrk_radioguide.robot.kinematics import URDF_FILE
from dvrk_radioguide.run.fake_transport import FakeTransport
from dvrk_radioguide.run.localize_run import run_localization
from dvrk_radioguide.run.outcomes import EXIT_BAD_PARAMS, EXIT_NOT_LOCALIZED, EXIT_ROBOT
from dvrk_radioguide.run.run_record import ABORT_KINDS, read_summary

from run_support import PERIOD, TARGET, Run, keep_torch_threads, record_is_complete  # noqa: F401 - autouse

MAX_AGE = 0.2  # ~max_js_age / ~max_cp_age on a wall clock
STALE_BOUND = MAX_AGE + 3 * PERIOD

# fault, Phase I step it is injected at, the abort kind, bound (s) from the fault to the last
# servo_jp (docs/safety.md). A small first step (step 1) for measured_js going silent: after a
# large one the frozen pose fails the servo-jump check first (the next test).
FAULTS = [
    ("stop_publishing", 1, "stale_js", STALE_BOUND),
    ("stop_measured_cp", 3, "stale_cp", STALE_BOUND),
    ("fault", 3, "arm_state", 3 * PERIOD),
    ("error_text", 3, "arm_error", 3 * PERIOD),
    ("unhome", 3, "not_homed", 3 * PERIOD),
    ("nan_persist", 3, "bad_js", STALE_BOUND),
    ("wrong_names", 3, "bad_js", STALE_BOUND),
    ("time_backwards", 3, "time_backwards", STALE_BOUND),
    ("probe_stop", 3, "stale_cps", 2 * PERIOD),
    # The bridge republishing its last state for ever: no new sample, stale by the age limit.
    ("repeat_only", 1, "stale_js", STALE_BOUND),
]


def _inject_in_phase_one(r, kind, step=3):
    onset = []

    def inject():
        onset.append(r.fake.t)
        r.fake.inject(kind)

    r.fake.when(lambda f: f.status.get("state") == "running" and f.status["step"] >= step, inject)
    return onset


@pytest.mark.parametrize("kind, step, abort_kind, bound", FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_aborts_phase_one_and_stops_the_commands(tmp_path, kind, step, abort_kind, bound):
    r = Run(tmp_path, retract_mm=0)
    onset = _inject_in_phase_one(r, kind, step)
    assert r.go() == EXIT_ROBOT
    s = r.summary
    assert s["outcome"] == "aborted" and s["abort_kind"] == abort_kind and abort_kind in ABORT_KINDS
    assert s["abort_reason"] and r.fake.status["abort_kind"] == s["abort_kind"]
    # No command after the abort, and none later than the bound after the fault.
    assert r.commands(after=s["t_abort"]) == []
    sent = [t for t, name, _ in r.commands(kinds=("servo_jp",)) if t >= onset[0]]
    assert max(sent, default=onset[0]) - onset[0] <= bound
    assert s["t_last_command"] <= s["t_abort"] and record_is_complete(r.run.record_dir)
    assert r.fake.fake_arm.sent["hold"] == 0  # a robot or sensor fault sends nothing more
    assert any(line.startswith("[localize] ABORTED (%s)" % s["abort_kind"]) for line in r.lines)


def test_a_frozen_joint_state_the_arm_has_left_fails_the_jump_check(tmp_path):
    # measured_js stops just before a large Phase I step: the next decision still finds the last
    # sample younger than ~max_js_age, and its first setpoint is too far from that frozen pose.
    r = Run(tmp_path, retract_mm=0)
    onset = _inject_in_phase_one(r, "stop_publishing", 3)
    assert r.go() == EXIT_ROBOT
    s = r.summary
    assert s["abort_kind"] == "servo_jump" and "too far from the measured" in s["abort_reason"]
    assert s["t_abort"] - onset[0] <= MAX_AGE and r.commands(after=s["t_abort"]) == []


def test_an_arm_that_trails_its_stream_is_waited_for_not_jumped_over(tmp_path):
    # A slower servo loop (5 Hz bandwidth, half the mock's) still follows the Phase I reorients
    # but ends a large one farther behind its last setpoint than the jump check allows: the first
    # setpoint of the next decision waits for it (nothing sent meanwhile) instead of aborting.
    slow = {"joint_model": {"bandwidth_hz": 5.0}}
    r = Run(tmp_path / "no_wait", retract_mm=0, servo_settle=0.0, fake=slow)
    assert r.go() == EXIT_ROBOT
    assert r.summary["abort_kind"] == "servo_jump" and "too far from the measured" in r.summary["abort_reason"]
    assert r.summary["safety"]["jump_fraction_max"] > 1.0
    r = Run(tmp_path / "wait", retract_mm=0, fake=slow)
    assert r.go() == 0
    s = r.summary
    assert s["outcome"] == "localized" and s["safety"]["settle_waits"] >= 1
    assert s["safety"]["jump_fraction_max"] > 1.0  # the first look: the arm had not arrived yet
    assert r.fake.fake_arm.operating_state()[0] == "ENABLED"  # the arm never faulted


def test_a_fault_names_the_error_text_and_the_state(tmp_path):
    r = Run(tmp_path, retract_mm=0)
    _inject_in_phase_one(r, "fault")
    r.go()
    assert "FAULT" in r.summary["abort_reason"] and "fault injected by the test" in r.summary["abort_reason"]


@pytest.mark.parametrize("kind, counter", [("nan", "non_finite"), ("probe_nan", "rejected_readings")])
def test_one_bad_sample_is_rejected_and_the_run_goes_on(tmp_path, kind, counter):
    r = Run(tmp_path, retract_mm=0, max_steps=8)
    _inject_in_phase_one(r, kind)
    assert r.go() == EXIT_NOT_LOCALIZED
    s = r.summary
    assert s["outcome"] == "not_localized" and s["steps"] == 8 and s["rejected_js"][counter] == 1


def test_repeated_stamps_of_the_dvrk_bridge_are_ridden_through(tmp_path):
    """Every state published twice, the second stamped 0.4 us earlier or later (the dVRK bridge's
    restamping): no sample is rejected, the repeats are counted, the run localises."""
    r = Run(tmp_path, retract_mm=0)
    r.fake.inject("repeat_stamps")
    assert r.go() == 0
    s = r.summary
    assert s["outcome"] == "localized"
    assert s["rejected_js"]["time_backwards"] == 0 and s["rejected_js"]["repeated_js"] > 100
    assert s["rejected_js"]["repeated_js"] >= s["rejected_js"]["accepted_js"] - 2


def test_a_fault_during_the_move_to_the_start_pose_aborts_it(tmp_path):
    r = Run(tmp_path)
    arm = r.fake.fake_arm
    r.fake.when(lambda f: arm.sent["move_jp"] and f.t >= arm.commands[-1][0] + 0.1, lambda: r.fake.inject("fault"))
    assert r.go() == EXIT_ROBOT
    s = r.summary
    assert s["abort_kind"] == "arm_state" and "the move to the start pose" in s["abort_reason"]
    assert r.commands(after=s["t_abort"]) == [] and arm.sent["hold"] == 0 and s["steps"] == 0


# -- the connection check ------------------------------------------------------------------------

@pytest.mark.parametrize("fake, kind, words", [
    ({"arm_present": False}, "no_arm", "/PSM1/operating_state"),
    ({"probe_present": False}, "no_probe", "/gamma_probe/reading"),
])
def test_the_connection_check_names_what_is_missing(tmp_path, fake, kind, words):
    r = Run(tmp_path, connect_timeout=2.0, fake=fake)
    assert r.go() == EXIT_BAD_PARAMS
    s = r.summary
    assert s["abort_kind"] == kind and words in s["abort_reason"] and "Fix:" in s["abort_reason"]
    assert r.fake.fake_arm.commands == [] and record_is_complete(r.run.record_dir)
    assert any(line == "[localize] record: %s" % r.run.record_dir for line in r.lines)


# -- start-up: bad parameters and files ---------------------------------------------------------------

def _files(tmp_path):
    yaml_file = tmp_path / "not_a_policy.yaml"
    yaml_file.write_text("policy: true\n")
    bad_config = tmp_path / "controller.yaml"
    bad_config.write_text("scan:\n  max_stepz: 3\n")
    return str(yaml_file), str(bad_config)


@pytest.mark.parametrize("private, words", [
    ({"ratee": 5}, "did you mean ~rate?"),
    ({"rate": -1}, "~rate: -1.0 is out of range"),
    ({"mode": "scna"}, "~mode: 'scna' is not available"),
    ({"mode": "hybrid", "policy": "/nope/policy.pt"}, "does not exist"),
    ({"mode": "hybrid", "policy": "YAML"}, "not_a_policy.yaml"),
    ({"mode": "scan", "policy": "/nope/policy.pt"}, "uses no policy"),
    ({"config": "BAD_CONFIG"}, "max_stepz"),
    ({"urdf": "/nope.urdf"}, "the PSM URDF (~urdf) /nope.urdf does not exist"),
    ({"start_joints": [0, 0, 0.3, 0, 0, 0]}, "outside the PSM's joint limits"),
    ({"start_joints": [0, 0, 0.0, 0, 0, 0]}, "breaks the safety envelope"),
    ({"arm": "PSM1/x"}, "not an arm name"),
    ({"instrument": "PROGRASP"}, "~instrument: 'PROGRASP' is not"),
    ({"instrument": "LARGE_NEEDLE_DRIVER:400006", "urdf": "SHIPPED_URDF"}, "differ by 52.4 mm at the jaw tip"),
])
def test_bad_parameters_exit_2_before_anything_moves(tmp_path, capsys, private, words):
    yaml_file, bad_config = _files(tmp_path)
    files = {"YAML": yaml_file, "BAD_CONFIG": bad_config, "SHIPPED_URDF": paths.package_file(*URDF_FILE)}
    private = {k: files.get(v, v) if isinstance(v, str) else v
               for k, v in private.items()}
    private.update(record_dir=str(tmp_path / "records"), auto_confirm=True)
    made, failed = [], []
    code = run_localization(private, False, 0.005, make_transport=lambda setup: made.append(setup),
                            startup_failed=failed.append)
    assert code == EXIT_BAD_PARAMS and made == []  # no transport: no arm client, nothing commanded
    err = capsys.readouterr().err
    assert err.startswith("hybrid_localize: cannot start: ") and err.count("\n") == 1
    fix = "retrain it" if "policy" in private and private["policy"].endswith(".yaml") else "Fix:"
    assert words in err and fix in err and failed == [err.split("cannot start: ", 1)[1].strip()]
    assert not os.path.exists(private["record_dir"])  # no record folder either


def test_the_node_runs_from_its_parameters_to_its_exit_code(tmp_path):
    made = []

    def make_transport(setup):
        made.append(FakeTransport(TARGET, guard=setup.envelope.check_setpoint, commands=not setup.dry_run))
        return made[-1]

    lines = []
    code = run_localization({"mode": "scan", "auto_confirm": True, "max_steps": 4, "retract_mm": 0,
                             "record_dir": str(tmp_path)}, False, 0.005, make_transport, say=lines.append)
    assert code == EXIT_NOT_LOCALIZED and len(made) == 1 and made[0].bag_closed
    folder = made[0].status["record"]
    assert os.path.dirname(folder) == str(tmp_path) and record_is_complete(folder)
    summary = read_summary(folder)  # both durations on the transport's clocks (wall: with the set-up)
    assert summary["wall_duration_s"] >= summary["duration_s"] > 0
    assert any(line.startswith("==== localisation summary") for line in lines)


# -- the start-up kinematics check (issue: the instrument in use) ------------------------------

LND = "LARGE_NEEDLE_DRIVER:400006"


def test_a_console_with_another_instrument_is_refused_before_anything_moves(tmp_path):
    """The console runs a Large Needle Driver, the node believes the ProGrasp: exit 2 after the
    enable, which moves nothing; the message names the console's instrument and the fix."""
    r = Run(tmp_path, fake=dict(instrument=LND))
    assert r.go() == EXIT_BAD_PARAMS
    s = r.summary
    assert s["outcome"] == "aborted" and s["abort_kind"] == "kinematics"
    assert LND in s["abort_reason"] and "_instrument:=%s" % LND in s["abort_reason"]
    check = s["kinematics_check"]  # 50.8 mm of shaft and 1.6 mm of wrist-yaw a
    assert check["ok"] is False and abs(check["position_error_mm"] - 52.4) < 0.1
    assert r.commands(kinds=("servo_jp", "move_jp", "hold")) == []
    sent = [payload for _, name, payload in r.commands(kinds=("state_command",))]
    assert sent == ["enable"]  # enabled to read the joints (the dVRK sends none while disabled), not homed
    assert r.fake.fake_arm.mock.position[2] == 0.0


def test_the_instrument_of_the_console_passes_and_is_recorded(tmp_path):
    r = Run(tmp_path, retract_mm=0, max_steps=5, instrument=LND, fake=dict(instrument=LND))
    assert r.go() == EXIT_NOT_LOCALIZED
    check = r.summary["kinematics_check"]
    assert check["ok"] and check["instrument"] == LND and check["samples"] == 5
    assert check["position_error_mm"] < 1e-3
    assert any("kinematics (%s) agree" % LND in line for line in r.lines)

