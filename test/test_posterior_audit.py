"""The stop's audit: importance sampling about the tip against a brute-force grid, with the particle
cloud right and with it moved off the source; the controller declares only what the audit confirms."""
import math

import numpy as np
import torch

from dvrk_radioguide.control.modes import make_controller
from dvrk_radioguide.control.posterior_audit import audit

from test_bayes_mode import KIN, SETUP, config
from test_bayes_posterior import POISSON, _grid_posterior, _readings, posterior, start

torch.set_num_threads(1)

MEAN_MM = np.array([0.0, 0.0, -180.0])
SIGMA_MM = 6.0
SOURCE_MM = np.array([3.0, -2.0, -178.0])
ACTIVITY = 8.0


def _small_case(seed=11, repeats=20):
    """Readings of a source 20-30 mm from four poses (the particle test's case): their poses,
    values, and the grid posterior's points and masses."""
    rng = np.random.default_rng(seed)
    tips = [np.array([0.0, 0.0, -150.0]), np.array([25.0, 0.0, -165.0]), np.array([0.0, -25.0, -170.0]),
            np.array([-20.0, 10.0, -160.0])]
    axes = [(MEAN_MM - t) / np.linalg.norm(MEAN_MM - t) for t in tips]
    rows = []
    for tip, axis in zip(tips, axes):
        for _ in range(repeats):
            cps, k = _readings(None, torch.as_tensor(tip), torch.as_tensor(axis), torch.as_tensor(SOURCE_MM),
                               ACTIVITY, rng, POISSON)
            rows.append((tip, axis, float(cps), float(k)))
    lo, hi = 0.25 * ACTIVITY, 4.0 * ACTIVITY
    pos, w, grid_mean, _ = _grid_posterior([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows],
                                           [r[3] for r in rows], MEAN_MM, SIGMA_MM, (lo, hi), POISSON, n=31)
    post = posterior(POISSON, activity=(lo, hi), particles=512, compute_dtype="float64", seed=2)
    start(post, 1e-3 * MEAN_MM, SIGMA_MM)
    for tip, axis, cps, k in rows:
        post.update(1e-3 * torch.as_tensor(tip).reshape(1, 3), torch.as_tensor(axis).reshape(1, 3), [cps],
                    counts=[k], dwell_s=0.1)
    return post, pos, w, grid_mean


def _grid_mass(pos, w, point_mm, radius_mm):
    return float(w[np.linalg.norm(pos - point_mm, axis=1) <= radius_mm].sum())


def test_the_audit_agrees_with_brute_force_where_the_cloud_is_right():
    post, pos, w, _ = _small_case()
    idx = torch.tensor([0])
    gen = torch.Generator().manual_seed(0)
    for radius in (4.0, 8.0):
        mass, ess, _ = audit(post, idx, torch.as_tensor(1e-3 * SOURCE_MM).reshape(1, 3), radius, 4096, 30.0, gen)
        grid = _grid_mass(pos, w, SOURCE_MM, radius)
        assert 0.05 < grid < 0.95  # a mass the check can get wrong both ways
        assert abs(float(mass[0]) - grid) <= 0.05, (radius, float(mass[0]), grid)
        assert float(ess[0]) > 100.0


def test_a_cloud_moved_off_the_source_is_caught_and_replaced_by_what_the_readings_say():
    """The failure the audit is for: every particle within a millimetre of a point 15 mm from
    where the readings put the source. The cloud says the source is there; the audit, drawing
    about that point too (the controller's tip), says it is not, and its draws, resampled, put
    the cloud back."""
    post, pos, w, grid_mean = _small_case()
    idx = torch.tensor([0])
    wrong = SOURCE_MM + [15.0, 0.0, 0.0]
    post.theta[0, :, :3] = torch.as_tensor(wrong) + 0.3 * torch.randn(post.P, 3, dtype=torch.float64)
    done, pend = post.history_loglik(post.theta[idx], idx)
    post.ll_done[0], post.ll_pend[0] = done[0], pend[0]
    point = torch.as_tensor(1e-3 * wrong).reshape(1, 3)
    assert float(post.mass_within(point, 4.0, idx)[0]) > 0.99
    grid = _grid_mass(pos, w, wrong, 4.0)
    assert grid < 0.05
    gen = torch.Generator().manual_seed(1)
    mass, _, drawn = audit(post, idx, point, 4.0, 4096, 30.0, gen)
    assert float(mass[0]) <= grid + 0.05
    post.replace(idx, *drawn, generator=gen)
    grid_sd = np.sqrt((w[:, None] * (pos - grid_mean) ** 2).sum(0))
    after, _ = post.mean_cov(idx)
    assert np.all(np.abs(1e3 * after[0].numpy() - grid_mean) <= 0.5 * grid_sd + 0.5), (1e3 * after[0], grid_mean)
    # the replaced particles carry their own history likelihoods, as the filter's do
    done, pend = post.history_loglik(post.theta[idx], idx)
    assert torch.allclose(done, post.ll_done[idx], atol=1e-6)
    assert int(post.owed[0]) >= post.P


