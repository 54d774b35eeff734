"""The Bayesian posterior: exact likelihoods, the particle update against a brute-force grid."""
import math

import numpy as np
import pytest
import torch
from scipy import stats

from dvrk_radioguide.control.bayes_posterior import (BAYES_POSTERIOR_SCHEMA, DONE, EntryLikelihood, BayesPosterior,
                                                     PosteriorError, UnitRate)
from dvrk_radioguide.config import validate_section
from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps

torch.set_num_threads(1)

PARAMS = ProbeParams()
POISSON = NoiseModel("poisson", dwell_s=0.1)
PAPER = NoiseModel("paper", dwell_s=0.1, sigma_abs=0.01, sigma_rel=0.02)
#: The Gaussian model 5x broader, for the comparison with a grid: at the paper's 2 % four readings
#: pin the source to a ridge far thinner than a grid of 31^3 points over 6 prior sd can resolve
#: (so the grid, not the filter, would be wrong there).
PAPER_BROAD = NoiseModel("paper", dwell_s=0.1, sigma_abs=0.05, sigma_rel=0.10)


def cfg(**kw):
    return validate_section(kw, BAYES_POSTERIOR_SCHEMA, "test")


def posterior(noise=POISSON, n=1, activity=(0.25, 4.0), seed=0, sigma_scales=(1.0,), **kw):
    return BayesPosterior(n, PARAMS, noise, cfg(**kw), activity, seed=seed, sigma_scales=sigma_scales)


def start(post, mean_m, sigma_mm, plane_point_m=None, normal=(0.0, 0.0, -1.0), depth_mm=-1000.0):
    n = post.n
    mean = torch.as_tensor(mean_m, dtype=torch.float64).reshape(1, 3).expand(n, 3)
    plane = mean if plane_point_m is None else torch.as_tensor(plane_point_m, dtype=torch.float64).reshape(1, 3).expand(n, 3)
    post.reset(None, mean, torch.full((n,), float(sigma_mm)), plane,
               torch.as_tensor(normal, dtype=torch.float64).reshape(1, 3).expand(n, 3), torch.full((n,), depth_mm))


# -- the rate and the likelihoods ------------------------------------------------------------------

def test_unit_rate_is_the_probe_model_without_background():
    rng = np.random.default_rng(1)
    p = torch.as_tensor(rng.normal(0, 40, (200, 3)) + [0, 0, -180])
    tip = torch.as_tensor(rng.normal(0, 40, (200, 3)) + [0, 0, -180])
    axis = torch.nn.functional.normalize(torch.as_tensor(rng.normal(0, 1, (200, 3))), dim=-1)
    unit = UnitRate(PARAMS)
    ref = expected_cps(1e-3 * tip, axis, 1e-3 * p, PARAMS.replace(background_scale=0.0))
    assert torch.allclose(unit(p, tip, axis), ref, rtol=1e-12, atol=1e-12)
    pairs = unit.pairs(p.reshape(2, 100, 3), tip.reshape(2, 100, 3), axis.reshape(2, 100, 3))
    full = expected_cps(1e-3 * tip.reshape(2, 1, 100, 3), axis.reshape(2, 1, 100, 3), 1e-3 * p.reshape(2, 100, 1, 3),
                        PARAMS.replace(background_scale=0.0))
    assert torch.allclose(pairs, full, rtol=1e-9, atol=1e-10)
    # the corners: a source on the tip reads the contact rate, one behind the face nothing
    t0 = torch.zeros(1, 3, dtype=torch.float64)
    down = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    assert float(unit(t0, t0, down)) == pytest.approx(PARAMS.c1 / 2.0)
    assert float(unit(torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64), t0, down)) == 0.0


def test_near_the_face_a_farther_brighter_source_reads_alike_from_every_pose_on_the_axis():
    """Why the endgame stands only 1 mm short of the estimate (config/controller.yaml): within
    about 5 mm of the face the rate falls almost exponentially with depth, so a source 1.5 mm
    farther along the axis with its activity raised to match at one standoff reads within 5 % of
    the same at every standoff from 0.5 to 5 mm. Readings along the axis cannot fix the depth; the
    second view only partly does, and the cloud keeps a tail on the far side of its mean."""
    unit = UnitRate(PARAMS)
    down = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    src = torch.tensor([[0.0, 0.0, -10.0]], dtype=torch.float64)
    far = src + 1.5 * down
    tips = [src - (s * down) for s in np.linspace(0.5, 5.0, 10)]
    near_rate = torch.cat([unit(src, t, down) for t in tips])
    far_rate = torch.cat([unit(far, t, down) for t in tips])
    ratio = far_rate / near_rate
    ratio = ratio / ratio[3]  # matched at 2 mm
    assert float((ratio - 1.0).abs().max()) < 0.05
    # (far from the face it is the inverse square that sets the rate, and the depth shows: there
    # the same pair's ratio differs by a sixth between 10 and 40 mm)
    ratio_far = [float(unit(far, src - d * down, down) / unit(src, src - d * down, down)) for d in (10.0, 40.0)]
    assert ratio_far[1] / ratio_far[0] > 1.15


