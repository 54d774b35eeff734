"""One episode of a Bayesian mode, second by second: where the probe looked, what it counted and
what the posterior made of it.

For studying a slow or failed run of ``evaluate.py``: the same targets, probe model and noise
for the same seed and spread (the episode's batch is run whole, so its noise is the evaluation's
when the evaluation ran that batch of ``runs`` at once: ``evaluate.py --batch-size`` equal to
``--runs``, as the docs' tables do). The trace reads the source's true position to say how far
the probe was and whether it looked at it; the controller never sees it.

Each second's row: the tip (mm, PSM base frame), its distance to the source and the angle
between the probe axis and the source's direction (the detector sees nothing beyond 90 deg and
little beyond about 50), the counts of the second, the posterior's 95 % radius, how far its
mean is from the source, and its mean activity (x the calibration source).
"""
import argparse
import json
import math

import numpy as np
import torch

from ..control.bayes_mode import BayesController
from ..control.modes import MODES, make_controller
from ..control.protocol import NOISE_NAMES
from . import episodes as episodes_mod
from .evaluation import _number, _prior_sigma, _seed, positive_int, run_episodes
from .simulator import CONTROL_PERIOD_S

#: modes with a posterior to trace (the Bayesian searcher's)
TRACED_MODES = tuple(sorted(name for name, cls in MODES.items() if issubclass(cls, BayesController)))
COLUMNS = ("t_s", "tip_mm", "distance_mm", "angle_deg", "counts", "r95_mm", "mean_error_mm", "activity")


class TraceError(ValueError):
    pass


