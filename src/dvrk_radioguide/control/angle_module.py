"""The Angle Prediction Module: where is the source, given the probe poses and readings so far?

It fits the Corrected Solid Angle Model (``probe_model.expected_cps``, the one implementation) to
a history of probe tips, axes and raw readings: the unknowns are the source position (x, y, z)
and the activity scale s; the background is the probe config's (b C2). The fit is a batched
Levenberg-Marquardt in torch with a fixed number of iterations and no Python loop over the batch:

- residuals e = cps - (s A(p) + b C2), with A the model's rate for unit activity and no
  background; the Jacobian in s is A, in p the chain rule through the detection geometry with
  forward differences of the model in d and alpha (see ``_linearise``);
- weights 1 / (noise.variance(max(prediction, background)) + sigma_floor^2), re-evaluated at each
  accepted iterate (iteratively reweighted, so Poisson readings are weighted by their expected
  variance, not by the noisy reading); both sides of every accept test use the same weights;
- an optional Gaussian prior on s around the believed activity (relative sigma), because from a
  tip that has not moved much, distance and activity are nearly interchangeable;
- several starts per arm (e.g. the Phase I guess tip + d_est * peak axis, and the previous
  estimate): the one with the lowest cost is iterated.
Outputs per arm (``AngleEstimate``): source position (N, 3) m, activity (N,), position
covariance (N, 3, 3) mm^2 (inflated by the reduced chi^2 when that exceeds 1), a scalar
uncertainty sigma_mm = sqrt(trace), the angle between the current probe axis and the direction
tip -> estimate (rad), the estimated distance (mm), the reduced chi^2, the number of samples used
and a fit-quality flag ``ok``. Samples that are not finite are left out (``ProbeHistory`` stores
them as invalid); an arm with too few samples keeps its start, gets sigma_mm = inf and ok False.
Positions are metres at the interface; the fit works in millimetres internally (conditioning).
"""
from collections import namedtuple

import torch

from ..array_backend import array_ops
from ..config import Field
from ..probe.probe_model import angle_factor, detection_geometry, expected_cps, geometric_term