@pytest.mark.parametrize("k, mu", [(0, 0.03), (0, 0.0), (1, 0.03), (7, 2.5), (400, 380.0), (10 ** 6, 1.0e6 + 900.0)])
def test_poisson_log_likelihood_is_the_pmf(k, mu):
    got = POISSON.log_likelihood(mu / POISSON.dwell_s, k / POISSON.dwell_s)
    assert got == pytest.approx(stats.poisson.logpmf(k, mu), rel=1e-10, abs=1e-12)
    # explicit counts give the same as counts recovered from the rate (cps = counts / dwell)
    assert POISSON.log_likelihood(mu / POISSON.dwell_s, 0.0, counts=k) == pytest.approx(got, rel=1e-12, abs=1e-12)
    t = POISSON.log_likelihood(torch.tensor([mu / 0.1], dtype=torch.float64), torch.tensor([k / 0.1], dtype=torch.float64))
    assert float(t[0]) == pytest.approx(got, rel=1e-10, abs=1e-12)


def test_poisson_log_likelihood_edges():
    # zero counts: log p = -mu; counts at zero rate are impossible
    assert POISSON.log_likelihood(0.29, 0.0) == pytest.approx(-0.029)
    assert POISSON.log_likelihood(0.0, 0.0) == 0.0
    assert POISSON.log_likelihood(0.0, 10.0) == -np.inf


def test_paper_log_likelihood_is_the_clipped_gaussian():
    rate = 0.8
    sd = math.sqrt(0.01 ** 2 + (0.02 * rate) ** 2)
    assert PAPER.log_likelihood(rate, 0.83) == pytest.approx(stats.norm.logpdf(0.83, rate, sd), rel=1e-12)
    # a reading of 0 is the mass below 0; a negative reading cannot happen
    assert PAPER.log_likelihood(0.02, 0.0) == pytest.approx(stats.norm.logcdf(0.0, 0.02, math.sqrt(1e-4 + (0.02 * 0.02) ** 2)))
    assert PAPER.log_likelihood(rate, -0.1) == -np.inf
    # far in the tail it stays finite (log_ndtr), so a posterior never sees -inf from a rare 0
    assert np.isfinite(PAPER.log_likelihood(50.0, 0.0))


@pytest.mark.parametrize("noise", [POISSON, PAPER])
def test_entry_statistics_add_up_to_the_readings_log_likelihood(noise):
    """Merged entries (sums of statistics) give the sum of the readings' log-likelihoods, up to
    a term that does not depend on the rate."""
    lik = EntryLikelihood(noise)
    rng = np.random.default_rng(3)
    readings = np.where(rng.random(12) < 0.3, 0.0, rng.gamma(2.0, 0.5, 12))
    if noise.kind == "poisson":
        readings = np.round(readings * 3) / noise.dwell_s
    cps = torch.as_tensor(readings)
    counts = torch.round(cps * noise.dwell_s)
    st = lik.stats(cps, counts, torch.tensor(noise.dwell_s, dtype=torch.float64)).sum(0)
    rates = torch.tensor([0.29, 0.5, 1.7, 6.0, 40.0], dtype=torch.float64)
    merged = lik(rates, st)
    exact = torch.stack([torch.as_tensor(noise.log_likelihood(float(r), readings)).sum() for r in rates])
    diff = (merged - exact).numpy()
    assert np.allclose(diff, diff[0], atol=1e-9)


# -- the particle update ------------------------------------------------------------------------------

def _readings(post, tips, axes, source_mm, activity, rng, noise):
    """Seeded readings of a source for the given poses (mm)."""
    rate = expected_cps(1e-3 * tips, axes, 1e-3 * source_mm, PARAMS.replace(activity_scale=activity))
    cps, counts = noise.sample(rate.numpy(), rng)
    return float(cps), float(counts)


