"""Pure helpers of the localisation node: servo schedule and setpoints, jump check, estimate
geometry, retract pose, cone and colours, the operator prompts and console lines, run records
(summary schema, step log, scoring) and report.png."""
import io
import json
import math
import os

import numpy as np
import pytest

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.run.geometry import estimate_geometry, retract_pose
from dvrk_radioguide.run.markers import cone_segments, heat_colour
from dvrk_radioguide.run.outcomes import LocalizeError
from dvrk_radioguide.run.servo_stream import (next_reading_time, servo_jump_fraction, servo_jump_reason, servo_schedule,
                                              servo_setpoints, ticks_per_decision)
from dvrk_radioguide.run.operator_console import (OperatorAbort, Prompter, format_step_line, format_summary,
                                              parse_answer, stdin_is_console)
from dvrk_radioguide.run import run_record
from dvrk_radioguide.run.run_record import (END_CAP, END_DONE, END_FAULT, RunRecordError, StepLog, make_summary,
                                        new_record_dir, period_stats, read_steps, read_summary, score_record,
                                        validate_summary, write_summary)


# -- servo stream -------------------------------------------------------------------------------

def test_ticks_per_decision():
    assert ticks_per_decision(10.0, 100.0) == 10
    assert ticks_per_decision(20.0, 100.0) == 5
    with pytest.raises(LocalizeError):
        ticks_per_decision(10.0, 5.0)
    with pytest.raises(LocalizeError):
        ticks_per_decision(0.0, 100.0)


def test_schedule_ends_before_the_next_reading_at_the_nominal_spacing():
    t = servo_schedule(now=10.001, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002)
    assert len(t) == 10
    np.testing.assert_allclose(np.diff(t), 0.01)
    assert t[-1] == pytest.approx(10.098)
    assert t[0] >= 10.001


def test_schedule_of_a_late_decision_is_compressed_then_given_up():
    # 11 ms late: spacing shrinks to fit.
    t = servo_schedule(now=10.012, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002)
    assert t[0] == pytest.approx(10.012) and t[-1] == pytest.approx(10.098)
    assert np.all(np.diff(t) < 0.01)
    # 48 ms late: still fits at half the nominal spacing (the default floor).
    t = servo_schedule(now=10.05, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002)
    assert t[0] == pytest.approx(10.05) and t[-1] == pytest.approx(10.098)
    assert np.all(np.diff(t) >= 0.5 * 0.01 - 1e-12)
    # Later: nominal spacing from now (the reading after the next one is used).
    t = servo_schedule(now=10.06, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002)
    assert t[0] == pytest.approx(10.06)
    np.testing.assert_allclose(np.diff(t), 0.01)
    assert servo_schedule(5.0, None, 3, 0.01).tolist() == pytest.approx([5.0, 5.01, 5.02])


def test_schedule_never_compresses_a_step_faster_than_the_envelope_allows():
    # A step using 90 % of a cycle's allowance may be squeezed to 90 % of the nominal spacing,
    # no further: 24 ms late it would need 8.4 ms, so it goes at the nominal spacing.
    t = servo_schedule(now=10.022, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002,
                       rate_fraction=0.9)
    np.testing.assert_allclose(np.diff(t), 0.01)
    t = servo_schedule(now=10.012, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002,
                       rate_fraction=0.9)
    assert t[-1] == pytest.approx(10.098) and np.all(np.diff(t) >= 0.9 * 0.01 - 1e-12)
    # A step over the allowance (the arm lagged its setpoint) is never compressed.
    t = servo_schedule(now=10.012, next_reading=10.1, ticks=10, servo_period=0.01, margin=0.002,
                       rate_fraction=1.2)
    assert t[0] == pytest.approx(10.012)
    np.testing.assert_allclose(np.diff(t), 0.01)


def test_next_reading_is_predicted_from_the_least_delayed_stamp():
    # 10 Hz readings, each stamped late by its wake-up jitter (0-6 ms).
    jitter = [0.001, 0.006, 0.0, 0.003, 0.005]
    stamps = [10.0 + 0.1 * k + j for k, j in enumerate(jitter)]
    # The last reading came 5 ms late: the next is due at 10.5 (the on-time phase), not 10.505.
    assert next_reading_time(stamps, stamps[-1] + 0.075, 0.1) == pytest.approx(10.5)
    # Several readings ahead, and a stamp exactly at ``after`` counts.
    assert next_reading_time(stamps, 10.75, 0.1) == pytest.approx(10.8)
    assert next_reading_time([10.2], 10.2, 0.1) == pytest.approx(10.2)
    with pytest.raises(LocalizeError):
        next_reading_time([], 1.0, 0.1)
    with pytest.raises(LocalizeError):
        next_reading_time([1.0], 1.0, 0.0)


