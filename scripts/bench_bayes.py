#!/usr/bin/env python3
"""Decision time of a Bayesian mode at batch 1 (the robot node's case): prints its distribution.

Plays seeded episodes one arm at a time through the batched simulator and times every
``controller.act`` call (the mode and its safety envelope: what the node calls once per 0.1 s
cycle), from the first cycle to the end of the episode (its own stop, or the time budget).

    scripts/bench_bayes.py --mode bayes --noise poisson --activity-scale 1 --sigma-mm 50 --runs 4

The issue's target: p99 under 20 ms (the 10 Hz cycle's budget for the decision). A benchmark
that prints; no test times it (timings depend on the machine's load).

``--repeats N`` plays the same episodes N times and takes each cycle's shortest time: every
draw is seeded, so each repeat does the same work cycle for cycle, and the minimum leaves out
the time the machine gave to other processes (on a shared machine the p99 of one pass moved
by 30 % from run to run).
"""
import argparse
import sys
import time

import numpy as np
import torch

from dvrk_radioguide.control.protocol import NOISE_NAMES
from dvrk_radioguide.sim import episodes
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.control.modes import make_controller
from dvrk_radioguide.control.observation import ObservationBuilder
from dvrk_radioguide.sim.evaluation import positive_int
from dvrk_radioguide.sim.simulator import BatchedSimulator, default_kinematics


def run(args, print_fn=print):
    torch.set_num_threads(args.threads)
    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting(args.noise, args.activity_scale)
    kin = default_kinematics(torch.float64, "cpu")
    targets = setup.draw_targets(args.sigma_mm, args.runs, args.seed)
    repeats = args.repeats
    if repeats < 1:
        raise ValueError("repeats must be >= 1, got %d" % repeats)
    passes = [_play(args, setup, setting, kin, targets) for _ in range(repeats)]
    lengths = passes[0][1]
    if any(p[1] != lengths for p in passes[1:]):
        raise RuntimeError("the repeats played different episodes (%s): the decisions are not reproducible here, "
                         "so their times cannot be compared cycle by cycle" % "; ".join(
                             ", ".join(str(n) for n in p[1]) for p in passes))
    ms = 1e3 * np.min(np.stack([np.asarray(p[0]) for p in passes]), 0)
    # (cycles of all episodes together: the long searches dominate, as on the robot)
    out = {"cycles": len(ms), "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
           "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "mean_ms": float(ms.mean()),
           "repeats": repeats, "lengths": lengths}
    print_fn("%s at batch 1, %s (%s), activity %g, dwell %g s, sigma %g mm, seed %d: %d episodes (%s cycles)"
             % (args.mode, args.noise, setting.noise.describe(), setting.activity_scale, setting.dwell_s,
                args.sigma_mm, args.seed, args.runs, ", ".join(str(n) for n in lengths)))
    print_fn("decision time over %d cycles%s: median %.1f ms, p90 %.1f ms, p99 %.1f ms, max %.1f ms, mean %.1f ms"
             % (out["cycles"], "" if repeats == 1 else " (each cycle's shortest of %d repeats)" % repeats,
                out["median_ms"], out["p90_ms"], out["p99_ms"], out["max_ms"], out["mean_ms"]))
    return out


def _play(args, setup, setting, kin, targets):
    """One pass over the episodes: every cycle's decision time (s) and each episode's cycles."""
    cycles = int(round(args.time_budget_s / 0.1))
    times, lengths = [], []
    for i in range(args.runs):
        sim = BatchedSimulator(1, kinematics=kin, probe_params=setting.params, noise=setting.noise,
                               q_start=setup.start_q, seed=episodes.seed_for(args.seed, args.sigma_mm, 100 + i))
        kalman = BatchedCpsKalman.from_config(1, noise=setting.noise, like=torch.zeros(1, dtype=torch.float64))
        builder = ObservationBuilder(kin, kalman)
        ctl = make_controller(args.mode, 1, kin, setting.params, setting.noise)
        q, cps = sim.reset(targets=torch.as_tensor(targets[i:i + 1]))
        obs = builder.reset(q, cps)
        ctl.reset(obs)
        for k in range(cycles):
            t0 = time.perf_counter()
            dec = ctl.act(obs)
            times.append(time.perf_counter() - t0)
            if bool(dec.done[0]):
                break
            q, cps, _ = sim.step(dec.q_setpoint)
            obs = builder.build(q, cps)
        lengths.append(k + 1)
    return times, lengths


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mode", default="bayes", choices=("bayes", "hybrid_bayes"))
    parser.add_argument("--noise", default="poisson", choices=NOISE_NAMES)
    parser.add_argument("--activity-scale", type=float, default=None)
    parser.add_argument("--sigma-mm", type=float, default=50.0)
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-budget-s", type=float, default=300.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=positive_int, default=1,
                        help="play the episodes this many times; each cycle's shortest time counts")
    try:
        run(parser.parse_args(argv))
    except RuntimeError as exc:
        print("bench_bayes: %s" % exc, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