def test_weights_are_the_exact_likelihood_of_every_reading_while_no_resampling_is_needed():
    # no continual MH moves either: they move particles and keep their weights (right for the
    # posterior, but then a weight is no longer the likelihood at its particle)
    post = posterior(ess_fraction=0.05, particles=256, background_moves=0)
    start(post, [0.0, 0.0, -0.18], 20.0)
    theta0 = post.theta.clone()
    rng = np.random.default_rng(5)
    tips = torch.tensor([[0.0, 0.0, -146.0], [10.0, 0.0, -150.0], [-8.0, 5.0, -140.0]], dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.tensor([[0.0, 0.1, -1.0], [-0.2, 0.0, -1.0], [0.1, 0.0, -1.0]],
                                                      dtype=torch.float64), dim=-1)
    total = torch.zeros(256, dtype=torch.float64)
    for i in range(3):
        cps, counts = _readings(post, tips[i], axes[i], torch.tensor([0.0, 0.0, -185.0]), 1.0, rng, POISSON)
        post.update(1e-3 * tips[i:i + 1], axes[i:i + 1], [cps], counts=[counts], dwell_s=0.1)
        lam = post.rate(theta0[0], tips[i], axes[i])
        total += torch.as_tensor(POISSON.log_likelihood(lam.numpy(), cps))
    assert int(post.moves[0]) == 0 and torch.equal(post.theta, theta0)
    lw = post.lw[0] - post.lw[0].max()
    ref = total - total.max()
    assert torch.allclose(lw, ref, atol=1e-9)


def _grid_posterior(tips, axes, cps_list, counts_list, mean_mm, sigma_mm, activity, noise, n=31, half=3.0,
                    scales=(1.0,)):
    """Brute force: the exact posterior on a grid of position x log-activity (the position prior
    an equal-weight mixture of Gaussians of sds sigma x scales)."""
    ax = np.linspace(-half * sigma_mm, half * sigma_mm, n)
    gx, gy, gz = np.meshgrid(ax, ax, ax, indexing="ij")
    pos = np.stack([gx, gy, gz], -1).reshape(-1, 3) + np.asarray(mean_mm)
    u = np.linspace(math.log(activity[0]), math.log(activity[1]), 25)
    r2 = ((pos - mean_mm) ** 2).sum(-1)
    logp = np.log(sum(np.exp(-0.5 * r2 / (c * sigma_mm) ** 2) / c ** 3 for c in scales))
    unit = UnitRate(PARAMS)
    ll = np.zeros((len(pos), len(u)))
    for tip, axis, cps, k in zip(tips, axes, cps_list, counts_list):
        a = unit(torch.as_tensor(pos), torch.as_tensor(tip), torch.as_tensor(axis)).numpy()
        lam = np.exp(u)[None, :] * a[:, None] + PARAMS.background_cps
        ll += noise.log_likelihood(lam, cps, counts=np.full(lam.shape, k) if noise.kind == "poisson" else None)
    post = logp[:, None] + ll
    w = np.exp(post - post.max())
    w /= w.sum()
    mean = (w.sum(1)[:, None] * pos).sum(0)
    s_mean = (w * np.exp(u)[None, :]).sum()
    return pos, w.sum(1), mean, s_mean


@pytest.mark.parametrize("noise, activity, scales", [(POISSON, 8.0, (1.0,)), (PAPER_BROAD, 1.0, (1.0,)),
                                                     (POISSON, 8.0, (0.5, 1.0, 1.5))])