def test_setpoints_interpolate_linearly_to_the_goal():
    a = np.zeros(6)
    b = np.array([0.1, -0.2, 0.01, 0.3, 0.0, -0.1])
    sp = servo_setpoints(a, b, 10)
    assert sp.shape == (10, 6)
    np.testing.assert_allclose(sp[-1], b)
    np.testing.assert_allclose(np.diff(sp, axis=0), np.tile(b / 10, (9, 1)))
    with pytest.raises(LocalizeError):
        servo_setpoints(a, [np.nan] * 6, 10)


def test_jump_check():
    q = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    assert servo_jump_reason(q, q + 0.01, q) is None
    far = q.copy()
    far[4] += 0.95 * psm_model.SERVO_TRACKING_TOLERANCE[4]
    what, text = servo_jump_reason(q, far)
    assert what == "measured" and "outer_wrist_pitch" in text and "too far from the measured" in text
    assert servo_jump_fraction(q, far) == pytest.approx(0.95 / 0.9)
    assert servo_jump_fraction(q, q) == 0.0
    step = q.copy()
    step[2] += 0.6 * psm_model.SERVO_TRACKING_TOLERANCE[2]  # within 0.9 tol of measured, > 0.5 tol step
    what, text = servo_jump_reason(q, step, q_previous=q)
    assert what == "previous setpoint" and "outer_insertion" in text
    with pytest.raises(LocalizeError):
        servo_jump_reason(q, [np.nan] * 6)


# -- geometry -------------------------------------------------------------------------------------

def test_estimate_geometry():
    angle, dist = estimate_geometry([0, 0, 0], [0, 0, 1], [0, 0.01, 0.01])
    assert angle == pytest.approx(45.0)
    assert dist == pytest.approx(1e3 * math.sqrt(2) * 0.01)
    assert estimate_geometry([0, 0, 0], [0, 0, 1], [0, 0, -0.02])[0] == pytest.approx(180.0)


def test_retract_pose_moves_back_along_the_axis():
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # z axis (third column) = +y of the base
    pose[:3, 3] = [0.01, 0.02, -0.2]
    out = retract_pose(pose, 0.02)
    np.testing.assert_allclose(out[:3, 3], [0.01, 0.0, -0.2])
    np.testing.assert_allclose(out[:3, :3], pose[:3, :3])
    with pytest.raises(LocalizeError):
        retract_pose(pose, -1.0)


def test_cone_segments_lie_on_the_cone():
    tip, axis, half = np.array([0.0, 0.0, -0.1]), np.array([0.0, 0.0, -1.0]), math.radians(20.0)
    seg = cone_segments(tip, axis, half, 0.04, n=8)
    assert seg.shape == (32, 3)
    rim = seg[1::4]
    off = rim - tip
    cos = off.dot(axis) / np.linalg.norm(off, axis=1)
    np.testing.assert_allclose(np.degrees(np.arccos(cos)), 20.0, atol=1e-9)
    np.testing.assert_allclose(off.dot(axis), 0.04)


def test_heat_colour_runs_blue_to_red():
    assert heat_colour(0.0, 0.0, 1.0) == pytest.approx((0.1, 0.2, 0.9))
    assert heat_colour(1.0, 0.0, 1.0) == pytest.approx((0.9, 0.1, 0.1))
    assert heat_colour(5.0, 1.0, 1.0) == (0.5, 0.5, 0.5)  # flat range
    assert all(0 <= c <= 1 for c in heat_colour(0.5, 0.0, 1.0))


# -- operator console -----------------------------------------------------------------------------

def test_parse_answer():
    assert parse_answer(" Y ") is True and parse_answer("no") is False and parse_answer("maybe") is None


def _lines():
    out = []
    return out, out.append


def test_prompt_yes_no_and_retry():
    answers = iter(["what", "y", "n"])
    out, say = _lines()
    p = Prompter(input_fn=lambda prompt: next(answers), print_fn=say, console=True)
    assert p.confirm("Move the arm?") is True
    assert any("answer y or n" in line for line in out)
    assert p.confirm("Again?") is False


