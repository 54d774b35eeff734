#!/usr/bin/env python3
"""Checks the Bayesian searcher's particle posterior against brute force in seeded episodes.

Plays seeded episodes (all at once: arm i plays episode i, the targets and noise of
``evaluate.py`` with the same seed and spread) and at the given probe times compares, for each
arm still searching, its particles with importance sampling from the prior weighted by the
exact likelihood of the arm's history (``control/posterior_check.py``). Prints one JSON line
per arm and time: the draws' effective sample size, the mass within 10 and 20 mm of the true
source by each (``is_``, ``pf_``), the mean activity by each, the exact posterior's shares by
distance from the prior's mean and by activity against the prior's, the true source's log
posterior against the particles' median, and the tip's distance from the source. The truth is
read here, after the controller has acted; the controller never sees it.

    scripts/check_posterior.py --sigma-mm 30 --runs 32 --seed 3 --noise poisson --activity-scale 1 \\
        --at-s 30,100,299 --arms 12,20,21,28,30

Slow by design: each check costs one history likelihood per draw (65,536 by default).
"""
import argparse
import json
import sys

import torch

from dvrk_radioguide.control.modes import make_controller
from dvrk_radioguide.control.posterior_check import compare
from dvrk_radioguide.control.protocol import NOISE_NAMES
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.sim.evaluation import positive_int, run_episodes


class _Watched:
    """A controller that, after acting at the chosen cycles, compares its posterior with brute force."""

    def __init__(self, inner, at_cycles, arms, sources_mm, activity, draws, emit):
        self.inner, self.at, self.arms, self.sources, self.activity = inner, at_cycles, arms, sources_mm, activity
        self.draws, self.emit = draws, emit
        self.cycle = 0
        self.bayes = getattr(inner, "inner", inner)

    def reset(self, *args, **kwargs):
        return self.inner.reset(*args, **kwargs)

    def act(self, obs):
        decision = self.inner.act(obs)
        self.cycle += 1
        if self.cycle in self.at:
            post = self.bayes.posterior
            tip = 1e3 * torch.as_tensor(obs.tip, dtype=post.dtype)
            for arm in self.arms:
                if bool(self.bayes.done[arm]):
                    continue
                row = {"t_s": round(0.1 * self.cycle, 1), "arm": arm}
                row.update(compare(post, arm, self.sources[arm], draws=self.draws, activity=self.activity))
                row["tip_to_source_mm"] = float((tip[arm] - self.sources[arm]).norm())
                self.emit(row)
        return decision

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _comma_list(kind, ok, what):
    """argparse type: values of ``kind`` separated by commas, each passing ``ok`` (``what`` says how)."""
    def parse(text):
        try:
            values = [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            values = []
        if not values or not all(ok(v) for v in values):
            raise argparse.ArgumentTypeError("expected %s separated by commas, got %r" % (what, text))
        return values
    return parse


_times = _comma_list(float, lambda v: 0.0 < v <= 3600.0, "probe times in (0, 3600] s")
_arms = _comma_list(int, lambda v: v >= 0, "arm numbers >= 0")


def run(args, emit=print):
    torch.set_num_threads(args.threads)
    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting(args.noise, args.activity_scale)
    arms = list(range(args.runs)) if args.arms is None else args.arms
    if max(arms) >= args.runs:
        raise ValueError("--arms names arm %d but only %d episodes are played" % (max(arms), args.runs))
    sources = torch.as_tensor(setup.draw_targets(args.sigma_mm, args.runs, args.seed), dtype=torch.float64) * 1e3
    at = {int(round(t / 0.1)) for t in args.at_s}

    def factory(mode, n, kinematics, params, noise, config=None, device="cpu"):
        return _Watched(make_controller(mode, n, kinematics, params, noise, config=config, device=device),
                        at, arms, sources, setting.activity_scale, args.draws, lambda row: emit(json.dumps(row)))

    res = run_episodes(args.mode, args.sigma_mm, args.runs, seed=args.seed, noise_setting=setting, setup=setup,
                       batch_size=args.runs, factory=factory, time_budget_s=max(args.at_s) + 0.1,
                       prior_sigma_mm=args.prior_sigma_mm)
    emit(json.dumps({"found_by_s": round(max(args.at_s) + 0.1, 1), "success": [bool(v) for v in res.success]}))
    return res


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mode", default="bayes", choices=("bayes", "hybrid_bayes"))
    parser.add_argument("--noise", default="poisson", choices=NOISE_NAMES)
    parser.add_argument("--activity-scale", type=float, default=None)
    parser.add_argument("--sigma-mm", type=float, default=30.0)
    parser.add_argument("--runs", type=positive_int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--at-s", type=_times, default=[30.0, 100.0, 299.0], help="probe times of the checks (s)")
    parser.add_argument("--arms", type=_arms, default=None, help="arms (episodes) to check (default: all)")
    parser.add_argument("--draws", type=positive_int, default=65536, help="importance-sampling draws per check")
    parser.add_argument("--prior-sigma-mm", type=float, default=None, help="the prior's sd (default: the config's)")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args(argv)
    if args.prior_sigma_mm is not None and not args.prior_sigma_mm > 0.0:
        parser.error("--prior-sigma-mm must be > 0")
    try:
        run(args)
    except ValueError as exc:
        print("check_posterior: %s" % exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
