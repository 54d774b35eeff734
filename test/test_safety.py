"""The safety envelope never emits a command that breaks it, whatever the controller asks."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.control.safety import SafetyEnvelope

START = np.array([0.0, 0.0, 0.08, 0.0, 0.0, 0.0])
KIN = PsmKinematics.from_config()


def make_envelope(**section):
    env = SafetyEnvelope(KIN, section or None, control_period_s=0.1)
    env.set_box(*KIN.probe_tip_axis(START))
    return env


ENV = make_envelope()
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
joint_offsets = st.lists(st.floats(-0.4, 0.4), min_size=6, max_size=6)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=joint_offsets, command=st.lists(any_float, min_size=6, max_size=6))
def test_nothing_emitted_breaks_the_envelope(offset, command):
    q_current = np.clip(START + np.asarray(offset) * [1, 1, 0.1, 1, 1, 1], ENV.lower, ENV.upper)
    q_out, verdict = ENV.filter(q_current, command)
    if q_out is None:
        assert verdict.status == "refused" and verdict.reason
        return
    assert verdict.status in ("ok", "clipped")
    assert ENV.acceptable(q_current, q_out)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offset=joint_offsets, command=st.lists(st.floats(-3, 3), min_size=6, max_size=6),
       late=st.floats(0.0, 0.1))
def test_a_compressed_stream_is_never_faster_than_the_envelope_allows(offset, command, late):
    """What the node streams: the filtered step, scheduled for a decision ``late`` s after the
    reading. Every tick's joint and tip speed stays within the per-cycle limits over a cycle."""
    from dvrk_radioguide.run.servo_stream import servo_schedule, servo_setpoints

    q_current = np.clip(START + np.asarray(offset) * [1, 1, 0.1, 1, 1, 1], ENV.lower, ENV.upper)
    q_out, _ = ENV.filter(q_current, command)
    if q_out is None:
        return
    stream = servo_setpoints(q_current, q_out, 10)
    fraction = ENV.step_fraction(q_current, stream)
    times = servo_schedule(10.0 + late, 10.1, 10, 0.01, margin=0.002, rate_fraction=fraction)
    setpoints = np.vstack([q_current, stream])
    # The previous stream's last setpoint left a cycle before this one's is due (10.098 - 0.1).
    dt = np.diff(np.concatenate([[9.998], times]))
    assert np.all(dt >= 0.005 - 1e-12)
    joint_speed = np.abs(np.diff(setpoints, axis=0)) / dt[:, None]
    assert np.all(joint_speed <= ENV.max_step / ENV.period + 1e-6)
    if np.any(dt < 0.01 - 1e-12):  # compressed: no tick's tip chord faster than the speed limit
        tips = np.array([KIN.probe_tip_axis(q)[0] for q in setpoints])
        tip_speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / dt
        assert np.all(tip_speed <= ENV.max_tip_step / ENV.period + 1e-6)


@settings(max_examples=200, deadline=None)
@given(state=st.lists(any_float, min_size=6, max_size=6), command=st.lists(any_float, min_size=6, max_size=6))
def test_arbitrary_states_are_refused_or_safe(state, command):
    q_out, verdict = ENV.filter(state, command)
    if q_out is not None:
        assert ENV.acceptable(np.asarray(state, dtype=float), q_out)
    else:
        assert verdict.status == "refused"


@pytest.mark.parametrize("bad", [[np.nan] * 6, [0.0] * 5, [np.inf, 0, 0.08, 0, 0, 0]])
def test_non_finite_or_short_commands_are_refused(bad):
    q_out, verdict = ENV.filter(START, bad)
    assert q_out is None and verdict.status == "refused" and "command" in verdict.reason


def test_small_command_passes_unchanged():
    command = START + [0.01, -0.01, 0.002, 0.05, 0.02, -0.02]
    q_out, verdict = ENV.filter(START, command)
    assert verdict.status == "ok"
    assert np.array_equal(q_out, command)


def test_large_step_is_clipped_per_joint_and_keeps_its_sign():
    command = START + [1.0, -1.0, 0.1, 0.0, 0.0, 0.0]
    q_out, verdict = ENV.filter(START, command)
    assert verdict.status == "clipped"
    step = q_out - START
    assert np.all(np.abs(step) <= ENV.max_step + 1e-12)
    assert step[0] > 0 and step[1] < 0 and step[2] > 0