class _Recorder(object):
    """A controller that notes one arm's view and posterior before each decision, then decides
    as the controller it wraps."""

    def __init__(self, inner, arm, source_mm, dwell_s):
        self.inner, self.arm, self.source = inner, int(arm), np.asarray(source_mm, dtype=float)
        self.dwell = float(dwell_s)
        self.cycles = []

    def reset(self, obs, mask=None):
        return self.inner.reset(obs, mask)

    def act(self, obs):
        a = self.arm
        tip = 1e3 * obs.tip[a].double().cpu().numpy()
        axis = obs.axis[a].double().cpu().numpy()
        rel = self.source - tip
        d = float(np.linalg.norm(rel))
        angle = math.degrees(math.acos(float(np.clip(rel @ axis / max(d, 1e-9), -1.0, 1.0))))
        counts = getattr(obs, "counts", None)
        n = float(counts[a]) if counts is not None else float(obs.cps_raw[a]) * self.dwell
        post = self.inner.posterior
        idx = torch.tensor([a], device=post.theta.device)
        mean, _ = post.mean_cov(idx)
        error = float(np.linalg.norm(1e3 * mean[0].double().cpu().numpy() - self.source))
        activity, _ = post.activity(idx)
        self.cycles.append((tip, d, angle, n, float(post.radius(0.95, idx)[0]), error, float(activity[0])))
        return self.inner.act(obs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def per_second(cycles, period_s=CONTROL_PERIOD_S):
    """Rows (dicts of ``COLUMNS``) of whole seconds: the counts summed over the second, the rest
    as at its last cycle."""
    per = max(1, int(round(1.0 / period_s)))
    rows = []
    for start in range(0, len(cycles), per):
        chunk = cycles[start:start + per]
        tip, d, angle, _, r95, error, activity = chunk[-1]
        rows.append({"t_s": round((start + len(chunk)) * period_s, 3), "tip_mm": [round(float(v), 1) for v in tip],
                     "distance_mm": round(d, 1), "angle_deg": round(angle, 1),
                     "counts": int(round(sum(c[3] for c in chunk))), "r95_mm": round(r95, 1),
                     "mean_error_mm": round(error, 1), "activity": round(activity, 3)})
    return rows


def trace_episode(sigma_mm, seed, episode, noise="poisson", activity_scale=1.0, runs=32, budget_s=300.0,
                  prior_sigma_mm=None, mode="bayes", setup=None):
    """Run the batch of ``runs`` episodes holding ``episode`` and trace that one: a dict with the
    setting, the source (mm), when the tip first came within the success radius (``hit_s``, None
    if never), whether the controller declared, and the per-second ``rows``."""
    if mode not in TRACED_MODES:
        raise TraceError("mode must be one of %s, got %r" % (", ".join(TRACED_MODES), mode))
    if not 0 <= int(episode) < int(runs):
        raise TraceError("episode must be in 0..%d (runs %d), got %r" % (runs - 1, runs, episode))
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    setting = setup.noise_setting(noise, activity_scale)
    source = 1e3 * np.asarray(setup.draw_targets(sigma_mm, runs, seed)[episode], dtype=float)
    holder = {}

    def factory(*args, **kwargs):
        holder["rec"] = _Recorder(make_controller(*args, **kwargs), episode, source, setting.noise.dwell_s)
        return holder["rec"]

    result = run_episodes(mode, sigma_mm, runs, seed, setting, setup, runs, factory=factory, time_budget_s=budget_s,
                          prior_sigma_mm=prior_sigma_mm)
    hit = bool(result.success[episode])
    return {"mode": mode, "noise": noise, "activity_scale": float(activity_scale), "sigma_mm": float(sigma_mm),
            "seed": int(seed), "episode": int(episode), "runs": int(runs), "budget_s": float(budget_s),
            "dwell_s": float(setting.noise.dwell_s), "source_mm": [round(float(v), 1) for v in source],
            "hit_s": round(float(result.hit_steps[episode]) * result.control_period_s, 1) if hit else None,
            "declared": bool(result.declared[episode]),
            "rows": per_second(holder["rec"].cycles)}


def format_trace(trace, until_hit=True):
    """The trace as text: one line of setting, one per second (up to the hit unless not
    ``until_hit``)."""
    lines = ["%s, noise %s, activity x%g, dwell %g s, spread %g mm, seed %d, episode %d of %d: source %s mm, %s" % (
        trace["mode"], trace["noise"], trace["activity_scale"], trace["dwell_s"], trace["sigma_mm"], trace["seed"],
        trace["episode"], trace["runs"], trace["source_mm"],
        "tip within the success radius at %.1f s" % trace["hit_s"] if trace["hit_s"] is not None
        else "not found in %g s" % trace["budget_s"]),
        "   t (s)  tip (mm)                   dist (mm)  angle (deg)  counts  r95 (mm)  |mean-source| (mm)  activity"]
    for row in trace["rows"]:
        lines.append("  %6.1f  %-26s %9.1f  %11.1f  %6d  %8.1f  %18.1f  %8.2f" % (
            row["t_s"], "(%.0f, %.0f, %.0f)" % tuple(row["tip_mm"]), row["distance_mm"], row["angle_deg"],
            row["counts"], row["r95_mm"], row["mean_error_mm"], row["activity"]))
        if until_hit and trace["hit_s"] is not None and row["t_s"] >= trace["hit_s"]:
            break
    return "\n".join(lines)


def build_parser():
    p = argparse.ArgumentParser(prog="trace_episode.py",
                                description="One episode of a Bayesian mode, second by second: where the probe looked, "
                                            "what it counted, what the posterior made of it (the same episodes as "
                                            "evaluate.py with --batch-size equal to --runs).")
    p.add_argument("--mode", default="bayes", choices=TRACED_MODES)
    p.add_argument("--sigma-mm", type=_number(0.0, False, "--sigma-mm"), required=True,
                   help="target spread (standard deviation, mm)")
    p.add_argument("--seed", type=_seed, default=1, help="seed of the targets and the noise")
    p.add_argument("--episode", type=int, required=True, help="which episode of the batch (0-based)")
    p.add_argument("--runs", type=positive_int, default=32, help="episodes in the batch (evaluate.py's --runs)")
    p.add_argument("--noise", choices=NOISE_NAMES, default="poisson")
    p.add_argument("--activity-scale", type=_number(0.0, True, "--activity-scale"), default=1.0,
                   help="source activity relative to the paper's calibration source")
    p.add_argument("--time-budget-s", type=_number(0.0, True, "--time-budget-s"), default=300.0)
    p.add_argument("--prior-sigma-mm", type=_prior_sigma, default=None,
                   help="the prior's position sd: 'config' (default, the node's), 'spread' or a number")
    p.add_argument("--to-end", action="store_true", help="go on after the hit, to the episode's end")
    p.add_argument("--json", action="store_true", help="print the trace as JSON instead")
    return p


def main(argv=None, print_fn=print):
    parser = build_parser()
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    prior = args.sigma_mm if args.prior_sigma_mm == "spread" else args.prior_sigma_mm
    try:
        trace = trace_episode(args.sigma_mm, args.seed, args.episode, args.noise, args.activity_scale, args.runs,
                              args.time_budget_s, prior, args.mode)
    except TraceError as exc:
        parser.error(str(exc))
    print_fn(json.dumps(trace) if args.json else format_trace(trace, until_hit=not args.to_end))
    return 0