def _near_tip_posterior(ctl, arm, tip_mm, axis, source_mm, activity, rng):
    """Feeds arm's posterior seeded readings of a source from poses about the tip (the probe
    held, drawn back 5 mm, turned, shifted), as the endgame would."""
    back = tip_mm - 5.0 * axis
    turned = axis + 0.5 * np.cross(axis, [0.0, 1.0, 0.0])
    poses = [(tip_mm, axis), (back, axis), (tip_mm, turned / np.linalg.norm(turned)), (tip_mm + [3.0, 0, 0], axis)]
    n = ctl.n
    for tip, ax in poses:
        for _ in range(40):
            cps, k = _readings(None, torch.as_tensor(tip), torch.as_tensor(ax), torch.as_tensor(source_mm), activity,
                               rng, POISSON)
            mask = torch.zeros(n, dtype=torch.bool)
            mask[arm] = True
            ctl.posterior.update(1e-3 * torch.as_tensor(tip).reshape(1, 3).expand(n, 3),
                                 torch.as_tensor(ax).reshape(1, 3).expand(n, 3), [cps] * n, counts=[k] * n,
                                 dwell_s=0.1, mask=mask)


def test_the_controller_declares_only_what_the_audit_confirms():
    """Two arms about to declare with the tip at the same point. Arm 0's readings come from a 4x source 7 mm
    away, 55 deg off the axis, but its cloud has collapsed onto a weak source 1 mm ahead (what
    a cloud that declared in the wrong place held); arm 1's from a source 1.5 mm ahead, its cloud
    as the filter left it. The audit vetoes arm 0 (which starts again from its draws and its first
    view) and lets arm 1 declare."""
    setting = SETUP.noise_setting("poisson")
    ctl = make_controller("bayes", 2, KIN, setting.params, setting.noise,
                          config=config(bayes={"stop_audit_draws": 4096}))
    q0 = torch.as_tensor(SETUP.start_q).reshape(1, 6).expand(2, 6)
    tip_m, axis_t = KIN.probe_tip_axis(q0)
    ctl.reset(_observation(q0))
    # a tip 20 mm in front of the start's (the prior holds no source within 5 mm of the start face)
    axis = axis_t[0].numpy()
    tip = 1e3 * tip_m[0].numpy() + 20.0 * axis
    tip_m = torch.as_tensor(1e-3 * tip).reshape(1, 3).expand(2, 3)
    side = np.cross(axis, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    a = math.radians(55.0)
    sources = [tip + 7.0 * (math.cos(a) * axis + math.sin(a) * side), tip + 1.5 * axis]
    rng = np.random.default_rng(4)
    for arm, (src, act) in enumerate(zip(sources, (4.0, 1.0))):
        _near_tip_posterior(ctl, arm, tip, axis, src, act, rng)
    post = ctl.posterior
    idx0 = torch.tensor([0])
    post.theta[0, :, :3] = torch.as_tensor(tip + 1.0 * axis) + 0.2 * torch.randn(post.P, 3, dtype=torch.float64)
    post.theta[0, :, 3] = math.log(1.5)
    done, pend = post.history_loglik(post.theta[idx0], idx0)
    post.ll_done[0], post.ll_pend[0], post.lw[0] = done[0], pend[0], 0.0
    near = post.mass_within(tip_m, ctl.section["stop_radius_mm"])
    assert float(near[0]) > 0.99 and float(near[1]) > 0.99
    ctl.view[:] = 1
    found = ctl._audited(torch.arange(2), tip_m, torch.ones(2, dtype=torch.bool))
    assert found.tolist() == [False, True]
    assert ctl.audits.tolist() == [1, 1] and ctl.vetoes.tolist() == [1, 0]
    assert ctl.view.tolist() == [0, 1] and int(ctl.confirm[0]) == 0
    assert float(post.mass_within(tip_m, ctl.section["stop_radius_mm"])[0]) < 0.5
    mean, _ = post.mean_cov(idx0)
    assert np.linalg.norm(1e3 * mean[0].numpy() - sources[0]) < 3.0


def _observation(q):
    from test_bayes_mode import observation
    return observation(q, [float("nan")] * q.shape[0])