def test_tip_speed_limit_shortens_the_step():
    env = make_envelope(max_tip_speed_m_s=0.01)  # 1 mm per 0.1 s cycle
    command = START + [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
    q_out, verdict = env.filter(START, command)
    assert verdict.status == "clipped" and "shortened" in verdict.reason
    moved = np.linalg.norm(KIN.probe_tip_axis(q_out)[0] - KIN.probe_tip_axis(START)[0])
    assert moved <= 0.001 + 1e-9
    # Shortened along the command's own direction.
    direction = (q_out - START) / np.linalg.norm(q_out - START)
    assert np.allclose(direction, [1, 0, 0, 0, 0, 0])


def test_box_stops_the_tip_at_its_wall():
    env = make_envelope(box_below_m=0.01, max_joint_step=[0.2, 0.2, 0.05, 1.6, 1.6, 1.6], max_tip_speed_m_s=1.0)
    q = START.copy()
    for _ in range(10):  # push down the shaft: the tip must stop within 10 mm below the start
        q_out, verdict = env.filter(q, q + [0, 0, 0.01, 0, 0, 0])
        if q_out is None:
            break
        q = q_out
    tip0 = KIN.probe_tip_axis(START)[0]
    assert (KIN.probe_tip_axis(q)[0] - tip0)[2] >= -0.01 - 1e-7


def test_joint_limit_margin_is_respected():
    q_out, _ = ENV.filter(START, START + [0, 0, -1.0, 0, 0, 0])
    assert q_out[2] >= psm_model.JOINT_LOWER[2] + ENV.cfg["joint_margin_m"] - 1e-12
    assert np.all(q_out >= ENV.lower) and np.all(q_out <= ENV.upper)


def test_arm_in_the_margin_band_is_brought_back_inward():
    in_band = START.copy()
    in_band[4] = psm_model.JOINT_UPPER[4] - 0.5 * ENV.cfg["joint_margin_rad"]  # wrist pitch
    command = in_band.copy()
    command[4] = psm_model.JOINT_UPPER[4] + 1.0  # further out still
    q_out, verdict = ENV.filter(in_band, command)
    assert verdict.status == "clipped" and q_out[4] == ENV.upper[4] < in_band[4]
    assert ENV.acceptable(in_band, q_out)


def test_arm_beyond_its_limits_or_outside_the_box_is_refused():
    beyond = START.copy()
    beyond[0] = psm_model.JOINT_UPPER[0] + 1e-3
    q_out, verdict = ENV.filter(beyond, START)
    assert q_out is None and "beyond its joint limits" in verdict.reason
    env = make_envelope(box_side_m=0.001)
    far = START + [0.2, 0, 0, 0, 0, 0]
    q_out, verdict = env.filter(far, far)
    assert q_out is None and "box" in verdict.reason


def test_unknown_config_key_is_an_error():
    from dvrk_radioguide.config import ConfigError

    with pytest.raises(ConfigError, match="max_tip_sped"):
        SafetyEnvelope(KIN, {"max_tip_sped": 0.1})


# -- the batched envelope (what every make_controller controller is wrapped in) -------------------
import torch  # noqa: E402

from dvrk_radioguide.control.safety import (STATUS_CLIPPED, STATUS_OK, STATUS_REFUSED,  # noqa: E402
                                    BatchedSafetyEnvelope, load_safety_config)
from dvrk_radioguide.sim.simulator import default_kinematics  # noqa: E402

BKIN = default_kinematics(torch.float64, "cpu")


def make_batched(n, **section):
    env = BatchedSafetyEnvelope(BKIN, n, section or None, control_period_s=0.1)
    tip, axis = KIN.probe_tip_axis(START)
    env.set_box(np.tile(tip, (n, 1)), np.tile(axis, (n, 1)))
    return env


def test_shipped_config_is_the_schema_default():
    from dvrk_radioguide.control.safety import SAFETY_SCHEMA

    assert load_safety_config() == {k: f.default for k, f in SAFETY_SCHEMA.items()}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(offsets=st.lists(joint_offsets, min_size=1, max_size=6),
       commands=st.lists(st.lists(any_float, min_size=6, max_size=6), min_size=6, max_size=6),
       tight=st.booleans())
def test_batched_filter_emits_only_acceptable_commands_and_agrees_with_the_single_arm_one(offsets, commands, tight):
    n = len(offsets)
    section = dict(max_tip_speed_m_s=0.02, box_side_m=0.05) if tight else {}
    single = make_envelope(**section)
    batched = make_batched(n, **section)
    q_cur = np.clip(START + np.asarray(offsets) * [1, 1, 0.1, 1, 1, 1], single.lower, single.upper)
    cmd = np.asarray(commands[:n], dtype=float)
    hold = q_cur + 1e-3
    q_out, status = batched.filter(torch.as_tensor(q_cur), torch.as_tensor(cmd), torch.as_tensor(hold))
    q_out, status = q_out.numpy(), status.numpy()
    for i in range(n):
        ref, verdict = single.filter(q_cur[i], cmd[i])
        if status[i] == STATUS_REFUSED:
            assert np.array_equal(q_out[i], hold[i])  # refused: the arm holds its last setpoint
            assert ref is None
        else:
            assert single.acceptable(q_cur[i], q_out[i]), (q_cur[i], cmd[i], q_out[i])
            assert ref is not None and np.allclose(ref, q_out[i], atol=1e-9)
            assert (status[i] == STATUS_CLIPPED) == (verdict.status == "clipped")


def test_batched_filter_passes_small_commands_unchanged_and_counts():
    env = make_batched(2)
    cur = torch.as_tensor(np.stack([START, START]))
    cmd = cur + torch.tensor([0.01, -0.01, 0.002, 0.05, 0.02, -0.02], dtype=torch.float64)
    cmd[1, 0] = np.nan
    q, status = env.filter(cur, cmd, cur)
    assert status.tolist() == [STATUS_OK, STATUS_REFUSED]
    assert torch.equal(q[0], cmd[0]) and torch.equal(q[1], cur[1])
    assert env.counts == {"ok": 1, "clipped": 0, "refused": 1}


def test_every_controller_is_behind_the_envelope_and_a_refused_arm_stops():
    from dvrk_radioguide.control.controller import Observation
    from dvrk_radioguide.probe.counting_noise import NoiseModel
    from dvrk_radioguide.control.modes import EnvelopedController, make_controller
    from dvrk_radioguide.probe.probe_model import ProbeParams

    ctrl = make_controller("scan", 2, BKIN, ProbeParams(), NoiseModel("paper"))
    assert isinstance(ctrl, EnvelopedController) and ctrl.mode == "scan"
    q = torch.as_tensor(np.stack([START, START]))
    tip, axis = BKIN.probe_tip_axis(q)
    obs = Observation(q, torch.zeros_like(q), tip, axis, torch.ones(2, dtype=torch.float64),
                      torch.ones(2, dtype=torch.float64), torch.zeros(2, dtype=torch.long))
    ctrl.reset(obs)
    first = ctrl.act(obs)
    assert not bool(first.done.any())
    # Arm 1's measured joints jump outside the limit margin: its command is refused, it holds
    # and is done (never localised); arm 0 goes on.
    bad_q = q.clone()
    bad_q[1, 0] = float(psm_model.JOINT_UPPER[0])
    tip, axis = BKIN.probe_tip_axis(bad_q)
    obs2 = obs._replace(q=bad_q, tip=tip, axis=axis, step=torch.ones(2, dtype=torch.long))
    second = ctrl.act(obs2)
    assert second.done.tolist() == [False, True] and not bool(second.localized[1])
    assert torch.equal(second.q_setpoint[1], first.q_setpoint[1])
    assert ctrl.refused.tolist() == [False, True]


def test_a_command_through_the_box_wall_holds_the_arm_where_it_is():
    env = make_envelope(box_below_m=0.01, max_joint_step=[0.2, 0.2, 0.05, 1.6, 1.6, 1.6], max_tip_speed_m_s=1.0)
    q = START.copy()
    for _ in range(200):  # push down the shaft: the steps shrink at the wall, then the arm holds
        q_out, verdict = env.filter(q, q + [0, 0, 0.01, 0, 0, 0])
        if "held" in verdict.reason:
            break
        q = q_out
    assert verdict.status == "clipped" and "held" in verdict.reason
    assert np.allclose(q_out, q, atol=1e-9) and env.acceptable(q, q_out)
    batched = BatchedSafetyEnvelope(BKIN, 1, dict(box_below_m=0.01, max_joint_step=[0.2, 0.2, 0.05, 1.6, 1.6, 1.6],
                                                 max_tip_speed_m_s=1.0), control_period_s=0.1)
    batched.set_box(*[v[None] for v in KIN.probe_tip_axis(START)])
    qb, status = batched.filter(torch.as_tensor(q[None]), torch.as_tensor((q + [0, 0, 0.01, 0, 0, 0])[None]),
                                torch.as_tensor(START[None]))
    assert status.tolist() == [STATUS_CLIPPED] and np.allclose(qb.numpy()[0], q_out, atol=1e-9)