#: Directions of the restarts (then normalised): a tetrahedron, its mirror (together the cube's
#: corners), then the 6 axis directions.
RESTART_DIRECTIONS = torch.tensor([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1],
                                   [-1, -1, -1], [-1, 1, 1], [1, -1, 1], [1, 1, -1],
                                   [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                                  dtype=torch.float64)
RESTART_DIRECTIONS = RESTART_DIRECTIONS / RESTART_DIRECTIONS.norm(dim=-1, keepdim=True)

#: Forward-difference step in the detection angle (rad) for d A / d alpha.
FD_STEP_RAD = 1e-6

AngleEstimate = namedtuple("AngleEstimate",
                           "source activity cov_mm2 sigma_mm angle_rad distance_mm chi2 n_used ok")

ANGLE_MODULE_SCHEMA = {
    "iterations": Field(int, 15, "Levenberg-Marquardt iterations (fixed)", low=1, high=500),
    "lambda0": Field(float, 1e-2, "initial LM damping (relative to the diagonal)", low=1e-12, high=1e6),
    "max_step_mm": Field(float, 20.0, "largest position change per iteration (mm)", low=0.01, high=1000.0),
    "fd_step_mm": Field(float, 1e-4, "finite-difference step for the position Jacobian (mm)", low=1e-8, high=1.0),
    "sigma_floor_cps": Field(float, 0.05, "added to every reading's sd (cps); the only weight for noise 'none'",
                             low=1e-6, high=100.0),
    "activity_prior_rel_sigma": Field(float, 1.0, "prior sd of s relative to the believed activity (0: none)",
                                      low=0.0, high=100.0),
    "activity_min": Field(float, 1e-3, "lower bound on s, relative to the believed activity", low=1e-9, high=1.0),
    "activity_max": Field(float, 1e3, "upper bound on s, relative to the believed activity", low=1.0, high=1e9),
    "restarts": Field(int, 4, "extra LM starts around the chosen start (0-14), iterated in parallel", low=0, high=14),
    "restart_radius_mm": Field(float, 5.0, "distance of the extra starts from the chosen start (mm)", low=0.0, high=100.0),
    "min_samples": Field(int, 8, "fewer usable samples: no fit (ok False)", low=5, high=100000),
    "chi2_max": Field(float, 4.0, "reduced chi^2 above this: ok False (model does not explain the data)",
                      low=0.0, high=1e9),
    "init_distance_min_mm": Field(float, 5.0, "start distance tip -> guess, lower clip (mm)", low=0.0, high=1000.0),
    "init_distance_max_mm": Field(float, 120.0, "start distance tip -> guess, upper clip (mm)", low=0.1, high=1000.0),
}


class AngleModuleError(ValueError):
    """Inputs the angle module cannot fit (shapes, non-finite starts or poses)."""


def _finite(name, value):
    if not bool(torch.isfinite(value).all()):
        raise AngleModuleError("%s must be finite (found NaN or inf)" % name)


class AngleModule:
    """Batched fit of the source position and activity to probe histories.

    ``probe_params`` are the believed model parameters (``ProbeParams``); ``noise`` the
    ``NoiseModel`` whose variance weights the readings; ``config`` the ``angle_module`` section.
    """

    def __init__(self, probe_params, noise, config, dtype=torch.float64, device="cpu"):
        self.params = probe_params
        self.noise = noise
        self.cfg = dict(config)
        if self.cfg["init_distance_max_mm"] < self.cfg["init_distance_min_mm"]:
            raise AngleModuleError("angle_module.init_distance_max_mm must be >= init_distance_min_mm")
        self.dtype, self.device = dtype, torch.device(device)
        self.unit = probe_params.replace(activity_scale=1.0, background_scale=0.0)
        self.background = probe_params.background_cps
        self.s0 = max(probe_params.activity_scale, 1e-12)

    # -- helpers ------------------------------------------------------------------------------

    def initial_guess(self, tip, axis, distance_mm):
        """tip + clip(distance) * unit axis (N, 3) m: the start Phase I gives (peak axis, d_est)."""
        tip = torch.as_tensor(tip, dtype=self.dtype, device=self.device)
        axis = torch.as_tensor(axis, dtype=self.dtype, device=self.device)
        d = torch.as_tensor(distance_mm, dtype=self.dtype, device=self.device)
        d = torch.nan_to_num(d, nan=self.cfg["init_distance_max_mm"], posinf=self.cfg["init_distance_max_mm"])
        d = d.clamp(self.cfg["init_distance_min_mm"], self.cfg["init_distance_max_mm"])
        unit = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return tip + 1e-3 * d.unsqueeze(-1) * unit

    def _weights(self, rate):
        var = self.noise.variance(rate.clamp_min(self.background))
        return 1.0 / (var + self.cfg["sigma_floor_cps"] ** 2)

    def _unit_rate(self, geometric, angular):
        """``expected_cps_dist_angle`` for unit activity and no background from its two factors
        (``geometric_term`` and ``angle_factor``), with that function's operations in its order,
        so the result is the same to the bit; each factor is then evaluated once for the three
        rates of a linearisation (test_fast_paths holds the two equal)."""
        unit = self.unit
        return unit.activity_scale * unit.c1 * geometric * angular + unit.background_scale * unit.c2

    def _linearise(self, p_mm, s, tips, axes, unit_axes, tips_mm=None):
        """Unit-activity rates A (M, H) at sources ``p_mm`` (M, 3) and d pred / d (p, s) (M, H, 4).

        The model is the probe model's (A(d, alpha) = ``expected_cps_dist_angle``, geometry by
        ``detection_geometry``); its derivatives in d and alpha are forward differences of that
        one implementation, chained with the exact gradients of d = |v| and of the angle alpha
        between the axis u and v = source - tip: grad d = v/d, grad alpha = (cos(alpha) v/d - u) /
        (d sin(alpha)) (0 where sin(alpha) vanishes: f is flat inside the cone there).
        ``tips_mm``: ``tips * 1e3`` when the caller has it already (a fit's iterations share it).
        """
        source_m = (p_mm * 1e-3).unsqueeze(1)
        d, alpha = detection_geometry(tips, axes, source_m, validate=False)
        hd, ha = self.cfg["fd_step_mm"], FD_STEP_RAD
        # A(d, alpha), A(d + hd, alpha), A(d, alpha + ha): the geometric factor at d and the
        # angle factor at alpha serve two rates each
        ops = array_ops(d)
        g0, f0 = geometric_term(d, self.unit, ops), angle_factor(alpha, self.unit, ops)
        a0 = self._unit_rate(g0, f0)
        a_d = (self._unit_rate(geometric_term(d + hd, self.unit, ops), f0) - a0) / hd
        a_a = (self._unit_rate(g0, angle_factor(alpha + ha, self.unit, ops)) - a0) / ha
        v = p_mm.unsqueeze(1) - (tips * 1e3 if tips_mm is None else tips_mm)
        vhat = v / d.clamp_min(1e-12).unsqueeze(-1)
        cos_a = torch.cos(alpha).unsqueeze(-1)
        sin_a = torch.sin(alpha)
        safe = sin_a > 1e-9
        grad_a = (cos_a * vhat - unit_axes) / (d * sin_a).clamp_min(1e-300).unsqueeze(-1)
        grad_a = torch.where(safe.unsqueeze(-1), grad_a, torch.zeros_like(grad_a))
        jac_p = s[:, None, None] * (a_d.unsqueeze(-1) * vhat + a_a.unsqueeze(-1) * grad_a)
        return a0, torch.cat([jac_p, a0.unsqueeze(-1)], -1)

    def unit_rates(self, tips, axes, sources):
        """Model rates for unit activity, no background: tips/axes (N, H, 3), sources (N, K, 3)
        -> (N, K, H)."""
        return expected_cps(tips.unsqueeze(1), axes.unsqueeze(1), sources.unsqueeze(2), self.unit, validate=False)

    # -- the fit ------------------------------------------------------------------------------

    def fit(self, tips, axes, cps, valid, starts, tip, axis, init_activity=None):
        """Fit every arm's history; returns an ``AngleEstimate``.

        tips, axes (N, H, 3), cps (N, H), valid (N, H) bool: the history (invalid or non-finite
        samples are ignored). starts (N, 3) or (N, K, 3) m: start positions (K starts per arm).
        tip, axis (N, 3): the current probe pose, for the angle and distance outputs.
        init_activity: (N,) or None (the believed activity).
        """
        cfg = self.cfg
        dt, dev = self.dtype, self.device
        tips = torch.as_tensor(tips, dtype=dt, device=dev)
        axes = torch.as_tensor(axes, dtype=dt, device=dev)
        cps = torch.as_tensor(cps, dtype=dt, device=dev)
        valid = torch.as_tensor(valid, device=dev) != 0
        starts = torch.as_tensor(starts, dtype=dt, device=dev)
        tip = torch.as_tensor(tip, dtype=dt, device=dev)
        axis = torch.as_tensor(axis, dtype=dt, device=dev)
        if tips.dim() != 3 or tips.shape[-1] != 3:
            raise AngleModuleError("tips must have shape (N, H, 3), got %s" % (tuple(tips.shape),))
        n, hist = tips.shape[0], tips.shape[1]
        for name, value, shape in (("axes", axes, (n, hist, 3)), ("cps", cps, (n, hist)),
                                   ("valid", valid, (n, hist)), ("tip", tip, (n, 3)), ("axis", axis, (n, 3))):
            if tuple(value.shape) != shape:
                raise AngleModuleError("%s must have shape %s, got %s" % (name, shape, tuple(value.shape)))
        if starts.dim() == 2:
            starts = starts.unsqueeze(1)
        if starts.dim() != 3 or starts.shape[0] != n or starts.shape[2] != 3:
            raise AngleModuleError("starts must have shape (N, 3) or (N, K, 3), got %s" % (tuple(starts.shape),))
        _finite("starts", starts)
        _finite("tip", tip)
        _finite("axis", axis)
        if bool((axis.norm(dim=-1) <= 0).any()):
            raise AngleModuleError("axis has zero length")
        if init_activity is None:
            s_init = torch.full((n,), self.s0, dtype=dt, device=dev)
        else:
            s_init = torch.as_tensor(init_activity, dtype=dt, device=dev).expand(n).clone()
            _finite("init_activity", s_init)
        k = starts.shape[1]
        # Clean the history: anything non-finite is an unused zero sample.
        good = valid & torch.isfinite(cps) & torch.isfinite(tips).all(-1) & torch.isfinite(axes).all(-1) \
            & (axes.norm(dim=-1) > 0)
        z = torch.zeros((), dtype=dt, device=dev)
        cps = torch.where(good, cps, z)
        tips = torch.where(good.unsqueeze(-1), tips, z)
        axes = torch.where(good.unsqueeze(-1), axes, torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev))
        unit_axes = axes / axes.norm(dim=-1, keepdim=True)
        mask = good.to(dt)
        n_used = good.sum(-1)
        s = s_init.clamp(cfg["activity_min"] * self.s0, cfg["activity_max"] * self.s0)
        prior_w = 0.0 if cfg["activity_prior_rel_sigma"] <= 0 else 1.0 / (cfg["activity_prior_rel_sigma"] * self.s0) ** 2

        def linearise(p_, s_):
            a0, jac_ = self._linearise(p_, s_, tips, axes, unit_axes, tips_mm)
            pred_ = s_.unsqueeze(-1) * a0 + self.background
            return pred_, (cps - pred_) * mask, jac_ * mask.unsqueeze(-1)

        def cost(err_, s_, w_):
            return (w_ * err_ * err_).sum(-1) + prior_w * (s_ - self.s0) ** 2

        # Of the K starts, keep the one with the lowest cost (one model evaluation per start).
        p = starts[:, 0] * 1e3
        if k > 1:
            rates = self.unit_rates(tips, axes, starts)  # (N, K, H)
            pred_k = s[:, None, None] * rates + self.background
            err_k = (cps.unsqueeze(1) - pred_k) * mask.unsqueeze(1)
            cost_k = (self._weights(pred_k) * err_k * err_k).sum(-1)
            cost_k = torch.where(torch.isfinite(cost_k), cost_k, torch.full_like(cost_k, float("inf")))
            p = starts[torch.arange(n, device=dev), cost_k.argmin(-1)] * 1e3
        p_start = p.clone()
        # Restarts: the start and copies moved by restart_radius_mm along fixed directions, all
        # iterated at once (M = N R fits); the lowest final cost wins. They get the fit out of the
        # shallow local minima that the cone's kink in f(alpha) leaves.
        r = cfg["restarts"]
        if r > 0:
            dirs = RESTART_DIRECTIONS[:r].to(dtype=dt, device=dev) * cfg["restart_radius_mm"]
            p = torch.cat([p.unsqueeze(1), p.unsqueeze(1) + dirs], 1).reshape(n * (r + 1), 3)
            rep = lambda x: x.repeat_interleave(r + 1, dim=0)  # noqa: E731
            tips, axes, unit_axes, cps, mask = rep(tips), rep(axes), rep(unit_axes), rep(cps), rep(mask)
            s = rep(s)
        tips_mm = tips * 1e3
        lam = torch.full((p.shape[0],), cfg["lambda0"], dtype=dt, device=dev)
        pred, err, jac = linearise(p, s)
        w = self._weights(pred)
        cur = cost(err, s, w)
        for _ in range(cfg["iterations"]):
            jw = jac * w.unsqueeze(-1)
            hess = torch.matmul(jw.transpose(1, 2), jac)
            grad = torch.matmul(jw.transpose(1, 2), err.unsqueeze(-1)).squeeze(-1)
            hess[:, 3, 3] += prior_w
            grad[:, 3] -= prior_w * (s - self.s0)
            diag = torch.diagonal(hess, dim1=1, dim2=2)
            damp = lam.unsqueeze(-1) * diag + 1e-12 * (1.0 + diag)
            step = torch.linalg.solve(hess + torch.diag_embed(damp), grad.unsqueeze(-1)).squeeze(-1)
            dpos = step[:, :3]
            scale = (cfg["max_step_mm"] / dpos.norm(dim=-1).clamp_min(1e-300)).clamp_max(1.0)
            p_new = p + dpos * scale.unsqueeze(-1)
            s_new = (s + step[:, 3]).clamp(cfg["activity_min"] * self.s0, cfg["activity_max"] * self.s0)
            pred_n, err_n, jac_n = linearise(p_new, s_new)
            better = cost(err_n, s_new, w) < cur
            b1, b2 = better.unsqueeze(-1), better[:, None, None]
            p = torch.where(b1, p_new, p)
            s = torch.where(better, s_new, s)
            pred = torch.where(b1, pred_n, pred)
            err = torch.where(b1, err_n, err)
            jac = torch.where(b2, jac_n, jac)
            lam = torch.where(better, lam / 3.0, lam * 3.0).clamp(1e-9, 1e9)
            w = self._weights(pred)
            cur = cost(err, s, w)
        if r > 0:
            cur = torch.where(torch.isfinite(cur), cur, torch.full_like(cur, float("inf")))
            best = cur.reshape(n, r + 1).argmin(-1) + torch.arange(n, device=dev) * (r + 1)
            p, s, jac, w, cur = p[best], s[best], jac[best], w[best], cur[best]
        jw = jac * w.unsqueeze(-1)
        info = torch.matmul(jw.transpose(1, 2), jac)
        info[:, 3, 3] += prior_w
        info = info + torch.diag_embed(1e-12 * (1.0 + torch.diagonal(info, dim1=1, dim2=2)))
        cov = torch.linalg.inv(info)[:, :3, :3]
        dof = (n_used - 4).clamp_min(1).to(dt)
        chi2 = (cur - prior_w * (s - self.s0) ** 2) / dof
        cov = cov * chi2.clamp_min(1.0)[:, None, None]
        sigma = torch.sqrt(torch.diagonal(cov, dim1=1, dim2=2).sum(-1).clamp_min(0.0))
        enough = n_used >= cfg["min_samples"]
        source = p * 1e-3
        finite = torch.isfinite(source).all(-1) & torch.isfinite(sigma) & torch.isfinite(s)
        inf = torch.full_like(sigma, float("inf"))
        fallback = p_start * 1e-3
        source = torch.where((enough & finite).unsqueeze(-1), source, fallback)
        sigma = torch.where(enough & finite, sigma, inf)
        chi2 = torch.where(enough & finite, chi2, inf)
        s = torch.where(enough & finite, s, s_init)
        cov = torch.where((enough & finite)[:, None, None], cov, torch.full_like(cov, float("inf")))
        ok = enough & finite & (chi2 <= cfg["chi2_max"])
        distance, angle = detection_geometry(tip, axis, source, validate=False)
        return AngleEstimate(source, s, cov, sigma, angle, distance, chi2, n_used, ok)

    def fit_history(self, history, starts, tip, axis, index=None, init_activity=None):
        """``fit`` on a ``ProbeHistory`` (all arms, or the arms ``index``)."""
        if index is None:
            tips, axes, cps, valid = history.tip, history.axis, history.cps, history.valid
        else:
            tips, axes, cps, valid = history.select(index)
        return self.fit(tips, axes, cps, valid, starts, tip, axis, init_activity)
