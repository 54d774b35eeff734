"""The batch-of-one fast paths give what the general code gives, to the bit.

The closed loop is chaotic at the level of rounding: one ulp in an IK solution, a fit or a
forward kinematics result grows to 1e-7 .. 1e-1 rad in the setpoints within an episode. So
every speed-up of the controller step keeps the arithmetic exactly, and these tests hold each
fast path equal (``torch.equal``, not a tolerance) to the general path or to the formula it
replaced.
"""
import math

import numpy as np
import pytest
import torch

from dvrk_radioguide.robot import batched_kinematics, psm_model
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.control.angle_module import FD_STEP_RAD, AngleModule
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.control.modes import controller_config, make_controller
from dvrk_radioguide.control.observation import ObservationBuilder
from dvrk_radioguide.control.policy_file import load_policy
from dvrk_radioguide.control.policy_network import sequential_forward
from dvrk_radioguide.paths import package_file
from dvrk_radioguide.probe.probe_model import angle_factor, detection_geometry, expected_cps_dist_angle, geometric_term
from dvrk_radioguide.control.safety import STATUS_CLIPPED, STATUS_OK, STATUS_REFUSED, BatchedSafetyEnvelope, \
    load_safety_config
from dvrk_radioguide.sim.simulator import BatchedSimulator, default_kinematics

torch.set_num_threads(1)

KIN = default_kinematics(torch.float64, "cpu")
START = np.array([0.0, 0.0, 0.08, 0.0, 0.0, 0.0])


def _general(env):
    env._filter_one = lambda *args: None  # this instance takes the batched path at N = 1
    return env


def _pair(**section):
    cfg = dict(load_safety_config(), **section)
    return BatchedSafetyEnvelope(KIN, 1, cfg), _general(BatchedSafetyEnvelope(KIN, 1, cfg))


def _row(x):
    return torch.as_tensor(np.asarray(x, dtype=float)).reshape(1, 6)


def _same(a, b):
    return torch.equal(a[0], b[0]) and a[0].dtype == b[0].dtype and tuple(a[0].shape) == tuple(b[0].shape) \
        and torch.equal(a[1], b[1])


# -- the safety envelope ----------------------------------------------------------------------

def test_envelope_fast_path_equals_the_batched_path():
    rng = np.random.default_rng(7)
    tip, axis = KIN.probe_tip_axis(_row(START))
    seen = set()
    for trial in range(600):
        section = [{}, dict(max_tip_speed_m_s=0.02, box_side_m=0.05), dict(box_below_m=0.01)][trial % 3]
        fast, general = _pair(**section)
        if trial % 5:
            fast.set_box(tip, axis)
            general.set_box(tip, axis)
        cur = np.clip(START + rng.normal(0.0, 0.3, 6) * [1, 1, 0.1, 1, 1, 1], psm_model.JOINT_LOWER,
                      psm_model.JOINT_UPPER)
        cmd = cur + rng.normal(0.0, 1.0, 6) * [0.05, 0.05, 0.005, 0.3, 0.3, 0.3] * rng.choice([0.1, 1.0, 10.0])
        if trial % 41 == 1:
            cmd[2] = np.nan
        if trial % 53 == 2:
            cur[0] = np.inf
        hold = _row(cur + 1e-3)
        a = fast.filter(_row(cur), _row(cmd), hold)
        b = general.filter(_row(cur), _row(cmd), hold)
        assert _same(a, b), (trial, cur, cmd, a, b)
        assert fast.counts == general.counts
        seen.add(int(b[1][0]))
    assert seen == {STATUS_OK, STATUS_CLIPPED, STATUS_REFUSED}


def test_envelope_fast_path_edge_cases():
    tip, axis = KIN.probe_tip_axis(_row(START))
    q = _row(START)
    cases = [
        ({}, START, START + [0.01, 0, 0, 0, 0, 0]),                      # ok, unchanged
        ({}, START, START + [0.5, 0, 0, 0, 0, 0]),                       # per-joint step clip
        (dict(max_tip_speed_m_s=0.0), START, START + [0.01, 0, 0, 0, 0, 0]),  # no halving helps: refused
        ({}, psm_model.JOINT_UPPER, psm_model.JOINT_UPPER),              # inside the margin already
        (dict(box_side_m=0.0, box_below_m=0.0, box_above_m=0.0), START, START + [0.1, 0, 0, 0, 0, 0]),
    ]
    for section, cur, cmd in cases:
        fast, general = _pair(**section)
        fast.set_box(tip, axis)
        general.set_box(tip, axis)
        assert _same(fast.filter(_row(cur), _row(cmd), q), general.filter(_row(cur), _row(cmd), q))
    # no q_hold: a refused arm gets its measured joints (NaN included), as on the batched path
    fast, general = _pair()
    bad = _row([np.nan, 0, 0.08, 0, 0, 0])
    a, b = fast.filter(bad, q), general.filter(bad, q)
    assert torch.equal(a[1], b[1]) and bool(torch.isnan(a[0][0, 0])) and torch.equal(a[0][:, 1:], b[0][:, 1:])
    # a start pose that is not finite: no usable box, everything refused
    fast, general = _pair()
    for env in (fast, general):
        env.set_box(torch.full((1, 3), float("nan"), dtype=torch.float64), axis)
    assert _same(fast.filter(q, q + 0.001, q), general.filter(q, q + 0.001, q))
    assert int(fast.filter(q, q, q)[1][0]) == STATUS_REFUSED