def test_prompt_eof_ctrl_c_and_shutdown_abort():
    def eof(_):
        raise EOFError

    def ctrl_c(_):
        raise KeyboardInterrupt

    with pytest.raises(OperatorAbort, match="Ctrl\\+D"):
        Prompter(input_fn=eof, print_fn=lambda s: None, console=True).confirm("Move?")
    with pytest.raises(OperatorAbort, match="Ctrl\\+C"):
        Prompter(input_fn=ctrl_c, print_fn=lambda s: None, console=True).confirm("Move?")
    # rospy swallows the KeyboardInterrupt: the answer comes back, but shutdown is set.
    with pytest.raises(OperatorAbort, match="shutdown"):
        Prompter(input_fn=lambda _: "y", print_fn=lambda s: None, console=True,
                 is_shutdown=lambda: True).confirm("Move?")


def test_auto_confirm_says_yes_without_reading():
    out, say = _lines()
    p = Prompter(auto_confirm=True, input_fn=lambda _: pytest.fail("read stdin"), print_fn=say)
    assert p.confirm("Home PSM1? THE ARM MOVES") is True
    assert "auto_confirm" in out[0]


def test_without_console_the_prompt_waits_for_a_remote_answer_or_shutdown():
    polls = {"n": 0}

    def remote():
        polls["n"] += 1
        return True if polls["n"] == 5 else None

    p = Prompter(input_fn=lambda _: pytest.fail("read stdin"), print_fn=lambda s: None, console=False,
                 remote=remote, sleep=lambda s: None)
    assert p.confirm("Move?") is True and polls["n"] == 5
    state = {"n": 0}

    def shutdown():
        state["n"] += 1
        return state["n"] > 3

    with pytest.raises(OperatorAbort, match="shutdown while waiting"):
        Prompter(input_fn=lambda _: pytest.fail("read stdin"), print_fn=lambda s: None, console=False,
                 is_shutdown=shutdown, sleep=lambda s: None).confirm("Move?")


def test_stdin_is_console():
    assert stdin_is_console(io.StringIO("y\n")) is False
    assert stdin_is_console(None) is False


def test_step_line():
    line = format_step_line("phase I (scan)", 12, 600, 3.214, 2.95, 12.34, None)
    assert "step   12/600" in line and "3.21" in line and "2.95" in line and "12.3" in line
    assert "distance       - mm" in line


# -- run records ----------------------------------------------------------------------------------

def _summary(**over):
    values = dict(mode="scan", outcome="localized", abort_reason=None, phase1_steps=10, phase2_steps=0, steps=10,
                  final_tip_position=np.array([0.01, 0.0, -0.2]), estimated_target=[0.01, 0.0, -0.201],
                  estimate_sigma_mm=0.3, duration_s=12.0, localization_duration_s=10.0, wall_duration_s=6.0,
                  started_at="2024-01-01T00:00:00", arm="PSM1", frame_id="PSM1_base", rate_hz=10.0,
                  servo_rate_hz=100.0, use_sim_time=True, config_path="/x/controller.yaml", config_sha256="ab",
                  policy_path=None, policy_sha256=None, start_joints=[0, 0, 0.08, 0, 0, 0], registered_target=None,
                  cycle_period=period_stats([0.0, 0.1, 0.2]), decision_time=None,
                  files={"bag": "run.bag", "steps": "steps.csv", "report": "report.png"})
    values.update(over)
    return make_summary(**values)


def test_summary_round_trip(tmp_path):
    s = _summary()
    path = write_summary(str(tmp_path), s)
    assert json.load(open(path))["final_tip_position"] == [0.01, 0.0, -0.2]
    back = read_summary(str(tmp_path))
    assert back == json.loads(json.dumps(s))
    for key in ("mode", "outcome", "phase1_steps", "phase2_steps", "final_tip_position", "estimated_target",
                "duration_s", "abort_reason", "config_sha256", "policy_sha256"):
        assert key in back


def test_summary_schema_errors():
    with pytest.raises(RunRecordError, match="outcome"):
        _summary(outcome="found")
    with pytest.raises(RunRecordError, match="abort_reason"):
        _summary(outcome="aborted", abort_reason=None)
    with pytest.raises(RunRecordError, match="final_tip_position"):
        _summary(final_tip_position=[0.0, float("nan"), 0.0])
    with pytest.raises(RunRecordError, match="unknown"):
        _summary(colour="red")
    s = dict(_summary())
    del s["mode"]
    with pytest.raises(RunRecordError, match="missing"):
        validate_summary(s)


def test_record_dirs_are_unique(tmp_path):
    import datetime

    when = datetime.datetime(2024, 5, 6, 7, 8, 9)
    a = new_record_dir(str(tmp_path), "scan", when)
    b = new_record_dir(str(tmp_path), "scan", when)
    assert a != b and os.path.isdir(a) and os.path.isdir(b)
    assert os.path.basename(a) == "20240506-070809_scan"


