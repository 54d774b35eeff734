"""Phase I scanner geometry on hand-made intensity fields (no simulator: perfect joint tracking,
the reading a function of the probe pose)."""
import math

import numpy as np
import pytest
import torch

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.config import ConfigError, validate_section
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.robot.kinematics import PsmKinematics
from dvrk_radioguide.control.modes import controller_config, load_controller_config
from dvrk_radioguide.control.observation import ObservationBuilder
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps_dist_angle
from dvrk_radioguide.control.scanner import (SCANNER_SCHEMA, Scanner, ScannerError, blur_matrix, gaussian_blur,
                                     implied_distance_mm, rot_x, rot_y, serpentine_order)

F64 = torch.float64
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def kin():
    return BatchedPsmKinematics.from_kinematics(PsmKinematics.from_config())


def cfg(**kw):
    return validate_section(kw, SCANNER_SCHEMA, "scanner")


def start_q(n=1):
    return torch.tensor(psm_model.HOME_JP, dtype=F64).expand(n, 6).clone()


def towards(kin, q0, pitch_deg, yaw_deg=0.0, kappa=8.0, scale=100.0, background=1.0):
    """Reading = background + scale * exp(kappa (cos theta - 1)), theta the angle between the
    probe axis and a direction given in the start probe frame: a smooth peak there."""
    rot0 = kin.probe_pose(q0)[:, :3, :3]
    p = torch.full((q0.shape[0],), pitch_deg * DEG, dtype=F64)
    y = torch.full((q0.shape[0],), yaw_deg * DEG, dtype=F64)
    target = torch.matmul(rot0, torch.matmul(rot_x(p), rot_y(y)))[:, :, 2]

    def field(tip, axis):
        return background + scale * torch.exp(kappa * ((axis * target).sum(-1) - 1.0))
    return field


def constant(value):
    return lambda tip, axis: torch.full((tip.shape[0],), float(value), dtype=F64)


class Loop(object):
    """Perfect tracking: the measured joints are the last setpoint; the reading is field(pose)."""

    def __init__(self, kin, scanner, field, q0):
        self.kin, self.scanner, self.field = kin, scanner, field
        n = q0.shape[0]
        self.ob = ObservationBuilder(kin, BatchedCpsKalman(n, q=2.0, measurement_variance=1.0))
        self.obs = self.ob.reset(q0, self.read(q0))
        scanner.reset(self.obs)
        self.setpoints = []
        self.observations = [self.obs]

    def read(self, q):
        return self.field(*self.kin.probe_tip_axis(q))

    def step(self, count=1):
        for _ in range(count):
            q = self.scanner.act(self.obs)
            self.setpoints.append(q.clone())
            self.obs = self.ob.build(q, self.read(q))
            self.observations.append(self.obs)
        return self


def rotation_error(a, b):
    rel = torch.matmul(a.transpose(-1, -2), b)
    cos = ((rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2]) - 1.0) / 2.0
    return torch.acos(cos.clamp(-1.0, 1.0))


