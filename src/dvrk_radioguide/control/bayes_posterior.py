"""The posterior over the source position and activity, for N arms: a resample-move particle filter.

State per particle: the source position p (mm, PSM base frame) and u = log s, the activity scale
relative to the paper's calibration source. Every reading enters through its exact likelihood:

- ``poisson``: counts k over a dwell tau, log p(k | p, s) = k log(lam) - lam tau + const, with
  lam = s A(p; tip, axis) + b C2 (``probe_model``: A is the rate of a unit-activity source
  without background, linear in s);
- ``paper`` (and ``none``): the reading is max(0, lam + N(0, v(lam))), v = sigma_abs^2 +
  (sigma_rel lam)^2 (``counting_noise``): the Gaussian density for a positive reading, the mass
  Phi(-lam / sqrt(v)) below zero for a reading of 0. ``none`` has no likelihood of its own; it
  is treated as ``paper`` with the noise model's sigmas (a model-error allowance).

Why particles and not a grid, and why not a grid over s per particle (Rao-Blackwellised): the
paper-like noise resolves the rate to 2 % from one reading, which pins s to about 2 % and the
position to a fraction of a millimetre within a few readings; a fixed grid over a prior region
of 10^6-10^7 mm^3 cannot hold that, nor can an S-point grid over s spanning 0.05x-20x. Poisson
readings near the source do the same after a few hundred counts. Particles that move (MH steps
on the exact posterior) follow the posterior wherever it goes, with one representation and one
stop rule for both noise models.

The filter (a sequential Monte Carlo sampler with adaptive tempering):

- prior: an isotropic Gaussian in position (config ``bayes_prior``), or an equal-weight mixture of
  such Gaussians about one centre whose sds are sigma times ``sigma_scales`` (a scale mixture:
  more mass near the centre and heavier tails than one Gaussian of the same sd), truncated to sources at least
  ``min_depth_mm`` in front of the start detector face (the episodes' rule: behind it no reading
  can see the source) and, where the owner gives a ``support`` test, to the points it accepts
  (the controller's: where the probe tip can be put), times a log-uniform activity on
  [activity_min, activity_max];
- a reading is appended to the arm's history and assimilated by raising its likelihood's
  exponent from 0 to 1 in steps chosen so the effective sample size (ESS) of the weights does not
  fall below ``ess_fraction`` P within a step (one step for the typical weak Poisson reading,
  several for a sharp one); whenever the ESS falls below that, the particles are resampled
  (systematic) and moved by ``mh_steps`` random-walk Metropolis-Hastings steps whose target is
  the exact tempered posterior (prior x the likelihood of the whole history). The proposal is a
  Gaussian with the particles' covariance, scaled by an acceptance-adapted factor per arm, and at
  random one fifth of that scale for half of the particles (so small modes keep mixing when the
  cloud spans several);
- readings at the pose of the previous history entry (a dwell; within ``merge_tol_mm`` and
  ``merge_tol_deg``) are added to that entry's sufficient statistics (counts and dwell; the
  Gaussian's n, sum, sum of squares and zero count) instead of a new entry: exact for Poisson
  and the Gaussian (the likelihood is additive in them, the pose is the entry's), and it keeps the
  history short where the probe holds still.

All tensors are (N, ...) over arms; arms are independent (masks select which take a reading).
"""
import math

import torch

from ..config import Field

#: Poisson statistics per history entry: [counts, dwell_s, 0, 0]; Gaussian: [n_pos, sum y, sum y^2, n_zero].
N_STATS = 4
EMPTY, DONE, PENDING = 0, 1, 2

BAYES_POSTERIOR_SCHEMA = {
    "particles": Field(int, 512, "particles per arm", low=16, high=100000),
    "ess_fraction": Field(float, 0.5, "resample and move when the ESS falls below this fraction of the particles",
                          low=0.05, high=0.99),
    "mh_steps": Field(int, 2, "MH moves owed per particle after each resampling", low=0, high=100),
    "background_moves": Field(int, 32, "MH moves owed per arm and cycle besides (the cloud keeps exploring)",
                              low=0, high=100000),
    # The moves per cycle are bounded by the budget (particles x history entries evaluated), so a
    # cycle's time stays bounded however long the history grows; what is owed beyond it is paid in
    # the next cycles.
    "mh_budget": Field(int, 262144, "particle x entry evaluations of MH moves per arm, cycle and tempering "
                       "stage", low=1000, high=10 ** 9),
    "mh_min_chunk": Field(int, 16, "particles moved at least per MH step however long the history", low=1,
                          high=100000),
    "mh_scale": Field(float, 1.19, "initial random-walk scale, times the particles' covariance (2.38 / sqrt(4))",
                      low=0.01, high=10.0),
    # Data-driven moves: a share of the MH proposals put the source in the field of view of one of
    # the last readings that saw something (a count; for the Gaussian noise a reading 3 sd above the
    # background), so a source where no particle was is found as soon as the readings point there.
    "birth_fraction": Field(float, 0.25, "share of MH proposals drawn in the view of a recent bright reading",
                            low=0.0, high=1.0),
    "birth_readings": Field(int, 16, "how many recent bright readings those proposals use", low=1, high=1024),
    "birth_range_mm": Field(list, [2.0, 80.0], "distances (mm) from the tip they propose", length=2, low=0.0),
    "birth_cone_deg": Field(float, 40.0, "half-angle about the probe axis they propose within", low=1.0,
                            high=89.0),
    "birth_defensive": Field(float, 0.3, "share of those drawn from the prior instead (keeps the proposal "
                             "density positive wherever the posterior is)", low=0.01, high=1.0),
    "max_stages": Field(int, 60, "tempering stages per reading at most (then the rest in one)", low=1, high=10000),
    "merge_tol_mm": Field(float, 0.1, "a reading this close to the last entry's tip joins it (mm)",
                          low=0.0, high=10.0),
    "merge_tol_deg": Field(float, 0.2, "... and this close in axis direction (deg)", low=0.0, high=10.0),
    "history_chunk": Field(int, 32768, "particle x entry evaluations per chunk of a history likelihood",
                           low=1000, high=1000000000),
    # The history's log-likelihood (the MH steps) and the planner's rates in float32 run 2.5x
    # faster here than in float64; their sums over a thousand entries then differ from float64 by
    # about 1e-4 nats, far below what moves an MH decision or a plan.
    "compute_dtype": Field(str, "float32", "dtype of the history likelihood and the planner's rates",
                           choices=("float32", "float64")),
}


