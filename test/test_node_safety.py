"""The robot node's fail-closed pieces, without ROS: measured_js validation, the watchdog run
before every command, the arm-name and namespace rules (the arm client's publishers under
/<arm>/, the node's own ones private), the private-parameter check (start-up errors, exit 2),
the v2 run-record keys of an abort, and the interruptible console read."""
import ast
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.config import ConfigError
from dvrk_radioguide.run.params import PARAMS, ParamError, read_params
from dvrk_radioguide.robot.arm_namespace import ARM_COMMAND_TOPICS, ArmNameError, arm_topic, check_arm_name
from dvrk_radioguide.run.watchdog import JointStateValidator, watchdog
from dvrk_radioguide.run.operator_console import read_line
from dvrk_radioguide.run.run_record import ABORT_KINDS, RunRecordError, make_summary, validate_summary

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src", "dvrk_radioguide")
NAMES = list(psm_model.JOINT_NAMES)
Q = [0.1, -0.2, 0.1, 0.3, -0.1, 0.05]


# -- measured_js validation ---------------------------------------------------------------------

def test_validator_accepts_and_reorders_good_samples():
    v = JointStateValidator()
    q, rej = v.check(NAMES, Q, 10.0)
    assert rej is None and np.allclose(q, Q)
    # 2.3 names, shuffled: reordered into the dVRK order.
    short = list(psm_model.JOINT_NAMES_23)
    order = [3, 0, 5, 1, 4, 2]
    q, rej = v.check([short[i] for i in order], [Q[i] for i in order], 10.01)
    assert rej is None and np.allclose(q, Q)
    assert v.accepted == 2 and v.consecutive == 0 and sum(v.counts.values()) == 0


@pytest.mark.parametrize("names, positions, reason", [
    (NAMES, [0.1, np.nan, 0.1, 0, 0, 0], "non_finite"),
    (NAMES, [0.1, 0, np.inf, 0, 0, 0], "non_finite"),
    (NAMES[:5], Q[:5], "wrong_length"),
    (NAMES, Q + [0.0], "wrong_length"),
    (["joint_%d" % i for i in range(6)], Q, "bad_names"),
    (NAMES[:5] + ["outer_yaw"], Q, "bad_names"),
])
def test_validator_rejects_bad_samples_with_a_reason(names, positions, reason):
    v = JointStateValidator()
    q, rej = v.check(names, positions, 1.0)
    assert q is None and rej[0] == reason and rej[1]
    assert v.counts[reason] == 1 and v.consecutive == 1 and v.accepted == 0


def test_validator_time_backwards_is_rejected_and_not_stored():
    v = JointStateValidator()
    assert v.check(NAMES, Q, 5.0)[1] is None
    for k in range(3):  # every later sample older than the last accepted one
        q, rej = v.check(NAMES, Q, 4.99 - 0.01 * k)
        assert q is None and rej[0] == "time_backwards"
    assert v.last_stamp == 5.0 and v.consecutive == 3 and v.counts["time_backwards"] == 3
    assert v.check(NAMES, Q, 5.0) == (None, None)  # an equal stamp is a repeat: no new sample
    assert v.consecutive == 3 and v.accepted == 1
    assert v.check(NAMES, Q, 5.01)[1] is None  # a newer one is accepted: the streak ends
    assert v.consecutive == 0 and v.counts["time_backwards"] == 3


@pytest.mark.parametrize("offset", [0.0, 0.4e-6, -0.4e-6, 0.99e-6, -0.99e-6])
def test_validator_a_repeated_stamp_is_no_new_sample(offset):
    """The dVRK bridge restamps a state it publishes twice within rounding, either way."""
    v = JointStateValidator()
    assert v.check(NAMES, Q, 5.0)[1] is None
    assert v.check(NAMES, Q, 5.0 + offset) == (None, None)
    assert v.repeats == 1 and v.accepted == 1 and v.consecutive == 0 and sum(v.counts.values()) == 0
    assert v.last_stamp == 5.0