def test_serpentine_order_visits_each_cell_once_through_neighbours():
    order = serpentine_order(5)
    assert order[:10] == [0, 1, 2, 3, 4, 9, 8, 7, 6, 5]
    assert sorted(order) == list(range(25))
    for a, b in zip(order, order[1:]):
        assert abs(a // 5 - b // 5) + abs(a % 5 - b % 5) == 1


def test_grid_poses_hold_the_tip_and_span_plus_minus_alpha(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg())
    Loop(kin, sc, constant(1.0), q0)
    assert bool(sc.grid_ok.all())
    pose0 = kin.probe_pose(q0)[0]
    poses = kin.probe_pose(sc.grid_q[0])
    assert float((poses[:, :3, 3] - pose0[:3, 3]).norm(dim=-1).max()) < 1e-6
    pitch, yaw = sc.grid_angles(torch.tensor([30.0 * DEG], dtype=F64))
    levels = [-30.0, -15.0, 0.0, 15.0, 30.0]
    np.testing.assert_allclose(pitch.reshape(5, 5)[:, 0].numpy() / DEG, levels, atol=1e-12)
    np.testing.assert_allclose(yaw.reshape(5, 5)[0, :].numpy() / DEG, levels, atol=1e-12)
    expected = torch.matmul(pose0[:3, :3], torch.matmul(rot_x(pitch[0]), rot_y(yaw[0])))
    assert float(rotation_error(poses[:, :3, :3], expected).max()) < 1e-6
    # the corner cells' axes are acos(cos^2 30 deg) = 41.4 deg off the centre axis
    off = torch.acos((poses[:, :3, 2] * pose0[:3, 2]).sum(-1).clamp(-1, 1)) / DEG
    assert abs(float(off[0]) - math.degrees(math.acos(math.cos(30 * DEG) ** 2))) < 1e-4
    assert float(off[12]) < 1e-4


def test_one_grid_point_per_step_in_serpentine_order(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg())
    field = towards(kin, q0, 10.0, -5.0, kappa=3.0)
    loop = Loop(kin, sc, field, q0)
    grid_q = sc.grid_q[0].clone()
    loop.step(25)
    order = serpentine_order(5)
    for k in range(25):
        assert torch.equal(loop.setpoints[k][0], grid_q[order[k]])
    assert int(sc.rounds_done[0]) == 0  # the last reading arrives with the next observation
    loop.step(1)
    assert int(sc.rounds_done[0]) == 1
    values = sc.rounds(0)[0]["values"].reshape(-1)
    np.testing.assert_allclose(values, loop.read(grid_q).numpy(), rtol=1e-12)


def test_two_rounds_are_52_steps_when_the_peak_is_inside(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg())
    loop = Loop(kin, sc, towards(kin, q0, 4.0, 3.0), q0)
    loop.step(51)
    assert not bool(sc.finished[0]) and int(sc.rounds_done[0]) == 1
    loop.step(1)
    assert bool(sc.finished[0]) and int(sc.rounds_done[0]) == 2 and int(sc.steps[0]) == 52
    assert int(sc.finish_step[0]) == 52
    rounds = sc.rounds(0)
    np.testing.assert_allclose([r["alpha"] / DEG for r in rounds], [30.0, 24.0], rtol=1e-12)
    assert all(r["peak"] == (2, 2) for r in rounds)
    # Phase I over: the arm holds its last setpoint.
    last = loop.setpoints[-1].clone()
    loop.step(3)
    assert all(torch.equal(q, last) for q in loop.setpoints[-3:])


def test_edge_peak_adds_rounds_until_inside(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg(max_rounds=8))
    loop = Loop(kin, sc, towards(kin, q0, 70.0, kappa=4.0), q0)
    loop.step(400)
    rounds = sc.rounds(0)
    n = int(sc.rounds_done[0])
    assert n >= 3 and bool(sc.finished[0]) and n < 8
    on_edge = [r["peak"][0] in (0, 4) or r["peak"][1] in (0, 4) for r in rounds]
    assert on_edge[:n - 1] == [True] * (n - 1) and not on_edge[-1]
    assert len(loop.setpoints) == 400 and int(sc.steps[0]) == 400
    # the round lengths: Phase I ended at step 26 n (later setpoints repeat)
    assert not torch.equal(loop.setpoints[26 * n - 1], loop.setpoints[26 * n - 2])
    assert all(torch.equal(q, loop.setpoints[26 * n - 1]) for q in loop.setpoints[26 * n:])
    np.testing.assert_allclose([r["alpha"] for r in rounds],
                               [30.0 * DEG * 0.8 ** i for i in range(n)], rtol=1e-12)
    # it turned towards the field's direction: the final axis is within one grid cell (alpha / 2) of it
    final_axis = kin.probe_tip_axis(loop.setpoints[-1])[1]
    rot0 = kin.probe_pose(q0)[0, :3, :3]
    goal = torch.matmul(rot0, rot_x(torch.tensor(70.0 * DEG, dtype=F64)))[:, 2]
    assert math.degrees(math.acos(float((final_axis[0] * goal).sum()))) < 0.5 * rounds[-1]["alpha"] / DEG + 1e-6


def test_round_cap_while_the_peak_stays_on_the_edge(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg(min_rounds=2, max_rounds=3))
    loop = Loop(kin, sc, towards(kin, q0, 150.0, kappa=2.0), q0)
    loop.step(77)
    assert not bool(sc.finished[0])
    loop.step(1)
    assert bool(sc.finished[0]) and int(sc.rounds_done[0]) == 3
    rounds = sc.rounds(0)
    assert all(r["peak"][0] == 4 for r in rounds)  # always the +pitch edge
    np.testing.assert_allclose([r["alpha"] / DEG for r in rounds], [30.0, 24.0, 19.2], rtol=1e-12)


def test_blur_is_a_normalised_gaussian_over_valid_cells():
    w = blur_matrix(5, 1.0)
    assert torch.allclose(w, w.T) and float(w[12, 12]) == 1.0
    assert abs(float(w[12, 13]) - math.exp(-0.5)) < 1e-15 and abs(float(w[12, 18]) - math.exp(-1.0)) < 1e-15
    ones = torch.ones(1, 25, dtype=F64)
    valid = torch.ones(1, 25, dtype=torch.bool)
    assert torch.allclose(gaussian_blur(3.0 * ones, valid, w), 3.0 * ones)  # flat stays flat
    delta = torch.zeros(1, 25, dtype=F64)
    delta[0, 12] = 1.0
    out = gaussian_blur(delta, valid, w)[0]
    assert torch.allclose(out, w[12] / w.sum(-1))
    assert int(out.argmax()) == 12
    ramp = torch.arange(5, dtype=F64).repeat(5).unsqueeze(0)  # rises towards column 4
    assert int(gaussian_blur(ramp, valid, w)[0].reshape(5, 5)[2].argmax()) == 4
    # an invalid cell's value does not leak into the others
    spike = ones.clone()
    spike[0, 7] = 1000.0
    hole = valid.clone()
    hole[0, 7] = False
    assert torch.allclose(gaussian_blur(spike, hole, w), ones)
    assert torch.equal(gaussian_blur(ramp, valid, blur_matrix(5, 0.0)), ramp)


def cell_field(scanner, values):
    """Reading = values[cell] when the probe axis is that grid cell's axis, else 1."""
    def field(tip, axis):
        out = torch.ones(tip.shape[0], dtype=F64)
        cell_axes = scanner.kin.probe_tip_axis(scanner.grid_q[0])[1]
        for i in range(tip.shape[0]):
            d = (cell_axes - axis[i]).norm(dim=-1)
            if float(d.min()) < 1e-9:
                out[i] = values[int(d.argmin())]
        return out
    return field


def test_peak_rules_on_a_plateau_and_with_exact_ties(kin):
    """A flat top of 3 x 2 cells (rows 0-2, columns 3-4): the plateau rule takes the cell nearest
    its middle (1, 3.5), ties broken towards the grid centre: (1, 3); argmax takes the tied cell
    nearest the grid centre, (2, 3); a flat grid keeps the centre."""
    q0 = start_q()
    values = torch.ones(25, dtype=F64)
    for i in (0, 1, 2):
        for j in (3, 4):
            values[i * 5 + j] = 10.0
    for rule, expect in (("plateau", (1, 3)), ("argmax", (2, 3))):
        sc = Scanner(kin, ProbeParams(), 1, cfg(peak_rule=rule, blur_sigma_cells=0.0))
        Loop(kin, sc, cell_field(sc, values), q0).step(26)
        rnd = sc.rounds(0)[0]
        np.testing.assert_allclose(rnd["values"].reshape(-1), values.numpy())
        assert rnd["peak"] == expect, rule
    sc = Scanner(kin, ProbeParams(), 1, cfg())
    Loop(kin, sc, constant(5.0), q0).step(26)
    assert sc.rounds(0)[0]["peak"] == (2, 2)


def test_differences_below_the_noise_level_tie(kin):
    """With a noise model, cells within tie_noise_sd (3) sd of the top tie: a 0.1 cps bump on a
    flat 10 cps grid ('paper' noise: sd 0.21 cps there) keeps the centre; without one it wins."""
    from dvrk_radioguide.probe.counting_noise import NoiseModel

    q0 = start_q()
    values = torch.full((25,), 10.0, dtype=F64)
    values[6] = 10.1
    peaks = []
    for noise in (None, NoiseModel("paper")):
        sc = Scanner(kin, ProbeParams(), 1, cfg(blur_sigma_cells=0.0), noise=noise)
        Loop(kin, sc, cell_field(sc, values), q0).step(26)
        peaks.append(sc.rounds(0)[0]["peak"])
    assert peaks == [(1, 1), (2, 2)]


def test_blurred_peak_with_a_noisy_outlier(kin):
    """One high cell among medium ones: without blur it wins; the blur prefers the cell whose
    neighbourhood is high (the paper's reason for the blur)."""
    q0 = start_q()
    values = torch.ones(25, dtype=F64)
    values[0] = 6.0  # a lone spike in the corner
    for c in (12, 13, 17, 18, 7, 8):  # a broad hump around (2, 3)
        values[c] = 5.0
    values[13] = 5.5
    peaks = {}
    for sigma in (0.0, 1.0):
        sc = Scanner(kin, ProbeParams(), 1, cfg(blur_sigma_cells=sigma, peak_rule="argmax", tie_tolerance=0.0))
        Loop(kin, sc, cell_field(sc, values), q0).step(26)
        peaks[sigma] = sc.rounds(0)[0]["peak"]
    assert peaks[0.0] == (0, 0) and peaks[1.0] == (2, 3)


@pytest.mark.parametrize("distance_mm, advance_mm", [(40.0, 10.0), (12.0, 6.0), (1.0, 1.0)])
def test_advance_is_half_the_implied_distance_clipped(kin, distance_mm, advance_mm):
    params = ProbeParams()
    rate = float(expected_cps_dist_angle(distance_mm, 0.0, params))
    q0 = start_q()
    sc = Scanner(kin, params, 1, cfg())
    loop = Loop(kin, sc, constant(rate), q0)
    loop.step(26)
    assert abs(float(sc.last_distance_mm[0]) - distance_mm) < 1e-6
    tip0, axis0 = kin.probe_tip_axis(q0)
    tip1, axis1 = kin.probe_tip_axis(loop.setpoints[-1])
    assert torch.allclose(axis1, axis0, atol=1e-6)  # flat grid: keeps the axis
    moved = (tip1 - tip0)[0] * 1e3
    assert abs(float(moved.norm()) - advance_mm) < 1e-3
    assert float((moved / moved.norm() * axis0[0]).sum()) > 1 - 1e-6


def test_implied_distance_inverts_the_probe_model():
    params = ProbeParams(activity_scale=2.0)
    d = torch.tensor([0.5, 2.0, 10.0, 50.0, 100.0], dtype=F64)
    rate = expected_cps_dist_angle(d, torch.zeros_like(d), params)
    assert torch.allclose(implied_distance_mm(rate, params), d, rtol=1e-7)
    low = implied_distance_mm(torch.tensor([0.0, params.background_cps], dtype=F64), params)
    assert torch.isfinite(low).all() and bool((low > 1e3).all())
    assert float(implied_distance_mm(torch.tensor([1e6], dtype=F64), params)[0]) == 0.0


class FailingIK(object):
    """Kinematics whose IK reports failure for chosen grid cells (every 25-pose batch)."""

    def __init__(self, kin, cells):
        self.kin, self.cells = kin, set(cells)
        self.dtype, self.device = kin.dtype, kin.device

    def __getattr__(self, name):
        return getattr(self.kin, name)

    def ik_probe(self, target, seed, **kw):
        q, ok = self.kin.ik_probe(target, seed, **kw)
        if target.shape[0] % 25 == 0:
            ok = ok.clone()
            for c in self.cells:
                ok[c::25] = False
        return q, ok


def test_ik_failure_holds_position_and_drops_the_cell(kin):
    q0 = start_q()
    bad_cell = 18  # (3, 3): where the field peaks
    sc = Scanner(FailingIK(kin, [bad_cell]), ProbeParams(), 1, cfg())
    loop = Loop(kin, sc, towards(kin, q0, 15.0, 15.0, kappa=20.0), q0)
    loop.step(26)
    order = serpentine_order(5)
    k = order.index(bad_cell)
    assert torch.equal(loop.setpoints[k], loop.setpoints[k - 1])  # held for that step
    rnd = sc.rounds(0)[0]
    assert math.isnan(rnd["values"][3, 3]) and np.isfinite(np.delete(rnd["values"].reshape(-1), bad_cell)).all()
    assert rnd["peak"] != (3, 3)
    assert int(sc.ik_failures[0]) >= 1
    # the same field with working IK peaks at (3, 3)
    sc2 = Scanner(kin, ProbeParams(), 1, cfg())
    Loop(kin, sc2, towards(kin, q0, 15.0, 15.0, kappa=20.0), q0).step(26)
    assert sc2.rounds(0)[0]["peak"] == (3, 3)


def test_turn_and_backtrack_actions(kin):
    """The actions a mode can choose at a round's end: TURN reorients without advancing and keeps
    alpha; BACKTRACK returns to the best round's peak pose and restarts from alpha0."""
    from dvrk_radioguide.control.scanner import ACTION_BACKTRACK, ACTION_CONTINUE, ACTION_TURN

    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg())
    loop = Loop(kin, sc, towards(kin, q0, 20.0, 10.0, kappa=3.0), q0)

    def play(steps, action):
        for _ in range(steps):
            sc.observe(loop.obs)
            q = sc.command(torch.tensor([action]))
            loop.setpoints.append(q.clone())
            loop.obs = loop.ob.build(q, loop.read(q))
    play(26, ACTION_TURN)
    tip0 = kin.probe_tip_axis(q0)[0]
    tip1, axis1 = kin.probe_tip_axis(loop.setpoints[-1])
    assert torch.allclose(tip1, tip0, atol=1e-6) and float(sc.last_advance_mm[0]) == 0.0
    assert torch.allclose(axis1[0], sc.last_peak_axis[0], atol=1e-6)
    assert abs(float(sc.alpha[0]) - 30.0 * DEG) < 1e-12  # alpha kept
    best = float(sc.best_cps[0])
    play(26, ACTION_CONTINUE)  # round 2 from the turned pose: peak is higher, advance
    assert float(sc.best_cps[0]) >= best and abs(float(sc.alpha[0]) - 24.0 * DEG) < 1e-12
    best_q = sc._best_q[0].clone()
    play(26, ACTION_BACKTRACK)
    assert torch.equal(loop.setpoints[-1][0], best_q)
    assert abs(float(sc.alpha[0]) - 30.0 * DEG) < 1e-12 and int(sc.backtracks[0]) == 1
    assert torch.allclose(kin.probe_pose(best_q[None])[0], sc.centre_pose[0], atol=1e-6)