def test_envelope_fast_path_sees_a_new_or_edited_box():
    fast, general = _pair(box_side_m=0.01)
    q = _row(START)
    move = _row(START + [0.0, 0.0, 0.0, 0.0, 0.15, 0.0])
    assert _same(fast.filter(q, move, q), general.filter(q, move, q))  # no box yet
    tip, axis = KIN.probe_tip_axis(q)
    far = tip + torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)
    for env in (fast, general):
        env.set_box(far, axis)  # the arm is outside this box: refused
    a, b = fast.filter(q, move, q), general.filter(q, move, q)
    assert _same(a, b) and int(a[1][0]) == STATUS_REFUSED
    for env in (fast, general):
        env.box_origin[0] = tip[0]  # edited in place: the arm is inside again
    a, b = fast.filter(q, move, q), general.filter(q, move, q)
    assert _same(a, b) and int(a[1][0]) != STATUS_REFUSED
    for env in (fast, general):
        env.has_box[0] = False
    assert _same(fast.filter(q, move, q), general.filter(q, move, q))


def test_envelope_other_shapes_and_dtypes_take_the_batched_path():
    env = BatchedSafetyEnvelope(KIN, 1, load_safety_config())
    q = _row(START)
    assert env._filter_one(q, q, q) is not None  # the fast path serves the usual call
    assert env._filter_one(q.reshape(6), q, q) is None
    assert env._filter_one(q, q, q.to(torch.float32)) is None
    env32 = BatchedSafetyEnvelope(default_kinematics(torch.float32, "cpu"), 1, load_safety_config())
    assert env32._filter_one(q.float(), q.float(), q.float()) is None
    out, status = env32.filter(q.float(), q.float() + 0.001, q.float())
    assert out.dtype == torch.float32 and int(status[0]) == STATUS_OK


# -- kinematics -------------------------------------------------------------------------------

def _rotation_log_three_subtractions(rot):
    vee = 0.5 * torch.stack([rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0],
                             rot[:, 1, 0] - rot[:, 0, 1]], dim=-1)
    sin_angle = vee.norm(dim=-1)
    cos_angle = 0.5 * (rot[:, 0, 0] + rot[:, 1, 1] + rot[:, 2, 2] - 1.0)
    angle = torch.atan2(sin_angle, cos_angle)
    scale = torch.where(sin_angle > 1e-12, angle / sin_angle.clamp_min(1e-12), torch.ones_like(angle))
    return vee * scale.unsqueeze(-1)


@pytest.mark.parametrize("n", [1, 2, 25, 300])
def test_kinematics_factors_and_rotation_log_are_the_replaced_formulas(n):
    g = torch.Generator().manual_seed(n)
    for _ in range(10):
        q = KIN.lower + (KIN.upper - KIN.lower) * torch.rand(n, 6, dtype=torch.float64, generator=g)
        features = torch.stack([torch.ones_like(q), torch.cos(q), torch.sin(q), q], dim=-1)
        ref = torch.einsum("njk,jkm->njm", features, KIN._coeffs).reshape(n, 6, 4, 4)
        assert torch.equal(KIN._factors(q), ref)
        rot = KIN.probe_pose(q)[:, :3, :3]
        rel = torch.matmul(rot, rot.roll(1, 0).transpose(1, 2))
        assert torch.equal(batched_kinematics._rotation_log(rel), _rotation_log_three_subtractions(rel))


def test_two_poses_in_one_forward_kinematics_call_are_the_single_calls():
    # the envelope's fast path computes the current and the commanded tip together
    g = torch.Generator().manual_seed(3)
    for _ in range(50):
        q = KIN.lower + (KIN.upper - KIN.lower) * torch.rand(2, 6, dtype=torch.float64, generator=g)
        both = KIN.probe_tip_axis(q)[0]
        assert torch.equal(both[:1], KIN.probe_tip_axis(q[:1])[0]) and torch.equal(both[1:], KIN.probe_tip_axis(q[1:])[0])


# -- the angle module -------------------------------------------------------------------------

def _module():
    setting = episodes.EpisodeSetup.from_config().noise_setting("paper")
    return AngleModule(setting.params, setting.noise, controller_config(None)["angle_module"])