def test_particles_agree_with_a_brute_force_grid_posterior(noise, activity, scales):
    """A small case: a source 20-30 mm from a few probe poses, informative enough that the filter
    has to resample and move (tempering, MH), not only weight; with one Gaussian prior and with
    a scale mixture (its grid spans 3 sd of the widest component)."""
    mean_mm = np.array([0.0, 0.0, -180.0])
    sigma = 6.0
    rng = np.random.default_rng(11)
    source = torch.tensor([3.0, -2.0, -178.0], dtype=torch.float64)
    tips = [np.array([0.0, 0.0, -150.0]), np.array([25.0, 0.0, -165.0]), np.array([0.0, -25.0, -170.0]),
            np.array([-20.0, 10.0, -160.0])]
    axes = [(mean_mm - t) / np.linalg.norm(mean_mm - t) for t in tips]
    cps_list, counts_list = [], []
    repeats = 20 if noise.kind == "poisson" else 1
    for tip, axis in zip(tips, axes):
        for _ in range(repeats):
            cps, k = _readings(None, torch.as_tensor(tip), torch.as_tensor(axis), source, activity, rng, noise)
            cps_list.append(float(cps))
            counts_list.append(float(k))
    all_tips = [t for t in tips for _ in range(repeats)]
    all_axes = [a for a in axes for _ in range(repeats)]
    lo, hi = 0.25 * activity, 4.0 * activity
    pos, w, grid_mean, grid_s = _grid_posterior(all_tips, all_axes, cps_list, counts_list, mean_mm, sigma,
                                                (lo, hi), noise, n=1 + int(round(30 * max(scales))),  # 0.2 sd apart
                                                half=3.0 * max(scales), scales=scales)
    post = posterior(noise, activity=(lo, hi), particles=4000, mh_steps=4, mh_budget=10 ** 8, compute_dtype="float64",
                     seed=2, sigma_scales=scales)
    start(post, 1e-3 * mean_mm, sigma)
    for tip, axis, cps, k in zip(all_tips, all_axes, cps_list, counts_list):
        post.update(1e-3 * torch.as_tensor(tip).reshape(1, 3), torch.as_tensor(axis).reshape(1, 3), [cps],
                    counts=[k], dwell_s=0.1)
    assert int(post.moves[0]) > 0  # the case does exercise resampling and moves
    pm, cov = post.mean_cov()
    grid_sd = np.sqrt((w[:, None] * (pos - grid_mean) ** 2).sum(0))
    # within 0.25 grid sd per axis (the grid's spacing is 0.2 prior sd; Monte Carlo error of 4000
    # correlated particles is a few hundredths of a sd)
    assert np.all(np.abs(1e3 * pm[0].numpy() - grid_mean) <= 0.25 * grid_sd + 0.2), (1e3 * pm[0], grid_mean, grid_sd)
    assert np.allclose(np.sqrt(np.diag(cov[0].numpy())), grid_sd, rtol=0.3)
    s_mean, _ = post.activity()
    assert float(s_mean[0]) == pytest.approx(grid_s, rel=0.15)
    # the posterior mass near the true source agrees too
    near = float(post.mass_within(1e-3 * source.reshape(1, 3), 4.0)[0])
    grid_near = w[np.linalg.norm(pos - source.numpy(), axis=1) <= 4.0].sum()
    assert abs(near - grid_near) <= 0.1


def test_merging_a_dwell_keeps_the_history_short_and_the_posterior_the_same():
    def run(tol):
        post = posterior(particles=128, merge_tol_mm=tol, ess_fraction=0.05, seed=4)
        start(post, [0.0, 0.0, -0.18], 15.0)
        tip = torch.tensor([[0.0, 0.0, -0.15]], dtype=torch.float64)
        axis = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
        for k in [0, 1, 0, 0, 2, 0, 1]:
            post.update(tip, axis, [10.0 * k], counts=[k], dwell_s=0.1)
        return post
    merged, separate = run(0.1), run(0.0)
    assert int(merged.h_len[0]) == 1 and int(separate.h_len[0]) == 7
    assert torch.allclose(merged.lw - merged.lw.max(), separate.lw - separate.lw.max(), atol=1e-9)
    done, _ = merged.history_loglik(merged.theta, torch.tensor([0]))
    done_sep, _ = separate.history_loglik(separate.theta, torch.tensor([0]))
    assert torch.allclose(done - done[0, :1], done_sep - done_sep[0, :1], atol=1e-4)
    assert int((merged.h_state[0] == DONE).sum()) == 1


def test_the_history_likelihood_is_the_cached_one_for_every_particle():
    """What the MH steps recompute (matrix products, float32) is what the update accumulated."""
    post = posterior(particles=200, seed=6)
    start(post, [0.01, 0.0, -0.18], 30.0)
    rng = np.random.default_rng(6)
    for i in range(40):
        tip = np.array([0.0, 0.0, -0.15]) + rng.normal(0, 0.01, 3)
        axis = np.array([0.2, 0.0, -1.0]) / np.linalg.norm([0.2, 0.0, -1.0])
        k = float(rng.poisson(0.4))
        post.update(torch.as_tensor(tip).reshape(1, 3), torch.as_tensor(axis).reshape(1, 3), [k / 0.1], counts=[k],
                    dwell_s=0.1)
    done, pend = post.history_loglik(post.theta, torch.tensor([0]))
    assert torch.allclose(done, post.ll_done, atol=2e-3) and float(pend.abs().max()) == 0.0