def test_arms_are_independent_and_finish_at_their_own_step(kin):
    q0 = start_q(3)
    q0[1, 0] = 0.2
    q0[2, 1] = -0.15
    fields = [towards(kin, q0[i:i + 1], p, y) for i, (p, y) in enumerate([(4.0, 0.0), (70.0, 10.0), (-20.0, 30.0)])]

    def field(tip, axis):
        return torch.cat([f(tip[i:i + 1], axis[i:i + 1]) for i, f in enumerate(fields)])
    sc = Scanner(kin, ProbeParams(), 3, cfg())
    loop = Loop(kin, sc, field, q0)
    loop.step(7)
    # restart arm 2 mid-round
    mask = torch.tensor([False, False, True])
    obs = loop.ob.reset(loop.obs.q, loop.read(loop.obs.q), mask)
    sc.reset(obs, mask)
    loop.obs = obs
    loop.step(150)
    singles = []
    for i in range(3):
        s1 = Scanner(kin, ProbeParams(), 1, cfg())
        start = q0[i:i + 1] if i < 2 else loop.setpoints[6][2:3]
        l1 = Loop(kin, s1, fields[i], start)
        l1.step(150 if i == 2 else 157)
        singles.append((s1, l1))
    for i in (0, 1):
        assert all(torch.allclose(a[i], b[0], atol=1e-12) for a, b in zip(loop.setpoints, singles[i][1].setpoints))
    assert all(torch.allclose(a[2], b[0], atol=1e-12) for a, b in zip(loop.setpoints[7:], singles[2][1].setpoints))
    assert sc.rounds_done.tolist() == [int(s.rounds_done[0]) for s, _ in singles]
    assert int(sc.rounds_done[0]) == 2 and int(sc.rounds_done[1]) > 2


