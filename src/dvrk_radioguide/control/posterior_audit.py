"""A second opinion on the stop: importance sampling about the tip, checked against the particles.

The stop rule trusts the particle cloud's mass near the tip. A cloud can be wrong in a way its
own moves do not mend: near the source a 0-2 count reading drops every particle in front of the
face, the survivors crowd into the one patch that still fits, and a source a few millimetres
aside, stronger and seen at 50-80 deg off the axis, has no particle left and no MH move (local
steps, births that keep the activity and look within 40 deg of a bright reading's axis) that
reaches it within the second the stop takes. Such a cloud declared 5-8 mm from the source.

Before a declaration, fresh draws from a defensive mixture are weighted by the exact posterior
(the prior times the likelihood of the whole history, as the particles are):

- half about the particles (a Gaussian kernel at each, the cloud's covariance times
  ``KERNEL_SCALE`` squared), which covers what the cloud holds;
- half about the tip: a direction uniform on the sphere, a distance uniform in
  [``MIN_DISTANCE_MM``, reach], and a log activity that, half the time, makes the draw's rate at
  the latest pose what was read there (with a spread), else uniform over the prior's range.

Weighted by the posterior over the mixture's density (a deterministic mixture: both halves' density
in every weight), the draws estimate the mass within the stop radius without relying on the
particles having found every mode near the tip. The controller declares only when this estimate
also clears the stop probability; otherwise the draws, resampled, become the cloud, so the next
plan starts from what the readings say.
"""
import math

import torch

#: the kernel's covariance is the cloud's times this squared (wider than a density estimate's
#: bandwidth, about 0.2 for 512 particles in 4 dimensions, so the kernels fill the cloud's gaps)
KERNEL_SCALE = 0.4
#: closest distance (mm) of the draws about the tip
MIN_DISTANCE_MM = 0.5
#: sd (in log activity) of the rate-matched activity
MATCH_SD = 0.5
#: floor on the observed net rate for the rate match (cps): a dark reading still proposes something
MIN_NET_CPS = 0.05


def _observed_rate(post, idx):
    """The rate read at the latest history entry of arms idx (k,) cps, less the background."""
    last = (post.h_len[idx] - 1).clamp_min(0)
    st = post.h_stats[idx, last]
    if post.lik.poisson:
        rate = st[:, 0] / st[:, 1].clamp_min(1e-12)
    else:
        rate = st[:, 1] / (st[:, 0] + st[:, 3]).clamp_min(1.0)
    return (rate - post.background).clamp_min(MIN_NET_CPS), last


def _kernel(post, idx):
    """Cholesky factors (k, 4, 4) of the kernel covariance and the particles' weights (k, P)."""
    w = post.weights(idx)
    th = post.theta[idx]
    mean = (w[..., None] * th).sum(1, keepdim=True)
    dev = th - mean
    cov = torch.matmul((w[..., None] * dev).transpose(1, 2), dev)
    floor = torch.tensor([1e-2, 1e-2, 1e-2, 1e-4], dtype=post.dtype, device=post.device)
    cov = KERNEL_SCALE ** 2 * cov + torch.diag_embed(floor.expand(idx.shape[0], 4))
    return torch.linalg.cholesky(cov), w


def _kernel_logq(theta, centres, w, chol):
    """log density (k, M) at theta (k, M, 4) of the weighted Gaussian kernels at centres (k, P, 4)."""
    solve = lambda x: torch.linalg.solve_triangular(chol, x.transpose(1, 2), upper=False).transpose(1, 2)  # noqa
    z_t, z_c = solve(theta), solve(centres)
    d2 = torch.cdist(z_t, z_c) ** 2                                           # (k, M, P)
    logdet = torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(-1)          # (k,)
    norm = -2.0 * math.log(2.0 * math.pi) - logdet
    return torch.logsumexp(torch.log(w.clamp_min(1e-300))[:, None] - 0.5 * d2, -1) + norm[:, None]


