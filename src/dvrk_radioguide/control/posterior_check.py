"""The particle posterior against brute force, for one arm: importance sampling from the prior.

Fresh draws from the prior (``BayesPosterior``'s truncated Gaussian, or scale mixture, position
and log-uniform activity), each weighted by the exact likelihood of the arm's whole history, stand for the
exact posterior up to Monte Carlo error (their effective sample size says how well). Where the
particles and these draws disagree about the mass near a point, the filter has lost (or
invented) that part of the posterior; where they agree, what the filter holds is what the
readings say. The comparison is for diagnosis (``scripts/check_posterior.py``): it costs one
history likelihood per draw, far more than a control cycle may spend.
"""
import math

import torch


def importance_draws(post, arm, draws=65536, chunk=8192, seed=0):
    """Prior draws (M, 4) for arm ``arm`` of ``post``, their normalised weights (M,) under the
    likelihood of its history, and which lie inside the prior's truncation (M,) bool (those
    outside weigh nothing)."""
    idx = torch.tensor([int(arm)], device=post.device)
    gen = torch.Generator(device=post.device).manual_seed(int(seed))
    thetas, logliks, insides = [], [], []
    for start in range(0, int(draws), int(chunk)):
        m = min(int(chunk), int(draws) - start)
        p = post.prior_position_draws(idx, m, generator=gen)
        u = post.u_lo + (post.u_hi - post.u_lo) * torch.rand(1, m, 1, generator=gen, dtype=post.dtype,
                                                              device=post.device)
        theta = torch.cat([p, u], -1)
        done, pend = post.history_loglik(theta, idx)
        inside = torch.isfinite(post.log_prior(theta, idx))
        logliks.append(torch.where(inside, done + pend, torch.full_like(done, -math.inf))[0])
        thetas.append(theta[0])
        insides.append(inside[0])
    ll = torch.cat(logliks)
    if not bool(torch.isfinite(ll).any()):
        raise ValueError("no prior draw fell inside the prior's truncation")
    return torch.cat(thetas), torch.softmax(ll, 0), torch.cat(insides)


def _shares(weights, values, edges):
    """The weights' sums (list) over the bins of ``values`` split at ``edges`` (ascending)."""
    bins = torch.bucketize(values, torch.as_tensor(edges, dtype=values.dtype, device=values.device))
    return [float(weights[bins == b].sum()) for b in range(len(edges) + 1)]


def compare(post, arm, point_mm, radii_mm=(10.0, 20.0), draws=65536, seed=0, shells_mm=(30.0, 60.0, 90.0, 120.0),
            activity_edges=(0.3, 3.0), activity=None):
    """Particles against importance sampling for arm ``arm`` about ``point_mm`` (3,): a dict of
    the effective sample size of the draws, the mass within each radius (``is_within_R``,
    ``pf_within_R``), the posterior mean activity by each, and where the exact posterior holds
    its mass against the prior: shares by distance from the prior's mean (split at
    ``shells_mm``) and by activity (split at ``activity_edges``), ``is_`` and ``prior_``. With
    the point's ``activity`` too: its log posterior density (up to the constant the particles
    share), and the particles' median of theirs, ``logpost_point`` and ``pf_logpost_median``."""
    theta, w, inside = importance_draws(post, arm, draws=draws, seed=seed)
    kept = inside.to(w.dtype)
    prior_w = kept / kept.sum()
    from_mean = (theta[:, :3] - post.prior_mean[arm]).norm(dim=-1)
    act = torch.exp(theta[:, 3])
    point = torch.as_tensor(point_mm, dtype=post.dtype, device=post.device).reshape(3)
    pw = post.weights()[arm]
    pth = post.theta[arm]
    out = {"draws": int(draws), "ess": float(1.0 / (w * w).sum())}
    d_is = (theta[:, :3] - point).norm(dim=-1)
    d_pf = (pth[:, :3] - point).norm(dim=-1)
    for r in radii_mm:
        out["is_within_%g" % r] = float(w[d_is <= r].sum())
        out["pf_within_%g" % r] = float(pw[d_pf <= r].sum())
    out["is_activity"] = float((w * act).sum())
    out["pf_activity"] = float((pw * torch.exp(pth[:, 3])).sum())
    out["shells_mm"], out["activity_edges"] = list(shells_mm), list(activity_edges)
    out["prior_shells"], out["is_shells"] = _shares(prior_w, from_mean, shells_mm), _shares(w, from_mean, shells_mm)
    out["prior_activity"], out["is_activity_bins"] = _shares(prior_w, act, activity_edges), _shares(w, act, activity_edges)
    if activity is not None:
        idx = torch.tensor([int(arm)], device=post.device)
        u = torch.full((1,), math.log(float(activity)), dtype=post.dtype, device=post.device)
        both = torch.cat([torch.cat([point, u])[None], pth], 0)[None]   # (1, 1 + P, 4)
        done, pend = post.history_loglik(both, idx)
        logpost = (post.log_prior(both, idx) + done + pend)[0]
        out["logpost_point"] = float(logpost[0])
        out["pf_logpost_median"] = float(logpost[1:].median())
    return out