def test_filtered_grid_readings_are_a_config_choice(kin):
    q0 = start_q()
    sc = Scanner(kin, ProbeParams(), 1, cfg(grid_cps="filtered"))
    loop = Loop(kin, sc, towards(kin, q0, 10.0, kappa=3.0), q0)
    loop.step(26)
    order = serpentine_order(5)
    values = sc.rounds(0)[0]["values"].reshape(-1)
    filtered = [float(loop.observations[k + 1].cps_filtered[0]) for k in range(25)]
    raw = [float(loop.observations[k + 1].cps_raw[0]) for k in range(25)]
    np.testing.assert_allclose([values[c] for c in order], filtered, rtol=1e-12)
    assert not np.allclose(filtered, raw)


def test_scanner_config_is_validated():
    with pytest.raises(ScannerError, match="odd"):
        Scanner(None, ProbeParams(), 1, cfg(grid_size=4))
    with pytest.raises(ConfigError, match="max_rounds"):
        controller_config({"scanner": {"min_rounds": 3, "max_rounds": 2}})
    with pytest.raises(ConfigError, match="unknown key"):
        controller_config({"scanner": {"alpha_0": 30.0}})
    with pytest.raises(ConfigError, match="gamma"):
        controller_config({"scanner": {"gamma": 1.5}})
    with pytest.raises(ConfigError, match="backtrack_fraction"):
        controller_config({"scan": {"backtrack_fraction": 2.0}})
    with pytest.raises(ConfigError, match="turn_on_edge"):
        controller_config({"scan": {"turn_on_edge": "yes"}})
    shipped = load_controller_config()
    assert shipped["scanner"]["alpha0_deg"] == 30.0 and shipped["scanner"]["gamma"] == 0.8
    assert shipped["scanner"]["grid_size"] == 5 and shipped["scanner"]["min_rounds"] == 2