def _local_logq(post, idx, theta, tip, reach, net, ref_tip, ref_axis):
    """log density (k, M) at theta of the draws about the tip (see the module docstring)."""
    v = theta[..., :3] - tip[:, None]
    d = v.norm(dim=-1)
    span = reach - MIN_DISTANCE_MM
    inside = (d >= MIN_DISTANCE_MM) & (d <= reach)
    log_pos = torch.where(inside, -torch.log(4.0 * math.pi * span * d.clamp_min(1e-12) ** 2),
                          torch.full_like(d, -math.inf))
    unit = post.unit(theta[..., :3], ref_tip[:, None], ref_axis[:, None])
    matched = unit > 1e-12
    centre = torch.log(net[:, None] / unit.clamp_min(1e-300))
    log_n = -0.5 * ((theta[..., 3] - centre) / MATCH_SD) ** 2 - math.log(MATCH_SD * math.sqrt(2.0 * math.pi))
    log_u = -math.log(post.u_hi - post.u_lo)
    in_range = (theta[..., 3] >= post.u_lo) & (theta[..., 3] <= post.u_hi)
    log_u = torch.where(in_range, torch.full_like(d, log_u), torch.full_like(d, -math.inf))
    both = torch.logaddexp(math.log(0.5) + torch.where(matched, log_n, torch.full_like(d, -math.inf)),
                           math.log(0.5) + log_u)
    log_act = torch.where(matched, both, log_u)
    return log_pos + log_act


def audit(post, idx, tip_m, stop_radius_mm, draws, reach_mm, generator):
    """Importance sampling of the posterior of arms idx about their tips (k, 3) m.

    Returns (mass within ``stop_radius_mm`` of the tip (k,), the draws' effective sample size
    (k,), and the draws (k, M, 4) with their log weights (k, M), history log-likelihoods (done,
    pending) for ``BayesPosterior.replace``). ``generator`` is the audit's own, so a check that
    passes leaves the filter's random stream (and so every other arm's run) as it was."""
    k, m = idx.shape[0], int(draws)
    opts = dict(generator=generator, dtype=post.dtype, device=post.device)
    tip = 1e3 * torch.as_tensor(tip_m, dtype=post.dtype, device=post.device).reshape(k, 3)
    chol, w = _kernel(post, idx)
    centres = post.theta[idx]
    half = m // 2
    # about the particles
    cdf = torch.cumsum(w, -1)
    pick = torch.searchsorted(cdf / cdf[:, -1:], torch.rand(k, half, **opts)).clamp_max(post.P - 1)
    base = torch.gather(centres, 1, pick[..., None].expand(k, half, 4))
    near_cloud = base + torch.matmul(torch.randn(k, half, 4, **opts), chol.transpose(1, 2))
    # about the tip
    nl = m - half
    net, last = _observed_rate(post, idx)
    ref_tip, ref_axis = post.h_tip[idx, last], post.h_axis[idx, last]
    direction = torch.randn(k, nl, 3, **opts)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    dist = MIN_DISTANCE_MM + (reach_mm - MIN_DISTANCE_MM) * torch.rand(k, nl, **opts)
    pos = tip[:, None] + dist[..., None] * direction
    unit = post.unit(pos, ref_tip[:, None], ref_axis[:, None])
    matched = (unit > 1e-12) & (torch.rand(k, nl, **opts) < 0.5)
    u_match = torch.log(net[:, None] / unit.clamp_min(1e-300)) + MATCH_SD * torch.randn(k, nl, **opts)
    u_flat = post.u_lo + (post.u_hi - post.u_lo) * torch.rand(k, nl, **opts)
    near_tip = torch.cat([pos, torch.where(matched, u_match, u_flat)[..., None]], -1)
    theta = torch.cat([near_cloud, near_tip], 1)
    log_q = torch.logaddexp(math.log(0.5) + _kernel_logq(theta, centres, w, chol),
                            math.log(0.5) + _local_logq(post, idx, theta, tip, reach_mm, net, ref_tip, ref_axis))
    lp = post.log_prior(theta, idx)
    done, pend = post.history_loglik(theta, idx)
    target = lp + done + post.beta[idx][:, None] * pend
    lw = torch.where(torch.isfinite(lp) & torch.isfinite(log_q), target - log_q, torch.full_like(lp, -math.inf))
    # (no finite weight at all: nothing vouches for the tip, which reads as mass 0)
    wn = torch.nan_to_num(torch.softmax(lw, -1), nan=0.0)
    inside = ((theta[..., :3] - tip[:, None]).norm(dim=-1) <= stop_radius_mm).to(post.dtype)
    mass = (wn * inside).sum(-1)
    ess = 1.0 / (wn * wn).sum(-1).clamp_min(1e-300)
    return mass, ess, (theta, lw, done, pend)