class PosteriorError(ValueError):
    """A posterior set-up or an input it cannot use."""


class UnitRate:
    """A(p; tip, axis): the model's rate of a unit-activity source without background (cps).

    The same equations as ``probe_model.expected_cps`` (held equal by a test), written with the
    cosine and sine of the detection angle as ratios of lengths (along the axis, across it), which
    needs no trigonometric call: f = min(1, (2r/l) along / across) in front of the face, 0 from
    90 deg; the solid-angle term as (r/q) (r/(q + d)) / 2, q = sqrt(r^2 + d^2).
    """

    def __init__(self, params):
        self.r = float(params.r_mm)
        self.c1 = float(params.c1)
        self.ratio = 2.0 * self.r / float(params.l_mm)

    def __call__(self, p, tip, axis):
        """p, tip (..., 3) in mm, axis (..., 3) unit vectors, broadcasting; returns (...)."""
        v = p - tip
        d2 = (v * v).sum(-1)
        along = (v * axis).sum(-1)
        across = (d2 - along * along).clamp_min(0.0).sqrt()
        d = d2.sqrt()
        q = (d2 + self.r * self.r).sqrt()
        geom = (0.5 * self.c1 * self.r * self.r) / (q * (q + d))
        # cos/sin of the angle as along/across; 1 inside the cone, 0 at or behind the face; a
        # source on the tip (d = 0) counts as on the axis, as in probe_model
        f = (self.ratio * along / across.clamp_min(1e-300)).clamp(max=1.0)
        f = torch.where(along > 0.0, f, torch.zeros_like(f))
        f = torch.where(d2 > 0.0, f, torch.ones_like(f))
        return geom * f

    def pairs(self, p, tip, axis):
        """The same for every particle against every pose: p (k, P, 3), tip and axis (k, H, 3)
        in mm; returns (k, P, H). Distances and projections come from matrix products about the
        particles' centre (no (k, P, H, 3) intermediate), which is several times faster."""
        c = p.mean(1, keepdim=True)
        pc, tc = p - c, tip - c
        pp = (pc * pc).sum(-1)[:, :, None]
        tt = (tc * tc).sum(-1)[:, None, :]
        ta = (tc * axis).sum(-1)[:, None, :]
        d2 = (pp + tt - 2.0 * torch.matmul(pc, tc.transpose(1, 2))).clamp_min(0.0)
        along = torch.matmul(pc, axis.transpose(1, 2)) - ta
        across = (d2 - along * along).clamp_min(0.0).sqrt()
        # fewer operations on the (k, P, H) tensors than __call__: (r/q)(r/(q + d)) = 1 - d/q
        # (q^2 - d^2 = r^2), whose cancellation costs at most 1e-4 of the rate at 500 mm in
        # float32; and along / across <= 0 behind the face, so clamping it to [0, 1] is f there
        geom = (0.5 * self.c1) * (1.0 - (d2 / (d2 + self.r * self.r)).sqrt())
        f = (self.ratio * along / across.clamp_min(1e-30)).clamp(0.0, 1.0)
        f = torch.where(d2 > 0.0, f, torch.ones_like(f))
        return geom * f


def _normal_logsf(z):
    """log(1 - Phi(z)), stable for large z."""
    return torch.special.log_ndtr(-z)


class EntryLikelihood:
    """Log-likelihood of history entries' sufficient statistics at rates lam, without the terms
    that do not depend on lam (so that merged entries add up exactly)."""

    def __init__(self, noise):
        self.kind = noise.kind
        self.poisson = noise.kind == "poisson"
        self.sigma_abs2 = float(noise.sigma_abs) ** 2
        self.sigma_rel2 = float(noise.sigma_rel) ** 2
        if not self.poisson and self.sigma_abs2 <= 0.0 and self.sigma_rel2 <= 0.0:
            raise PosteriorError("the Gaussian likelihood needs sigma_abs or sigma_rel > 0")

    def stats(self, cps, counts, dwell_s):
        """Statistics (..., 4) of single readings."""
        z = torch.zeros_like(cps)
        if self.poisson:
            return torch.stack([counts, dwell_s.expand_as(cps) if torch.is_tensor(dwell_s) else z + dwell_s, z, z], -1)
        pos = (cps > 0.0).to(cps.dtype)
        return torch.stack([pos, cps * pos, cps * cps * pos, 1.0 - pos], -1)

    def __call__(self, lam, stats):
        """lam (...) > 0, stats (..., 4) broadcasting; returns (...)."""
        if self.poisson:
            k, tau = stats[..., 0], stats[..., 1]
            tiny = torch.finfo(lam.dtype).tiny
            return torch.where(k > 0, k * torch.log(lam.clamp_min(tiny)), torch.zeros_like(lam)) - lam * tau
        n, s1, s2, n0 = stats[..., 0], stats[..., 1], stats[..., 2], stats[..., 3]
        v = self.sigma_abs2 + self.sigma_rel2 * lam * lam
        quad = (s2 - 2.0 * lam * s1 + n * lam * lam) / (2.0 * v)
        out = -0.5 * n * torch.log(v) - quad
        zero = torch.where(n0 > 0, n0 * _normal_logsf(lam / v.sqrt()), torch.zeros_like(lam))
        return out + zero