# -- the scan mode (make_controller('scan')): scanning rounds all the way to the source --------

def scan_episode(kin, n, distance_mm, noise_kind="paper", max_steps=None, seed=0, off_deg=30.0):
    from dvrk_radioguide.probe.counting_noise import NoiseModel
    from dvrk_radioguide.control.modes import make_controller
    from dvrk_radioguide.probe.probe_model import expected_cps

    params, noise = ProbeParams(), NoiseModel(noise_kind)
    q0 = start_q(n)
    tip0, axis0 = kin.probe_tip_axis(q0)
    rot0 = kin.probe_pose(q0)[:, :3, :3]
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(n, 2, generator=g, dtype=F64) * 2 * off_deg * DEG - off_deg * DEG
    direction = torch.matmul(rot0, torch.matmul(rot_x(ang[:, 0]), rot_y(ang[:, 1])))[:, :, 2]
    source = tip0 + 1e-3 * distance_mm * direction
    gen = torch.Generator().manual_seed(seed + 1)

    def read(q):
        tip, axis = kin.probe_tip_axis(q)
        return noise.sample(expected_cps(tip, axis, source, params), gen)[0]
    ob = ObservationBuilder(kin, BatchedCpsKalman.from_config(n, noise=noise, like=q0[:, 0]))
    config = None if max_steps is None else {"scan": {"max_steps": max_steps}}
    ctrl = make_controller("scan", n, kin, params, noise, config=config)
    obs = ob.reset(q0, read(q0))
    ctrl.reset(obs)
    decisions = []
    for _ in range(ctrl.max_steps):
        dec = ctrl.act(obs)
        decisions.append(dec)
        obs = ob.build(dec.q_setpoint, read(dec.q_setpoint))
        if bool(dec.done.all()):
            break
    final_tip = kin.probe_tip_axis(decisions[-1].q_setpoint)[0]
    return ctrl, decisions, (final_tip - source).norm(dim=-1) * 1e3