def test_validator_a_real_step_back_is_still_refused():
    v = JointStateValidator()
    assert v.check(NAMES, Q, 5.0)[1] is None
    q, rej = v.check(NAMES, Q, 5.0 - 2e-6)
    assert q is None and rej[0] == "time_backwards" and v.repeats == 0


# -- the watchdog -------------------------------------------------------------------------------

OK_STATE = ("ENABLED", True, False)


def _wd(**over):
    args = dict(now=100.0, state=OK_STATE, js_received=99.95, cp_received=99.96, max_js_age=0.2, max_cp_age=0.2)
    args.update(over)
    return watchdog(**args)


def test_watchdog_passes_a_healthy_arm():
    assert _wd() is None
    assert _wd(cp_received=None, require_cp=False) is None
    assert _wd(state=("ENABLED", False, True), require_homed=False) is None
    assert _wd(new_warnings=['PSM1: command "resume" is not supported in state "ENABLED (HOMED)"']) is None


@pytest.mark.parametrize("over, kind, words", [
    (dict(state=None), "arm_state", "no operating_state"),
    (dict(state=("FAULT", True, False), new_errors=["PSM1: tracking error"]), "arm_state", "tracking error"),
    (dict(state=("DISABLED", False, False)), "arm_state", "DISABLED"),
    (dict(state=("PAUSED", True, False)), "arm_state", "PAUSED"),
    (dict(state=("ENABLED", False, False)), "not_homed", "homed"),
    (dict(new_errors=["PSM1: received [PSM1-PID: tracking error]"]), "arm_error", "tracking error"),
    (dict(new_warnings=["PSM1: servo_jp, arm not ready"]), "arm_error", "not ready"),
    (dict(js_received=99.7), "stale_js", "0.300 s old"),
    (dict(js_received=None), "stale_js", "no measured_js"),
    (dict(cp_received=99.75), "stale_cp", "measured_cp is 0.250 s old"),
    (dict(js_consecutive=3, js_rejection=("non_finite", "NaN positions")), "bad_js", "3 measured_js"),
    (dict(js_consecutive=3, js_rejection=("time_backwards", "older")), "time_backwards", "older"),
    # Stale with rejections since the last good sample: the rejection is the reason.
    (dict(js_received=99.7, js_consecutive=1, js_rejection=("bad_names", "names are not the PSM's")), "bad_js",
     "names are not the PSM's"),
])
def test_watchdog_names_each_fault(over, kind, words):
    verdict = _wd(**over)
    assert verdict is not None and verdict[0] == kind and words in verdict[1], verdict
    assert verdict[0] in ABORT_KINDS


def test_watchdog_tolerates_isolated_rejections_and_state_comes_first():
    assert _wd(js_consecutive=2, js_rejection=("non_finite", "NaN")) is None
    # A FAULT with stale data is reported as the FAULT (the cause), not the silence.
    verdict = _wd(state=("FAULT", True, False), js_received=90.0, cp_received=None)
    assert verdict[0] == "arm_state"


def test_stale_bound_stops_commands_within_three_control_periods():
    # With the default bound the first command refused after the last sample is at most
    # max_js_age + one servo period later: below three 0.1 s control periods.
    p = read_params({})
    servo_period = 1.0 / p["servo_rate"]
    last_sample = 50.0
    t = last_sample
    while _wd(now=t, js_received=last_sample, cp_received=t, max_js_age=p["max_js_age"]) is None:
        t += servo_period
    assert t - last_sample <= p["max_js_age"] + servo_period + 1e-9 < 3 * (1.0 / p["rate"])


# -- the arm's namespace --------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["PSM1", "PSM2", "PSM3", "/PSM1/", "psm_left2"])
def test_arm_names_accepted(name):
    assert check_arm_name(name) == name.strip("/")