def _row(k, phase, tip):
    row = {c: 0.0 for c in run_record.STEP_COLUMNS}
    row.update(step=k, phase=phase, tip_x=tip[0], tip_y=tip[1], tip_z=tip[2], est_x=float("nan"))
    return row


def test_step_log_csv_round_trip(tmp_path):
    log = StepLog()
    for k in range(3):
        log.append(**_row(k + 1, 0, [0.0, 0.0, -0.1 - 0.01 * k]))
    path = log.write_csv(str(tmp_path / "steps.csv"))
    data = read_steps(path)
    np.testing.assert_allclose(data["tip_z"], [-0.1, -0.11, -0.12])
    assert np.isnan(data["est_x"]).all()
    # Wall-clock stamps (a robot run without simulated time) keep their milliseconds.
    log = StepLog()
    for k in range(2):
        log.append(**dict(_row(k + 1, 0, [0.0, 0.0, -0.1]), t_decision=1797200990.1234 + 0.1 * k,
                          t_obs=1797200990.2345 + 0.1 * k))
    data = read_steps(log.write_csv(str(tmp_path / "wall.csv")))
    np.testing.assert_allclose(np.diff(data["t_decision"]), [0.1], atol=1e-6)
    assert data["t_obs"][0] == pytest.approx(1797200990.2345, abs=1e-6)
    with pytest.raises(RunRecordError):
        log.append(step=1)


def test_score_record_like_the_evaluation():
    target = np.array([0.0, 0.0, -0.2])
    tips = [[0, 0, -0.15], [0, 0, -0.19], [0, 0, -0.197], [0, 0, -0.199]]  # 50, 10, 3, 1 mm
    phases = [0, 0, 1, 1]
    steps = {c: np.zeros(4) for c in run_record.STEP_COLUMNS}
    steps["phase"] = np.array(phases, float)
    for i, name in enumerate(("tip_x", "tip_y", "tip_z")):
        steps[name] = np.array([t[i] for t in tips], float)
    s = _summary(phase1_steps=2, phase2_steps=2, steps=4)
    sc = score_record(s, steps, target, [0, 0, -0.14])
    assert sc["success"] and sc["hit_phase1"] == 2 and sc["hit_phase2"] == 1
    assert sc["declared"] and sc["declared_distance_mm"] == pytest.approx(1.0)
    assert sc["end_reason"] == END_DONE and sc["min_distance_mm"] == pytest.approx(1.0)
    assert sc["hit_steps"] == 3  # probe time of the hit, in control steps of both phases
    # The Phase II cap: a hit after it does not count.
    assert not score_record(s, steps, target, [0, 0, -0.14], max_phase2_steps=0)["success"]
    # A mode judged by probe time: one budget over both phases (no phase caps), as run_episodes.
    budget = dict(max_phase1_steps=2, max_phase2_steps=2)
    assert score_record(s, steps, target, [0, 0, -0.14], max_steps=3, **budget)["hit_steps"] == 3
    assert not score_record(s, steps, target, [0, 0, -0.14], max_steps=2, **budget)["success"]
    capped = _summary(outcome="not_localized", abort_reason="step limit reached (...)")
    assert score_record(capped, steps, target, [0, 0, -0.14])["end_reason"] == END_CAP
    aborted = _summary(outcome="aborted", abort_reason="FAULT", abort_kind="arm_state")
    assert score_record(aborted, steps, target, [0, 0, -0.14])["end_reason"] == END_FAULT


def test_report_png(tmp_path):
    from dvrk_radioguide.run.run_report import write_report

    log = StepLog()
    for k in range(30):
        row = _row(k + 1, 0 if k < 20 else 1, [0.001 * k, 0.0, -0.15 - 0.001 * k])
        row.update(cps_raw=1.0 + k, cps_filtered=1.0 + 0.9 * k)
        log.append(**row)
    g = np.arange(25.0).reshape(5, 5)
    rounds = [{"alpha": math.radians(30), "blurred": g, "values": g, "peak": (4, 4)}]
    path = write_report(str(tmp_path / "report.png"), log.arrays(), rounds, dict(_summary()))
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    write_report(str(tmp_path / "empty.png"), StepLog().arrays(), [], dict(_summary(outcome="aborted",
                                                                                    abort_reason="Ctrl+C",
                                                                                    abort_kind="operator")))
    assert os.path.getsize(str(tmp_path / "empty.png")) > 1000


def test_format_summary_names_outcome_and_record():
    text = format_summary(dict(_summary(outcome="aborted", abort_reason="Ctrl+C", abort_kind="operator")), "/tmp/rec")
    assert "ABORTED (Ctrl+C)" in text and "/tmp/rec" in text and "(10.0, 0.0, -200.0) mm" in text