def test_activity_stays_within_its_prior_bounds_and_outside_them_is_impossible():
    post = posterior(particles=256, activity=(0.5, 2.0), seed=7)
    start(post, [0.0, 0.0, -0.18], 10.0)
    tip = torch.tensor([[0.0, 0.0, -0.16]], dtype=torch.float64)
    axis = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    # readings far brighter than the largest activity allows drive the cloud to its upper bound
    for _ in range(30):
        post.update(tip, axis, [400.0], counts=[40.0], dwell_s=0.1)
    s = torch.exp(post.theta[0, :, 3])
    assert float(s.min()) >= 0.5 - 1e-12 and float(s.max()) <= 2.0 + 1e-12
    mean, rng = post.activity()
    assert float(mean[0]) > 1.5
    th = post.theta[:, :2].clone()
    th[0, 0, 3] = math.log(2.0) + 1e-6
    th[0, 1, 3] = math.log(0.5) - 1e-6
    assert torch.isinf(post.log_prior(th, torch.tensor([0]))).all()


def test_the_depth_rule_truncates_the_prior():
    post = posterior(particles=2000, seed=8)
    start(post, [0.0, 0.0, -0.15], 30.0, plane_point_m=[0.0, 0.0, -0.146], normal=(0.0, 0.0, -1.0), depth_mm=5.0)
    depth = -(post.theta[0, :, 2] - (-146.0))
    assert float(depth.min()) >= 5.0
    # the bound on the prior's mass in a ball is an upper bound of the particles' share there
    pt = torch.tensor([[0.0, 0.0, -0.16]], dtype=torch.float64)
    share = float(((post.theta[0, :, :3] - 1e3 * pt).norm(dim=-1) <= 10.0).double().mean())
    assert share <= float(post.prior_mass_within(pt, 10.0)[0]) * 1.3 + 0.01


def test_a_scale_mixture_prior_is_the_equal_mixture_of_its_gaussians():
    """sigma_scales (0.5, 1, 2) at sigma 20 mm: the prior's draws fall within a radius as often as
    the mixture of the three Gaussians says (the chi distribution with 3 dof per component), its
    log density differs between two points as the mixture's does, its sd is the mixture's, the
    depth rule's kept share is the components' mean, and the mass bound stays an upper bound."""
    scales, sigma = (0.5, 1.0, 2.0), 20.0
    post = posterior(particles=20000, seed=12, sigma_scales=scales)
    start(post, [0.0, 0.0, -0.15], sigma)
    r = (post.theta[0, :, :3] - torch.tensor([0.0, 0.0, -150.0], dtype=torch.float64)).norm(dim=-1).numpy()
    for radius in (8.0, 15.0, 25.0, 45.0):
        expected = np.mean([stats.chi.cdf(radius / (c * sigma), 3) for c in scales])
        assert abs(float(np.mean(r <= radius)) - expected) < 0.015, (radius, np.mean(r <= radius), expected)
    mix = lambda d: math.log(sum(math.exp(-0.5 * (d / (c * sigma)) ** 2) / c ** 3 for c in scales))  # noqa: E731
    th = post.theta[:, :2].clone()
    th[0, 0, :3] = torch.tensor([5.0, 0.0, -150.0])
    th[0, 1, :3] = torch.tensor([0.0, 60.0, -150.0])
    th[0, :, 3] = 0.0
    lp = post.log_prior(th, torch.tensor([0]))[0]
    assert float(lp[0] - lp[1]) == pytest.approx(mix(5.0) - mix(60.0), rel=1e-9)
    assert float(post.prior_sd(torch.tensor([0]))[0]) == pytest.approx(sigma * math.sqrt(np.mean(np.square(scales))))
    # a face 10 mm before the centre: each component keeps Phi(10 / sd) of its mass
    start(post, [0.0, 0.0, -0.15], sigma, plane_point_m=[0.0, 0.0, -0.14], normal=(0.0, 0.0, -1.0), depth_mm=0.0)
    expected = np.mean([stats.norm.cdf(10.0 / (c * sigma)) for c in scales])
    assert float(post.kept[0]) == pytest.approx(expected, rel=1e-9)
    pt = torch.tensor([[0.0, 0.0, -0.152]], dtype=torch.float64)
    share = float(((post.theta[0, :, :3] - 1e3 * pt).norm(dim=-1) <= 6.0).double().mean())
    assert share <= float(post.prior_mass_within(pt, 6.0)[0])