@pytest.mark.parametrize("name", ["", "PSM1/x", "../PSM2", "1PSM", "PSM 1", "PSM1;rm", "~PSM1"])
def test_arm_names_refused_with_the_fix(name):
    with pytest.raises(ArmNameError, match="PSM1, PSM2 or PSM3"):
        check_arm_name(name)


def test_every_command_topic_is_under_the_arm():
    for arm in ("PSM1", "PSM2", "PSM3"):
        for name in ARM_COMMAND_TOPICS:
            assert arm_topic(arm, name) == "/%s/%s" % (arm, name)
    with pytest.raises(ArmNameError):
        arm_topic("PSM1", "../PSM2/servo_jp")


def _publisher_calls(path):
    tree = ast.parse(open(path).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "Publisher":
            yield node


def test_arm_client_publishes_only_through_arm_topic():
    calls = list(_publisher_calls(os.path.join(SRC, "ros", "arm_client.py")))
    assert len(calls) == len(ARM_COMMAND_TOPICS)
    for call in calls:
        first = call.args[0]
        assert isinstance(first, ast.Call) and getattr(first.func, "id", None) == "arm_topic", ast.dump(first)
        assert first.args[1].value in ARM_COMMAND_TOPICS


def test_localize_node_publishes_only_private_topics():
    # The ROS edge makes every publisher of its own through node_publishers (rospy.Publisher as
    # ``make``): all of them private, the dry-run stream only in a dry run.
    from dvrk_radioguide.ros.localize_node import node_publishers

    for dry_run in (False, True):
        made = []
        pubs = node_publishers(lambda name, kind, **kw: made.append((name, kind, kw)) or name, dry_run)
        names = [name for name, _, _ in made]
        assert names and all(name.startswith("~") and ".." not in name for name in names), names
        assert ("~dry_run/servo_jp" in names) == dry_run
        assert set(pubs) == {name[1:] for name in names}
        assert {"~status", "~cps_raw", "~cps_filtered", "~estimated_source", "~markers"} <= set(names)
    made = []
    node_publishers(lambda name, kind, **kw: made.append(name), True, names=("status",))
    assert made == ["~status"]


# -- start-up parameters --------------------------------------------------------------------------

def test_params_defaults_and_clock_dependent_bounds():
    p = read_params({})
    assert set(p) == set(PARAMS)
    assert p["arm"] == "PSM1" and p["dry_run"] is False and p["max_steps"] == 0
    assert p["max_js_age"] == pytest.approx(0.2) and p["max_cp_age"] == pytest.approx(0.2)
    assert p["reading_timeout"] == pytest.approx(1.0) and p["stream_margin"] == pytest.approx(0.002)
    s = read_params({}, use_sim_time=True, clock_step=0.005)
    assert s["max_js_age"] == pytest.approx(0.4) and s["reading_timeout"] == pytest.approx(4.0)
    assert s["stream_margin"] == pytest.approx(0.012)
    assert p["stream_min_spacing"] == pytest.approx(0.5) and p["servo_settle"] == pytest.approx(0.1)
    g = read_params({"max_js_age": 0.05, "auto_confirm": "true", "dry_run": 1, "rate": 20,
                     "start_joints": "[0, 0, 0.1, 0, 0, 0]", "policy": "", "activity_scale": ""})
    assert g["max_cp_age"] == 0.05 and g["auto_confirm"] is True and g["dry_run"] is True
    assert g["rate"] == 20.0 and g["start_joints"] == [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    assert g["activity_scale"] is None


@pytest.mark.parametrize("private, words", [
    ({"ratee": 5}, "unknown parameter ~ratee (did you mean ~rate?)"),
    ({"dryrun": True}, "did you mean ~dry_run?"),
    ({"rate": -1}, "~rate: -1.0 is out of range"),
    ({"rate": "fast"}, "~rate: expected a number"),
    ({"max_steps": 2.5}, "whole number"),
    ({"auto_confirm": "maybe"}, "~auto_confirm: expected true or false"),
    ({"start_joints": [0, 0, 0.1]}, "~start_joints: expected 6 finite joint values"),
    ({"arm": "PSM1/servo"}, "PSM1, PSM2 or PSM3"),
    ({"noise": "gauss"}, "~noise"),
    ({"rate": 200, "servo_rate": 100}, "~servo_rate"),
    ({"max_js_age": 0.0}, "~max_js_age"),
    ({"stream_min_spacing": 1.5}, "~stream_min_spacing: 1.5 is out of range"),
    ({"servo_settle": -0.1}, "~servo_settle: -0.1 is out of range"),
    ({"config": ["a"]}, "~config: expected a string"),
])
def test_params_errors_name_the_parameter_and_the_fix(private, words):
    with pytest.raises(ParamError) as info:
        read_params(private)
    text = str(info.value)
    assert words in text and "Fix:" in text
    assert isinstance(info.value, ConfigError) and "\n" not in text


# -- the record of an abort -----------------------------------------------------------------------

def _summary(**over):
    values = dict(mode="scan", outcome="aborted", abort_reason="measured_js is 0.3 s old", abort_kind="stale_js",
                  t_abort=12.5, t_last_command=12.31, dry_run=False, phase1_steps=3, phase2_steps=0, steps=3,
                  final_tip_position=None, estimated_target=None, estimate_sigma_mm=None, duration_s=4.0,
                  localization_duration_s=1.0, wall_duration_s=4.2, started_at="2025-01-01T00:00:00", arm="PSM1",
                  frame_id="PSM1_base", rate_hz=10.0, servo_rate_hz=100.0, use_sim_time=False,
                  config_path="/x.yaml", config_sha256="ab", policy_path=None, policy_sha256=None,
                  start_joints=[0, 0, 0.08, 0, 0, 0], registered_target=None, cycle_period=None, decision_time=None,
                  safety={"node_checked": 3, "node_clipped": 0, "node_refused": 0}, rejected_js={"non_finite": 1},
                  files={"bag": "run.bag", "steps": "steps.csv", "report": "report.png"})
    values.update(over)
    return make_summary(**values)


def test_abort_summary_keys():
    s = _summary()
    assert s["schema_version"] == 4 and s["abort_kind"] == "stale_js" and s["t_last_command"] < s["t_abort"]
    with pytest.raises(RunRecordError, match="abort_kind"):
        _summary(abort_kind=None)
    with pytest.raises(RunRecordError, match="abort_kind"):
        _summary(abort_kind="gremlins")
    # Defaults for a run without an abort; an old (version 1) record without the new keys still reads.
    ok = _summary(outcome="localized", abort_reason=None, abort_kind=None, t_abort=None)
    assert ok["dry_run"] is False
    old = json.loads(json.dumps(ok))
    for key in ("abort_kind", "t_abort", "t_last_command", "dry_run", "safety", "rejected_js"):
        del old[key]
    old["schema_version"] = 1
    validate_summary(old)
    old["schema_version"] = 2
    with pytest.raises(RunRecordError, match="missing"):
        validate_summary(old)
    # A version-2 record (before the start-up kinematics check) reads without that key only.
    v2 = json.loads(json.dumps(ok))
    del v2["kinematics_check"]
    v2["schema_version"] = 2
    validate_summary(v2)
    v2["schema_version"] = 3
    with pytest.raises(RunRecordError, match="kinematics_check"):
        validate_summary(v2)
    # A version-3 record (before the resolved controller config was kept) reads without it only.
    v3 = json.loads(json.dumps(ok))
    del v3["controller_config"]
    v3["schema_version"] = 3
    validate_summary(v3)
    v3["schema_version"] = 4
    with pytest.raises(RunRecordError, match="controller_config"):
        validate_summary(v3)


# -- the console read that Ctrl+C can interrupt -----------------------------------------------------

class _Out(object):
    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_read_line_returns_a_line_then_eof():
    r, w = os.pipe()
    os.write(w, b"yes\r\nno\n")  # typed ahead: "no" is not taken as the answer to the next question
    out = _Out()
    assert read_line("Move? ", fd=r, out=out) == "yes"
    assert out.text == "Move? "
    os.write(w, b"n")
    os.close(w)
    assert read_line("Again? ", fd=r, out=_Out()) == "n"  # a last line without its newline
    with pytest.raises(EOFError):
        read_line("Again? ", fd=r, out=_Out())
    os.close(r)


def test_read_line_stops_waiting_on_shutdown():
    r, w = os.pipe()
    polls = {"n": 0}

    def shutdown():
        polls["n"] += 1
        return polls["n"] > 2

    with pytest.raises(KeyboardInterrupt):
        read_line("Move? ", is_shutdown=shutdown, fd=r, out=_Out(), poll_s=0.01)
    assert polls["n"] == 3
    os.close(r)
    os.close(w)


def test_ros_evaluate_passes_node_parameters_as_given():
    from dvrk_radioguide.ros.ros_evaluate import _node_params

    assert _node_params(["stream_min_spacing=1", " rate = 20 "]) == {"stream_min_spacing": "1", "rate": "20"}
    assert _node_params([]) == {}
    with pytest.raises(SystemExit):
        _node_params(["stream_min_spacing"])


def test_ros_evaluate_judges_agreement_by_the_difference_of_the_two_runs():
    from dvrk_radioguide.ros.ros_evaluate import agreement_lines

    # 8 of 8 through ROS against 7 of 8 batched: the interval of the difference holds 0
    first, second = agreement_lines([True] * 8, [True] * 7 + [False])
    assert "8 of 8" in first and "7 of 8" in first and "they agree" in first
    assert "1 by ROS, 0 batched" in second and "p = 1.000" in second
    # 10 of 10 against 2 of 10 is a difference
    first, second = agreement_lines([True] * 10, [True] * 2 + [False] * 8)
    assert "they DIFFER" in first and "8 by ROS, 0 batched" in second and "p = 0.008" in second


def test_ros_evaluate_scores_a_budgeted_mode_by_probe_time():
    from dvrk_radioguide.ros.ros_evaluate import _node_run_params, _results
    from dvrk_radioguide.sim.evaluation import score

    # The activity and the budget reach the node as its own parameters, over --node-param.
    args = SimpleNamespace(node_param=["rate=10", "max_steps=5"], noise="poisson", activity_scale=4.0,
                           time_budget_s=20.0)
    assert _node_run_params(args, 200) == {"rate": "10", "noise": "poisson", "activity_scale": "4.0",
                                           "max_steps": "200"}
    assert _node_run_params(SimpleNamespace(**dict(vars(args), time_budget_s=None)), None)["max_steps"] == "5"
    # Episodes' scores as StackEpisodes.run gives them: the row's anytime figures by probe time.
    base = dict(hit_phase1=0, declared=False, declared_distance_mm=float("nan"), end_reason=0, steps=3000,
                phase1_steps=0, phase2_steps=3000, min_distance_mm=1.0, wall_s=1.0)
    scores = [dict(base, success=True, hit_phase2=250, hit_steps=250),
              dict(base, success=True, hit_phase2=900, hit_steps=900),
              dict(base, success=False, hit_phase2=0, hit_steps=0, min_distance_mm=9.0)]
    res = _results(scores, np.zeros((3, 3)), time_budget_s=300.0)
    row = score(res, "bayes", 30.0)
    assert row["time_budget_s"] == 300.0 and row["success_rate"] == pytest.approx(2 / 3.0)
    assert row["success_by_s"] == {"30": pytest.approx(1 / 3.0), "60": pytest.approx(1 / 3.0),
                                   "120": pytest.approx(2 / 3.0), "300": pytest.approx(2 / 3.0)}
    assert row["median_time_to_success_s"] == pytest.approx(57.5)