def test_scan_mode_reaches_and_declares_sources_at_30_mm(kin):
    from dvrk_radioguide.control.controller import PHASE_DONE, PHASE_SCAN

    ctrl, decisions, miss_mm = scan_episode(kin, 8, 30.0)
    last = decisions[-1]
    assert bool(last.done.all()) and bool(last.localized.all())
    assert float(miss_mm.max()) < 5.0
    assert last.q_setpoint.shape == (8, 6) and last.q_setpoint.dtype == F64
    assert decisions[0].phase.tolist() == [PHASE_SCAN] * 8 and last.phase.tolist() == [PHASE_DONE] * 8
    # done when a round ends: a multiple of 26 steps, at least the 52 of Phase I
    assert all(s % 26 == 0 and s >= 52 for s in ctrl.steps.tolist())
    # once done, an arm holds its setpoint
    for arm in range(8):
        k = int(ctrl.steps[arm])
        assert all(torch.equal(d.q_setpoint[arm], decisions[k - 1].q_setpoint[arm]) for d in decisions[k:])
    est = ctrl.estimate
    assert bool(est.ok.all()) and float(est.distance_mm.max()) <= 3.0


def test_scan_mode_step_cap(kin):
    ctrl, decisions, _ = scan_episode(kin, 2, 60.0, max_steps=40)
    assert len(decisions) == 40
    assert bool(decisions[-1].done.all()) and not bool(decisions[-2].done.any())
    assert not bool(decisions[-1].localized.any())


def test_make_controller_names_its_modes(kin):
    from dvrk_radioguide.probe.counting_noise import NoiseModel
    from dvrk_radioguide.control.modes import ControllerError, make_controller

    with pytest.raises(ControllerError, match="unknown mode 'scna'"):
        make_controller("scna", 1, kin, ProbeParams(), NoiseModel("paper"))
    with pytest.raises(ConfigError, match="unknown section"):
        make_controller("scan", 1, kin, ProbeParams(), NoiseModel("paper"), config={"scanners": {}})
    ctrl = make_controller("scan", 1, kin, ProbeParams(), NoiseModel("paper"))
    assert ctrl.mode == "scan" and ctrl.scanner.cfg["alpha0_deg"] == 30.0
    for mode in ("hybrid", "drl"):  # the policy modes share the scanner and the interface
        assert make_controller(mode, 1, kin, ProbeParams(), NoiseModel("paper")).mode == mode