class BayesPosterior:
    """Particles over (position, log activity) for N arms; see the module docstring.

    ``params``: the believed ``ProbeParams`` (its background is used; its activity is not: the
    activity is unknown and estimated). ``noise``: the ``NoiseModel`` whose likelihood is used.
    ``cfg``: section ``bayes_posterior``. ``activity_range``: (min, max) of the log-uniform prior.
    """

    def __init__(self, n, params, noise, cfg, activity_range, dtype=torch.float64, device="cpu", seed=0,
                 support=None, sigma_scales=(1.0,)):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise PosteriorError("n must be an integer >= 1, got %r" % (n,))
        lo, hi = float(activity_range[0]), float(activity_range[1])
        if not (0.0 < lo < hi and math.isfinite(hi)):
            raise PosteriorError("activity range must be 0 < min < max, got %r" % (activity_range,))
        scales = [float(v) for v in sigma_scales]
        if not scales or not all(0.0 < v < math.inf for v in scales):
            raise PosteriorError("sigma_scales must be one or more positive numbers, got %r" % (sigma_scales,))
        self.n, self.cfg = n, dict(cfg)
        # the prior's components: sds sigma x scales, equal weights
        self.scales = torch.tensor(scales, dtype=dtype, device=torch.device(device))
        self.log_mix = -math.log(len(scales))
        self.P = int(self.cfg["particles"])
        self.dtype, self.device = dtype, torch.device(device)
        self.unit = UnitRate(params)
        self.background = float(params.background_cps)
        self.lik = EntryLikelihood(noise)
        self.compute_dtype = torch.float32 if self.cfg["compute_dtype"] == "float32" else torch.float64
        self.u_lo, self.u_hi = math.log(lo), math.log(hi)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed))
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=self.device)  # noqa: E731
        P = self.P
        self.theta = z(n, P, 4)
        self.lw = z(n, P)
        self.ll_done = z(n, P)
        self.ll_pend = z(n, P)
        self.beta = torch.ones(n, dtype=dtype, device=self.device)
        self.scale = torch.full((n,), self.cfg["mh_scale"], dtype=dtype, device=self.device)
        cap = 64
        self.h_tip = z(n, cap, 3)
        self.h_axis = z(n, cap, 3)
        self.h_stats = z(n, cap, N_STATS)
        self.h_state = torch.zeros(n, cap, dtype=torch.long, device=self.device)
        self.h_len = torch.zeros(n, dtype=torch.long, device=self.device)
        self.merge_into = torch.full((n,), -1, dtype=torch.long, device=self.device)
        self.prior_mean = z(n, 3)
        self.prior_sigma = torch.ones(n, dtype=dtype, device=self.device)
        self.plane_point = z(n, 3)
        self.plane_normal = z(n, 3)
        self.plane_normal[:, 2] = 1.0
        self.min_depth = z(n)
        # support(p (k, P, 3) mm, idx (k,)) -> (k, P) bool: where the prior has mass, or None
        self.support = support
        self.kept = torch.ones(n, dtype=dtype, device=self.device)  # the truncations' share of the Gaussian
        self.readings = torch.zeros(n, dtype=torch.long, device=self.device)
        self.total_counts = z(n)
        self.started = torch.zeros(n, dtype=torch.bool, device=self.device)
        # diagnostics: resample-move events and MH acceptance, per arm since reset
        self.moves = torch.zeros(n, dtype=torch.long, device=self.device)  # resamplings
        self.accept_rate = z(n)
        self.owed = torch.zeros(n, dtype=torch.long, device=self.device)    # particle moves to make
        self.surprise = z(n)  # the last reading's distance from the posterior predictive (sd)
        self.cursor = torch.zeros(n, dtype=torch.long, device=self.device)  # next particle to move
        kb = int(self.cfg["birth_readings"])
        self.hot_tip, self.hot_axis = z(n, kb, 3), z(n, kb, 3)
        self.hot_n = torch.zeros(n, dtype=torch.long, device=self.device)   # bright readings seen
        self._rows = torch.arange(n, device=self.device)

    # -- helpers -------------------------------------------------------------------------------

    def _mask(self, mask):
        if mask is None:
            return torch.ones(self.n, dtype=torch.bool, device=self.device)
        mask = torch.as_tensor(mask, device=self.device) != 0
        if tuple(mask.shape) != (self.n,):
            raise PosteriorError("mask must have shape (%d,), got %s" % (self.n, tuple(mask.shape)))
        return mask

    def _rand(self, *shape):
        return torch.rand(shape, generator=self.gen, dtype=self.dtype, device=self.device)

    def _randn(self, *shape):
        return torch.randn(shape, generator=self.gen, dtype=self.dtype, device=self.device)

    def _sigmas(self, idx):
        """The prior components' sds (k, J) mm of arms idx."""
        return self.prior_sigma[idx][:, None] * self.scales

    def prior_sd(self, idx):
        """The position prior's sd per axis (k,) mm, untruncated (of the mixture, if one)."""
        return self.prior_sigma[idx] * torch.sqrt((self.scales * self.scales).mean())

    def _gauss_log_density(self, p, idx):
        """log density (k, m) of the untruncated position prior at p (k, m, 3) mm."""
        sig = self._sigmas(idx)[:, None]                                  # (k, 1, J)
        r2 = ((p - self.prior_mean[idx][:, None]) ** 2).sum(-1)[..., None]
        return torch.logsumexp(self.log_mix - 0.5 * r2 / (sig * sig) - 3.0 * torch.log(sig), -1) \
            - 1.5 * math.log(2.0 * math.pi)

    def prior_position_draws(self, idx, m, generator=None):
        """m draws (k, m, 3) mm of the untruncated position prior of arms idx (from ``generator``,
        default the posterior's own)."""
        k, gen = idx.shape[0], self.gen if generator is None else generator
        opts = dict(generator=gen, dtype=self.dtype, device=self.device)
        if self.scales.numel() == 1:
            return self.prior_mean[idx][:, None] + self.prior_sigma[idx][:, None, None] * torch.randn(k, m, 3, **opts)
        j = (torch.rand(k, m, **opts) * self.scales.numel()).long().clamp_max(self.scales.numel() - 1)
        sig = torch.gather(self._sigmas(idx), 1, j)
        return self.prior_mean[idx][:, None] + sig[..., None] * torch.randn(k, m, 3, **opts)

    def log_prior(self, theta, idx):
        """Log prior density (up to a constant) of theta (k, P, 4) for arms idx (k,)."""
        p, u = theta[..., :3], theta[..., 3]
        # one Gaussian keeps its own arithmetic (no log-sum-exp): the same MH decisions, bit for
        # bit, as before the mixture existed, and fewer operations per particle
        if self.scales.numel() == 1:
            mean, sig = self.prior_mean[idx][:, None], self.prior_sigma[idx][:, None]
            lp = -0.5 * ((p - mean) ** 2).sum(-1) / (sig * sig)
        else:
            lp = self._gauss_log_density(p, idx)
        depth = ((p - self.plane_point[idx][:, None]) * self.plane_normal[idx][:, None]).sum(-1)
        ok = (depth >= self.min_depth[idx][:, None]) & (u >= self.u_lo) & (u <= self.u_hi)
        if self.support is not None:
            ok = ok & self.support(p, idx)
        return torch.where(ok, lp, torch.full_like(lp, -math.inf))

    def _kept_share(self, idx, draws=4096):
        """A lower bound (k,) on the share of the prior's Gaussian (or mixture) its truncations
        keep: the half-space's share exactly, times the support's share of the half-space by
        Monte Carlo less three standard errors (so ``prior_mass_within`` stays an upper bound)."""
        sl_mean, sig = self.prior_mean[idx], self._sigmas(idx)
        depth_mean = ((sl_mean - self.plane_point[idx]) * self.plane_normal[idx]).sum(-1) - self.min_depth[idx]
        half = (0.5 * torch.special.erfc(-depth_mean[:, None] / (sig * math.sqrt(2.0)))).mean(-1)
        if self.support is None:
            return half
        p = self.prior_position_draws(idx, draws)
        depth = ((p - self.plane_point[idx][:, None]) * self.plane_normal[idx][:, None]).sum(-1)
        front = depth >= self.min_depth[idx][:, None]
        inside = front & self.support(p, idx)
        m = front.sum(-1).clamp_min(1).to(self.dtype)
        f = inside.sum(-1).to(self.dtype) / m
        return half * (f - 3.0 * torch.sqrt(f * (1.0 - f) / m)).clamp_min(1e-3)

    def _draw_prior(self, idx):
        """Fresh prior particles (k, P, 4) for arms idx, by rejection (the truncation)."""
        k, P = idx.shape[0], self.P
        out = torch.zeros(k, P, 4, dtype=self.dtype, device=self.device)
        need = torch.ones(k, P, dtype=torch.bool, device=self.device)
        for _ in range(200):
            if not bool(need.any()):
                break
            cand = torch.cat([self.prior_position_draws(idx, P),
                              self.u_lo + (self.u_hi - self.u_lo) * self._rand(k, P, 1)], -1)
            ok = torch.isfinite(self.log_prior(cand, idx)) & need
            out = torch.where(ok[..., None], cand, out)
            need = need & ~ok
        if bool(need.any()):
            raise PosteriorError("the prior's truncation leaves (almost) no mass: check the prior mean, sigma "
                                 "and the depth rule")
        return out

    def _grow(self, needed):
        cap = self.h_tip.shape[1]
        if needed <= cap:
            return
        new = max(needed, 2 * cap)
        pad = new - cap
        z = lambda t, *s: torch.cat([t, torch.zeros(t.shape[0], pad, *s, dtype=t.dtype, device=t.device)], 1)  # noqa
        self.h_tip, self.h_axis = z(self.h_tip, 3), z(self.h_axis, 3)
        self.h_stats = z(self.h_stats, N_STATS)
        self.h_state = z(self.h_state)

    # -- episodes ------------------------------------------------------------------------------

    def reset(self, mask, prior_mean_m, prior_sigma_mm, plane_point_m, plane_normal, min_depth_mm):
        """Start the arms in ``mask`` from the prior: Gaussian mean (N, 3) m and sigma (N,) mm,
        truncated to sources at least ``min_depth_mm`` (N,) in front of the plane through
        ``plane_point_m`` (N, 3) with unit normal ``plane_normal`` (N, 3)."""
        mask = self._mask(mask)
        idx = torch.nonzero(mask).flatten()
        if idx.numel() == 0:
            return
        as_t = lambda x: torch.as_tensor(x, dtype=self.dtype, device=self.device)  # noqa: E731
        self.prior_mean[idx] = (1e3 * as_t(prior_mean_m)).reshape(self.n, 3)[idx]
        self.prior_sigma[idx] = as_t(prior_sigma_mm).reshape(-1).expand(self.n)[idx]
        self.plane_point[idx] = (1e3 * as_t(plane_point_m)).reshape(self.n, 3)[idx]
        normal = as_t(plane_normal).reshape(self.n, 3)[idx]
        self.plane_normal[idx] = normal / normal.norm(dim=-1, keepdim=True)
        self.min_depth[idx] = as_t(min_depth_mm).reshape(-1).expand(self.n)[idx]
        self.theta[idx] = self._draw_prior(idx)
        self.kept[idx] = self._kept_share(idx)
        self.lw[idx] = 0.0
        self.ll_done[idx] = 0.0
        self.ll_pend[idx] = 0.0
        self.beta[idx] = 1.0
        self.scale[idx] = self.cfg["mh_scale"]
        self.h_state[idx] = EMPTY
        self.h_len[idx] = 0
        self.merge_into[idx] = -1
        self.readings[idx] = 0
        self.total_counts[idx] = 0.0
        self.moves[idx] = 0
        self.accept_rate[idx] = 0.25
        self.owed[idx] = 0
        self.cursor[idx] = 0
        self.hot_n[idx] = 0
        self.surprise[idx] = 0.0
        self.started[idx] = True

    # -- likelihood ----------------------------------------------------------------------------

    def rate(self, theta, tip_mm, axis):
        """Expected rate (cps) for particles theta (..., 4) at probe poses (broadcasting)."""
        return torch.exp(theta[..., 3]) * self.unit(theta[..., :3], tip_mm, axis) + self.background

    def history_loglik(self, theta, idx):
        """(done, pending) log-likelihood sums (k, P) of the history of arms idx at theta (k, P, 4)."""
        k, P = theta.shape[0], theta.shape[1]
        h = int(self.h_len[idx].max()) if idx.numel() else 0
        done = torch.zeros(k, P, dtype=self.dtype, device=self.device)
        pend = torch.zeros(k, P, dtype=self.dtype, device=self.device)
        if h == 0:
            return done, pend
        cd = self.compute_dtype
        tip = self.h_tip[idx, :h].to(cd)          # (k, h, 3)
        axis = self.h_axis[idx, :h].to(cd)
        stats = self.h_stats[idx, :h][:, None].to(cd)    # (k, 1, h, 4)
        state = self.h_state[idx, :h][:, None]    # (k, 1, h)
        w_done = (state == DONE).to(cd)
        w_pend = (state == PENDING).to(cd)
        theta = theta.to(cd)
        # chunks of particles small enough to stay in cache (measured: 64 x 1000 entries was the
        # fastest of 32-512 particles per chunk, 3x faster than all 512 at once)
        chunk = max(1, int(self.cfg["history_chunk"]) // max(1, k * h))
        for a in range(0, P, chunk):
            th = theta[:, a:a + chunk]            # (k, c, 4)
            lam = torch.exp(th[..., 3])[..., None] * self.unit.pairs(th[..., :3], tip, axis) + self.background
            ll = self.lik(lam, stats)
            done[:, a:a + chunk] = (ll * w_done).sum(-1).to(self.dtype)
            pend[:, a:a + chunk] = (ll * w_pend).sum(-1).to(self.dtype)
        return done, pend

    # -- readings ------------------------------------------------------------------------------

    def update(self, tip_m, axis, cps, counts=None, dwell_s=None, mask=None):
        """Assimilate one reading per arm in ``mask``: tip (N, 3) m, axis (N, 3), cps (N,), and for
        Poisson the counts (N,) and dwell (N,) s. Non-finite readings are skipped."""
        mask = self._mask(mask)
        as_t = lambda x: torch.as_tensor(x, dtype=self.dtype, device=self.device)  # noqa: E731
        tip = 1e3 * as_t(tip_m).reshape(self.n, 3)
        axis = as_t(axis).reshape(self.n, 3)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        cps = as_t(cps).reshape(self.n)
        if self.lik.poisson:
            if dwell_s is None or counts is None:
                raise PosteriorError("Poisson readings need counts and dwell_s")
            counts = as_t(counts).reshape(-1).expand(self.n)
            dwell = as_t(dwell_s).reshape(-1).expand(self.n)
            finite = torch.isfinite(counts) & (counts >= 0) & torch.isfinite(dwell) & (dwell > 0)
        else:
            counts = torch.zeros_like(cps)
            dwell = torch.zeros_like(cps)
            finite = torch.isfinite(cps) & (cps >= 0)
        mask = mask & finite & torch.isfinite(tip).all(-1) & torch.isfinite(axis).all(-1) & self.started
        idx = torch.nonzero(mask).flatten()
        if idx.numel() == 0:
            return
        self._grow(int(self.h_len[idx].max()) + 1)
        stats = self.lik.stats(cps[idx], counts[idx], dwell[idx])
        # a reading at the pose of the arm's last entry (the probe held still) joins that entry
        last = (self.h_len[idx] - 1).clamp_min(0)
        has_last = self.h_len[idx] > 0
        dtip = (self.h_tip[idx, last] - tip[idx]).norm(dim=-1)
        cosang = (self.h_axis[idx, last] * axis[idx]).sum(-1)
        # (a tolerance of 0 turns merging off: the same pose then still makes a new entry)
        merge = has_last & (self.cfg["merge_tol_mm"] > 0.0) & (dtip <= self.cfg["merge_tol_mm"]) & \
            (cosang >= math.cos(math.radians(self.cfg["merge_tol_deg"])))
        slot = self.h_len[idx]
        self.h_tip[idx, slot] = torch.where(merge[:, None], self.h_tip[idx, last], tip[idx])
        self.h_axis[idx, slot] = torch.where(merge[:, None], self.h_axis[idx, last], axis[idx])
        self.h_stats[idx, slot] = stats
        self.h_state[idx, slot] = PENDING
        self.h_len[idx] += 1
        self.merge_into[idx] = torch.where(merge, last, torch.full_like(last, -1))
        self.readings[idx] += 1
        self.total_counts[idx] += counts[idx]
        if self.lik.poisson:
            bright = counts[idx] >= 1.0
        else:
            b = self.background
            bright = cps[idx] >= b + 3.0 * math.sqrt(self.lik.sigma_abs2 + self.lik.sigma_rel2 * b * b)
        if bool(bright.any()):
            hi = idx[bright]
            ring = self.hot_n[hi] % self.hot_tip.shape[1]
            self.hot_tip[hi, ring] = self.h_tip[hi, slot[bright]]
            self.hot_axis[hi, ring] = self.h_axis[hi, slot[bright]]
            self.hot_n[hi] += 1
        lam = self.rate(self.theta[idx], self.h_tip[idx, slot][:, None], self.h_axis[idx, slot][:, None])
        self.surprise[idx] = self._surprise(idx, lam, cps[idx], counts[idx], dwell[idx])
        self.ll_pend[idx] = self.lik(lam, stats[:, None])
        self.beta[idx] = 0.0
        self._assimilate(idx)

    def _surprise(self, idx, lam, cps, counts, dwell):
        """How far (in sd) a reading lies from what the posterior predicted before it (k,): the
        posterior predictive's mean and variance at the reading's pose (the particles' rates and
        the noise model's spread about each)."""
        w = torch.softmax(self.lw[idx], -1)
        if self.lik.poisson:
            mu = lam * dwell[:, None]
            mean = (w * mu).sum(-1)
            var = (w * (mu + mu * mu)).sum(-1) - mean * mean
            y = counts
        else:
            v = self.lik.sigma_abs2 + self.lik.sigma_rel2 * lam * lam
            mean = (w * lam).sum(-1)
            var = (w * (v + lam * lam)).sum(-1) - mean * mean
            y = cps
        return (y - mean) / var.clamp_min(1e-300).sqrt()

    def _ess(self, lw):
        w = torch.softmax(lw, -1)
        return 1.0 / (w * w).sum(-1)

    def _assimilate(self, idx):
        """Raise the pending exponent of arms idx to 1, resampling and moving as needed, then the
        cycle's MH moves (``_pay``)."""
        thr = self.cfg["ess_fraction"] * self.P
        active = idx
        for stage in range(int(self.cfg["max_stages"]) + 1):
            if active.numel() == 0:
                break
            lw, lp = self.lw[active], self.ll_pend[active]
            room = 1.0 - self.beta[active]
            last_stage = stage == int(self.cfg["max_stages"])
            full_ok = (self._ess(lw + room[:, None] * lp) >= thr) | last_stage
            delta = torch.where(full_ok, room, self._bisect(lw, lp, room, thr))
            self.lw[active] = lw + delta[:, None] * lp
            self.beta[active] = torch.where(full_ok, torch.ones_like(delta), self.beta[active] + delta)
            low = self._ess(self.lw[active]) < thr * (1.0 + 1e-9)
            if bool(low.any()):
                # within a reading's tempering the moves are paid at once: the next stage needs a
                # cloud that is spread again (each stage gets the cycle's budget)
                self._resample(active[low])
                self._pay(active[low])
            fin = self.beta[active] >= 1.0
            if bool(fin.any()):
                self._finish(active[fin])
            active = active[~fin]
        self.lw[idx] = self.lw[idx] - self.lw[idx].max(-1, keepdim=True).values
        # the continual moves: some particles every cycle, so the cloud keeps exploring the
        # posterior (a source where no particle is gets particles once the readings favour it)
        self.owed[idx] += int(self.cfg["background_moves"])
        self._pay(idx)

    def _bisect(self, lw, lp, room, thr, iters=30):
        lo = torch.zeros_like(room)
        hi = room.clone()
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            ok = self._ess(lw + mid[:, None] * lp) >= thr
            lo = torch.where(ok, mid, lo)
            hi = torch.where(ok, hi, mid)
        return lo

    def _finish(self, idx):
        """The pending reading of arms idx is fully assimilated: fold it into the history."""
        self.ll_done[idx] = self.ll_done[idx] + self.ll_pend[idx]
        self.ll_pend[idx] = 0.0
        slot = self.h_len[idx] - 1
        into = self.merge_into[idx]
        merged = into >= 0
        if bool(merged.any()):
            a, s, t = idx[merged], slot[merged], into[merged]
            self.h_stats[a, t] = self.h_stats[a, t] + self.h_stats[a, s]
            self.h_state[a, s] = EMPTY
            self.h_stats[a, s] = 0.0
            self.h_len[a] -= 1
        keep = idx[~merged]
        if keep.numel():
            self.h_state[keep, slot[~merged]] = DONE
        self.merge_into[idx] = -1
        self.beta[idx] = 1.0

    def _resample(self, idx, draws=None, rand=None):
        """Systematic resampling of arms idx, the particles then put in a random order (so that a
        run of indices is a random subset, for ``_pay``); owes mh_steps moves per particle.
        ``draws``: (theta (k, M, 4), log weights (k, M), done, pend) to resample from instead of
        the particles; ``rand(*shape)``: uniform draws (default the posterior's own stream)."""
        k, P = idx.shape[0], self.P
        rand = self._rand if rand is None else rand
        theta, lw, done, pend = (self.theta[idx], self.lw[idx], self.ll_done[idx], self.ll_pend[idx]) \
            if draws is None else draws
        w = torch.nan_to_num(torch.softmax(lw, -1), nan=0.0)
        cdf = torch.cumsum(w, -1)
        cdf = cdf / cdf[:, -1:].clamp_min(1e-300)
        pos = (rand(k, 1) + torch.arange(P, dtype=self.dtype, device=self.device)) / P
        pick = torch.searchsorted(cdf, pos).clamp_max(theta.shape[1] - 1)
        pick = torch.gather(pick, 1, torch.argsort(rand(k, P), -1))
        self.theta[idx] = torch.gather(theta, 1, pick[..., None].expand(k, P, 4))
        self.ll_done[idx] = torch.gather(done, 1, pick)
        self.ll_pend[idx] = torch.gather(pend, 1, pick)
        self.lw[idx] = 0.0
        self.owed[idx] = self.owed[idx] + P * int(self.cfg["mh_steps"])
        self.moves[idx] += 1

    def replace(self, idx, theta, lw, done, pend, generator):
        """The particles of arms idx become P of the weighted draws theta (k, M, 4) (log weights
        lw (k, M) against this posterior, their history log-likelihoods done and pend), by
        systematic resampling from ``generator``; the moves a resampling owes follow."""
        rand = lambda *shape: torch.rand(shape, generator=generator, dtype=self.dtype, device=self.device)  # noqa
        self._resample(idx, (theta, lw, done, pend), rand)

    def _pay(self, idx):
        """MH moves owed by arms idx, at most ``mh_budget`` particle x entry evaluations each.

        A move is one random-walk Metropolis-Hastings step of one particle whose target is the
        posterior the weighted cloud stands for now (prior x the whole history, the pending
        reading at its exponent); the weights stay. Applying a kernel that leaves the target
        invariant to weighted particles keeps their weighted average of any function consistent
        (the function's expectation under the kernel has the same target average), so moves may
        come at any cycle, a run of (randomly ordered) particles at a time. Arms are taken in
        groups of similar history length, so a long history does not pad a short one.
        """
        idx = idx[self.owed[idx] > 0]
        if idx.numel() == 0:
            return
        h = self.h_len[idx].clamp_min(1)
        group = torch.floor(torch.log2(h.to(self.dtype))).long()
        budget = int(self.cfg["mh_budget"])
        for g in torch.unique(group).tolist():
            sel = idx[group == g]
            hmax = int(self.h_len[sel].max().clamp_min(1))
            per = max(int(self.cfg["mh_min_chunk"]), budget // hmax)
            spent = 0
            while sel.numel():
                chunk = int(min(self.P, per, int(self.owed[sel].max())))
                if spent and spent + chunk * hmax > budget:
                    break
                self._mh_chunk(sel, chunk)
                spent += chunk * hmax
                sel = sel[self.owed[sel] > 0]

    def _mh_chunk(self, idx, chunk):
        """One MH step for ``chunk`` particles of each arm idx, from its cursor on."""
        k, P = idx.shape[0], self.P
        cols = (self.cursor[idx][:, None] + torch.arange(chunk, device=self.device)) % P   # (k, c)
        self.cursor[idx] = (self.cursor[idx] + chunk) % P
        self.owed[idx] = (self.owed[idx] - chunk).clamp_min(0)
        theta_all = self.theta[idx]
        w = torch.softmax(self.lw[idx], -1)
        mean = (w[..., None] * theta_all).sum(1, keepdim=True)
        dev = theta_all - mean
        cov = torch.matmul((w[..., None] * dev).transpose(1, 2), dev)
        floor = torch.tensor([1e-4, 1e-4, 1e-4, 1e-6], dtype=self.dtype, device=self.device)
        chol = torch.linalg.cholesky(cov + torch.diag_embed(floor.expand(k, 4)))
        theta = torch.gather(theta_all, 1, cols[..., None].expand(k, chunk, 4))
        done = torch.gather(self.ll_done[idx], 1, cols)
        pend = torch.gather(self.ll_pend[idx], 1, cols)
        beta = self.beta[idx][:, None]
        target = self.log_prior(theta, idx) + done + beta * pend
        scale = self.scale[idx][:, None]
        pick = self._rand(k, chunk)
        s = torch.where(pick < 0.5, 0.2 * scale, scale)
        prop = theta + s[..., None] * torch.matmul(self._randn(k, chunk, 4), chol.transpose(1, 2))
        # a third of the moves keep the rate at the latest pose: the activity follows the
        # position along the ridge where s A(p) is what the readings fixed (a symmetric
        # proposal: the shift is antisymmetric in (p, p'))
        ref = (self.h_len[idx] - 1).clamp_min(0)
        ref_tip, ref_axis = self.h_tip[idx, ref][:, None], self.h_axis[idx, ref][:, None]
        shift = torch.log(self.unit(theta[..., :3], ref_tip, ref_axis).clamp_min(1e-300)) \
            - torch.log(self.unit(prop[..., :3], ref_tip, ref_axis).clamp_min(1e-300))
        along = (pick > 2.0 / 3.0) & torch.isfinite(shift)
        prop[..., 3] = torch.where(along, prop[..., 3] + shift, prop[..., 3])
        log_q = torch.zeros_like(target)
        bf = float(self.cfg["birth_fraction"])
        if bf > 0.0 and bool((self.hot_n[idx] > 0).any()):
            birth = (self._rand(k, chunk) < bf) & (self.hot_n[idx] > 0)[:, None]
            if bool(birth.any()):
                p_new = self._birth_draw(idx, chunk)
                prop[..., :3] = torch.where(birth[..., None], p_new, prop[..., :3])
                prop[..., 3] = torch.where(birth, theta[..., 3], prop[..., 3])
                # an independence proposal in the position (activity kept): the ratio of its
                # densities enters the acceptance
                log_q = torch.where(birth, self._birth_logq(idx, theta[..., :3]) - self._birth_logq(idx, prop[..., :3]),
                                    log_q)
        lp_new = self.log_prior(prop, idx)
        ok = torch.isfinite(lp_new)
        d_new, p_new = self.history_loglik(prop, idx)
        t_new = torch.where(ok, lp_new + d_new + beta * p_new, torch.full_like(lp_new, -math.inf))
        accept = torch.log(self._rand(k, chunk).clamp_min(1e-300)) < (t_new - target + log_q)
        rows = idx[:, None].expand(k, chunk)
        self.theta[rows, cols] = torch.where(accept[..., None], prop, theta)
        self.ll_done[rows, cols] = torch.where(accept, d_new, done)
        self.ll_pend[rows, cols] = torch.where(accept, p_new, pend)
        rate = accept.to(self.dtype).mean(-1)
        # keep the acceptance near a quarter (scale up when higher, down when lower)
        self.scale[idx] = (self.scale[idx] * torch.exp(rate - 0.25)).clamp(0.02, 3.0)
        self.accept_rate[idx] = 0.9 * self.accept_rate[idx] + 0.1 * rate

    def _hot(self, idx):
        """The bright readings' tips (k, K, 3), axes and validity (k, K) of arms idx."""
        kb = self.hot_tip.shape[1]
        valid = torch.arange(kb, device=self.device)[None] < self.hot_n[idx][:, None].clamp_max(kb)
        return self.hot_tip[idx], self.hot_axis[idx], valid

    def _birth_draw(self, idx, m):
        """m positions (k, m, 3) per arm from the defensive mixture: the prior's Gaussian, or a
        uniform distance in birth_range_mm and a uniform direction within birth_cone_deg of the
        axis of one of the arm's recent bright readings."""
        k = idx.shape[0]
        tips, axes, valid = self._hot(idx)
        count = valid.sum(-1).clamp_min(1)
        e = torch.minimum((self._rand(k, m) * count[:, None]).long(), (count - 1)[:, None])
        tip = torch.gather(tips, 1, e[..., None].expand(k, m, 3))
        ax = torch.gather(axes, 1, e[..., None].expand(k, m, 3))
        lo, hi = self.cfg["birth_range_mm"]
        d = lo + (hi - lo) * self._rand(k, m)
        cos_g = math.cos(math.radians(self.cfg["birth_cone_deg"]))
        c = cos_g + (1.0 - cos_g) * self._rand(k, m)
        sn = (1.0 - c * c).clamp_min(0.0).sqrt()
        phi = 2.0 * math.pi * self._rand(k, m)
        helper = torch.where(ax[..., :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0], dtype=self.dtype, device=self.device),
                             torch.tensor([0.0, 1.0, 0.0], dtype=self.dtype, device=self.device))
        e1 = torch.cross(ax, helper, dim=-1)
        e1 = e1 / e1.norm(dim=-1, keepdim=True)
        e2 = torch.cross(ax, e1, dim=-1)
        cone = tip + d[..., None] * (c[..., None] * ax + sn[..., None] * (torch.cos(phi)[..., None] * e1
                                                                          + torch.sin(phi)[..., None] * e2))
        gauss = self.prior_position_draws(idx, m)
        defensive = self._rand(k, m) < self.cfg["birth_defensive"]
        return torch.where(defensive[..., None], gauss, cone)

    def _birth_logq(self, idx, p):
        """log density (k, m) of ``_birth_draw`` at positions p (k, m, 3) mm."""
        tips, axes, valid = self._hot(idx)
        lo, hi = self.cfg["birth_range_mm"]
        cos_g = math.cos(math.radians(self.cfg["birth_cone_deg"]))
        omega = 2.0 * math.pi * (1.0 - cos_g)
        v = p[:, :, None] - tips[:, None]                        # (k, m, K, 3)
        d = v.norm(dim=-1)
        cosang = (v * axes[:, None]).sum(-1) / d.clamp_min(1e-12)
        inside = (d >= lo) & (d <= hi) & (cosang >= cos_g) & valid[:, None]
        dens = torch.where(inside, 1.0 / ((hi - lo) * omega * d.clamp_min(1e-12) ** 2), torch.zeros_like(d))
        cone = dens.sum(-1) / valid.sum(-1).clamp_min(1)[:, None].to(self.dtype)
        if self.scales.numel() == 1:  # as in log_prior: one Gaussian's own arithmetic
            sig = self.prior_sigma[idx][:, None]
            gauss = torch.exp(-0.5 * ((p - self.prior_mean[idx][:, None]) ** 2).sum(-1) / (sig * sig)) \
                / ((2.0 * math.pi) ** 1.5 * sig ** 3)
        else:
            gauss = torch.exp(self._gauss_log_density(p, idx))
        f = self.cfg["birth_defensive"]
        return torch.log(f * gauss + (1.0 - f) * cone)

    # -- what the planner, the stop rule and the node read -----------------------------------------

    def weights(self, idx=None):
        """Normalised particle weights (N, P) (or of arms idx)."""
        lw = self.lw if idx is None else self.lw[idx]
        return torch.softmax(lw, -1)

    def mean_cov(self, idx=None):
        """Posterior mean (k, 3) in m and position covariance (k, 3, 3) in mm^2."""
        th = self.theta if idx is None else self.theta[idx]
        w = self.weights(idx)
        p = th[..., :3]
        mean = (w[..., None] * p).sum(1)
        dev = p - mean[:, None]
        cov = torch.matmul((w[..., None] * dev).transpose(1, 2), dev)
        return mean * 1e-3, cov

    def radius(self, fraction=0.95, idx=None):
        """Radius (mm) of the ball about the posterior mean holding ``fraction`` of the mass (k,)."""
        th = self.theta if idx is None else self.theta[idx]
        w = self.weights(idx)
        mean = (w[..., None] * th[..., :3]).sum(1)
        r = (th[..., :3] - mean[:, None]).norm(dim=-1)
        order = torch.argsort(r, -1)
        rs = torch.gather(r, 1, order)
        cw = torch.cumsum(torch.gather(w, 1, order), -1)
        k = torch.searchsorted(cw, torch.full((rs.shape[0], 1), fraction, dtype=self.dtype, device=self.device))
        return torch.gather(rs, 1, k.clamp_max(self.P - 1)).squeeze(-1)

    def mass_within(self, point_m, radius_mm, idx=None):
        """Posterior mass (k,) within ``radius_mm`` of ``point_m`` (k, 3)."""
        th = self.theta if idx is None else self.theta[idx]
        w = self.weights(idx)
        pt = 1e3 * torch.as_tensor(point_m, dtype=self.dtype, device=self.device)
        inside = ((th[..., :3] - pt[:, None]).norm(dim=-1) <= radius_mm).to(self.dtype)
        return (w * inside).sum(-1)

    def activity(self, idx=None):
        """Posterior mean (k,) and 5-95 % range (k, 2) of the activity scale."""
        th = self.theta if idx is None else self.theta[idx]
        w = self.weights(idx)
        s = torch.exp(th[..., 3])
        mean = (w * s).sum(-1)
        order = torch.argsort(s, -1)
        ss = torch.gather(s, 1, order)
        cw = torch.cumsum(torch.gather(w, 1, order), -1)
        q = torch.tensor([0.05, 0.95], dtype=self.dtype, device=self.device).expand(ss.shape[0], 2).contiguous()
        k = torch.searchsorted(cw, q).clamp_max(self.P - 1)
        return mean, torch.gather(ss, 1, k)

    def sample(self, m, idx=None):
        """m equally weighted draws (k, m, 4) (position mm, log activity) by systematic resampling."""
        th = self.theta if idx is None else self.theta[idx]
        w = self.weights(idx)
        k = th.shape[0]
        cdf = torch.cumsum(w, -1)
        cdf = cdf / cdf[:, -1:]
        pos = (self._rand(k, 1) + torch.arange(m, dtype=self.dtype, device=self.device)) / m
        pick = torch.searchsorted(cdf, pos).clamp_max(self.P - 1)
        return torch.gather(th, 1, pick[..., None].expand(k, m, 4))

    def prior_mass_within(self, point_m, radius_mm, idx=None):
        """An upper bound (k,) on the prior's mass within ``radius_mm`` of ``point_m`` (k, 3): the
        ball's volume times the untruncated Gaussian's largest density in it (a mixture's: the
        mean of its components'), over a lower bound on the truncations' share of the prior
        (``_kept_share``, at reset)."""
        sl = self._rows if idx is None else idx
        pt = 1e3 * torch.as_tensor(point_m, dtype=self.dtype, device=self.device)
        mean, sig = self.prior_mean[sl], self._sigmas(sl)
        closest = ((pt - mean).norm(dim=-1) - radius_mm).clamp_min(0.0)[:, None]
        dens = (torch.exp(-0.5 * (closest / sig) ** 2) / ((2.0 * math.pi) ** 1.5 * sig ** 3)).mean(-1)
        vol = 4.0 / 3.0 * math.pi * radius_mm ** 3
        return (vol * dens / self.kept[sl].clamp_min(1e-12)).clamp_max(1.0)