def test_unit_rate_from_its_factors_is_expected_cps_dist_angle():
    am = _module()
    g = torch.Generator().manual_seed(0)
    d = torch.rand(3, 157, dtype=torch.float64, generator=g) * 120.0
    alpha = torch.rand(3, 157, dtype=torch.float64, generator=g) * 3.2
    d[0, :5] = torch.tensor([0.0, 1e-9, 5.0, 1e3, 1e6])
    alpha[0, :5] = torch.tensor([0.0, am.unit.threshold_rad, math.pi / 2, math.pi, 1e-12])
    rate = am._unit_rate(geometric_term(d, am.unit), angle_factor(alpha, am.unit))
    assert torch.equal(rate, expected_cps_dist_angle(d, alpha, am.unit, validate=False))


def test_linearisation_is_the_three_model_evaluations():
    am = _module()
    g = torch.Generator().manual_seed(1)
    m, h = 3, 156
    tips = torch.randn(m, h, 3, dtype=torch.float64, generator=g) * 0.02
    axes = torch.randn(m, h, 3, dtype=torch.float64, generator=g)
    unit_axes = axes / axes.norm(dim=-1, keepdim=True)
    p = torch.randn(m, 3, dtype=torch.float64, generator=g) * 30.0
    s = torch.rand(m, dtype=torch.float64, generator=g) + 0.5
    a0, jac = am._linearise(p, s, tips, axes, unit_axes)
    a0_mm, jac_mm = am._linearise(p, s, tips, axes, unit_axes, tips * 1e3)
    # the formula before the factors were shared
    d, alpha = detection_geometry(tips, axes, (p * 1e-3).unsqueeze(1), validate=False)
    hd, ha = am.cfg["fd_step_mm"], FD_STEP_RAD
    ref0 = expected_cps_dist_angle(d, alpha, am.unit, validate=False)
    ref_d = (expected_cps_dist_angle(d + hd, alpha, am.unit, validate=False) - ref0) / hd
    ref_a = (expected_cps_dist_angle(d, alpha + ha, am.unit, validate=False) - ref0) / ha
    v = p.unsqueeze(1) - tips * 1e3
    vhat = v / d.clamp_min(1e-12).unsqueeze(-1)
    sin_a = torch.sin(alpha)
    grad_a = (torch.cos(alpha).unsqueeze(-1) * vhat - unit_axes) / (d * sin_a).clamp_min(1e-300).unsqueeze(-1)
    grad_a = torch.where((sin_a > 1e-9).unsqueeze(-1), grad_a, torch.zeros_like(grad_a))
    ref_jac = torch.cat([s[:, None, None] * (ref_d.unsqueeze(-1) * vhat + ref_a.unsqueeze(-1) * grad_a),
                         ref0.unsqueeze(-1)], -1)
    for a, j in ((a0, jac), (a0_mm, jac_mm)):
        assert torch.equal(a, ref0) and torch.equal(j, ref_jac)


# -- the policy -------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 7, 256])
def test_policy_forward_is_the_module_forward(n):
    policy = load_policy(package_file("policies", "hybrid_ppo.pt"))
    x = torch.randn(n, policy.obs_size, generator=torch.Generator().manual_seed(n))
    with torch.no_grad():
        ref = policy.model.mean(x)
    assert torch.equal(policy.act(x), ref)
    assert torch.equal(sequential_forward(policy.model.critic, x), policy.model.critic(x).detach())


# -- the whole controller step ----------------------------------------------------------------

def _episode(ctrl, steps, seed=0):
    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting("paper")
    target = setup.draw_targets(50.0, 1, seed)
    sim = BatchedSimulator(1, kinematics=KIN, probe_params=setting.params, noise=setting.noise,
                           q_start=setup.start_q, seed=episodes.seed_for(seed, 50.0, 1))
    kalman = BatchedCpsKalman.from_config(1, noise=setting.noise, like=torch.zeros(1, dtype=torch.float64))
    builder = ObservationBuilder(KIN, kalman, dt=sim.control_period_s)
    q, cps = sim.reset(targets=torch.as_tensor(target))
    obs = builder.reset(q, cps)
    ctrl.reset(obs)
    out = []
    for _ in range(steps):
        dec = ctrl.act(obs)
        out.append(torch.cat([dec.q_setpoint.reshape(-1), dec.done.double(), dec.localized.double(),
                              dec.phase.double()]))
        if bool(dec.done[0]):
            break
        q, cps, _ = sim.step(dec.q_setpoint)
        obs = builder.build(q, cps)
    return torch.stack(out)


def test_hybrid_episode_at_batch_one_is_the_same_with_the_envelope_fast_path_off():
    setting = episodes.EpisodeSetup.from_config().noise_setting("paper")
    fast = make_controller("hybrid", 1, KIN, setting.params, setting.noise)
    general = make_controller("hybrid", 1, KIN, setting.params, setting.noise)
    _general(general.envelope)
    a, b = _episode(fast, 70), _episode(general, 70)
    assert a.shape[0] == 70 and torch.equal(a, b)  # 52 Phase I steps, then the policy with refits