def test_a_prior_without_components_is_refused():
    with pytest.raises(PosteriorError, match="sigma_scales"):
        posterior(sigma_scales=())
    with pytest.raises(PosteriorError, match="sigma_scales"):
        posterior(sigma_scales=(1.0, 0.0))


def test_a_support_test_truncates_the_prior_and_its_mass_bound_stays_an_upper_bound():
    """Only points the owner's support accepts (here: x >= 0, half of the Gaussian) get prior
    particles, MH proposals outside it are impossible, and the bound on the prior's mass in a ball
    counts the smaller share the truncation keeps (about twice the untruncated bound)."""
    post = posterior(particles=4000, seed=9)
    start(post, [0.0, 0.0, -0.15], 30.0)
    untruncated = float(post.prior_mass_within(torch.tensor([[0.005, 0.0, -0.15]], dtype=torch.float64), 8.0)[0])
    post.support = lambda p, idx: p[..., 0] >= 0.0
    start(post, [0.0, 0.0, -0.15], 30.0)
    assert float(post.theta[0, :, 0].min()) >= 0.0
    outside = post.theta.clone()
    outside[0, :, 0] = -1.0
    assert bool(torch.isinf(post.log_prior(outside, torch.tensor([0]))).all())
    pt = torch.tensor([[0.005, 0.0, -0.15]], dtype=torch.float64)
    bound = float(post.prior_mass_within(pt, 8.0)[0])
    share = float(((post.theta[0, :, :3] - 1e3 * pt).norm(dim=-1) <= 8.0).double().mean())
    assert 1.8 * untruncated <= bound <= 2.3 * untruncated
    assert share <= bound


def test_the_prior_holds_only_sources_within_the_arms_reach():
    """The node's prior (70 mm about the nominal target) with ``within_reach``, truncated to where
    the probe tip can be put: almost every particle passes the episodes' IK reachability (about 87 % of the untruncated
    prior in front of the face does), and no episode target falls outside it."""
    from dvrk_radioguide.control.modes import make_controller
    from dvrk_radioguide.control.controller import Observation
    from dvrk_radioguide.sim import episodes
    from dvrk_radioguide.sim.simulator import default_kinematics
    setup = episodes.EpisodeSetup.from_config()
    kin = default_kinematics(torch.float64, "cpu")
    setting = setup.noise_setting("poisson")
    from dvrk_radioguide.control.modes import controller_config
    cfg = controller_config()
    cfg["bayes_prior"] = dict(cfg["bayes_prior"], within_reach=True)
    ctl = make_controller("bayes", 1, kin, setting.params, setting.noise, config=cfg).inner
    q = torch.as_tensor(setup.start_q, dtype=torch.float64).reshape(1, 6)
    tip, axis = kin.probe_tip_axis(q)
    z = torch.zeros(1, dtype=torch.float64)
    ctl.reset(Observation(q, torch.zeros_like(q), tip, axis, z, z.clone(), torch.zeros(1, dtype=torch.long), None, None))
    points = 1e-3 * ctl.posterior.theta[0, :, :3].numpy()
    assert setup.reachable(points).mean() >= 0.97
    targets = torch.as_tensor(setup.draw_targets(70.0, 300, 11), dtype=torch.float64)
    assert bool(ctl._within_reach(1e3 * targets[None], torch.tensor([0])).all())


def test_a_reading_changes_only_the_arms_in_its_mask():
    post = posterior(n=2, particles=64, seed=9)
    start(post, [0.0, 0.0, -0.18], 20.0)
    before = post.theta[1].clone(), post.lw[1].clone()
    tip = torch.tensor([[0.0, 0.0, -0.17], [0.01, 0.0, -0.15]], dtype=torch.float64)
    axis = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    for _ in range(5):  # bright readings: arm 0 resamples and moves
        post.update(tip, axis, [200.0, 0.0], counts=[20.0, 0.0], dwell_s=0.1, mask=torch.tensor([True, False]))
    assert int(post.moves[0]) > 0 and int(post.readings[0]) == 5
    assert int(post.readings[1]) == 0 and int(post.h_len[1]) == 0
    assert torch.equal(post.theta[1], before[0]) and torch.equal(post.lw[1], before[1])
    # a non-finite reading is skipped
    post.update(tip, axis, [float("nan"), 0.0], counts=[float("nan"), 0.0], dwell_s=0.1)
    assert int(post.readings[0]) == 5 and int(post.readings[1]) == 1
