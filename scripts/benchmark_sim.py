#!/usr/bin/env python3
"""Speed of the batched simulator and of the evaluation (figures only; no timed unit tests).

1. Simulator env-steps per second (one step = one 0.1 s control cycle: 10 servo ticks, forward
   kinematics, one probe reading) at 64, 1024 and 4096 environments, float32 and float64,
   without a controller (a precomputed small random walk of setpoints).
2. One 'scan' controller step (``Controller.act``) at batch size 1: p50 and p99 over a run.
3. Wall time of the full scan table (3 spreads x 3200 runs): extrapolated from a smaller run at
   the evaluation's batch size, stated as such.

Usage: benchmark_sim.py [--device cpu|cuda] [--threads 1] [--quick]
``run(print_fn=print) -> dict`` returns the figures for a combined benchmark.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

from dvrk_radioguide.sim import episodes, evaluation
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.control.observation import ObservationBuilder
from dvrk_radioguide.sim.simulator import BatchedSimulator, default_kinematics

SIZES = (64, 1024, 4096)


def _load_average():
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def sim_rate(n, dtype, device, steps, noise="poisson"):
    """Env-steps per second of ``BatchedSimulator.step`` with ``n`` environments."""
    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting(noise)
    sim = BatchedSimulator(n, kinematics=default_kinematics(dtype, device), probe_params=setting.params,
                           noise=setting.noise, q_start=setup.start_q, dtype=dtype, device=device)
    target = torch.as_tensor(setup.nominal_target(), dtype=dtype, device=device).expand(n, 3)
    q, _ = sim.reset(targets=target)
    gen = torch.Generator(device=device)
    gen.manual_seed(0)
    walk = torch.cumsum(0.002 * (torch.rand((steps + 5, n, 6), generator=gen, dtype=dtype, device=device) - 0.5), 0)
    setpoints = q.unsqueeze(0) + walk
    for k in range(5):
        sim.step(setpoints[k])
    _sync(device)
    t0 = time.perf_counter()
    for k in range(5, steps + 5):
        sim.step(setpoints[k])
    _sync(device)
    return n * steps / (time.perf_counter() - t0)


def controller_step_times(steps, device):
    """Seconds per ``act`` of the 'scan' controller at batch size 1 over ``steps`` control cycles."""
    from dvrk_radioguide.control.modes import make_controller

    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting("paper")
    kin = default_kinematics(torch.float64, device)
    sim = BatchedSimulator(1, kinematics=kin, probe_params=setting.params, noise=setting.noise,
                           q_start=setup.start_q, device=device)
    builder = ObservationBuilder(kin, BatchedCpsKalman.from_config(1, noise=setting.noise,
                                                                   like=torch.zeros(1, dtype=torch.float64)),
                                 dt=sim.control_period_s)
    controller = make_controller("scan", 1, kin, setting.params, setting.noise, device=device)
    targets = torch.as_tensor(setup.draw_targets(50.0, 1, seed=0))
    obs = builder.reset(*sim.reset(targets=targets))
    controller.reset(obs)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        decision = controller.act(obs)
        _sync(device)
        times.append(time.perf_counter() - t0)
        if bool(decision.done[0]):
            obs = builder.reset(*sim.reset(targets=targets))
            controller.reset(obs)
            continue
        q, cps, _ = sim.step(decision.q_setpoint)
        obs = builder.build(q, cps)
    return np.array(times)


def evaluation_estimate(runs_per_sigma, batch_size, device, full_runs=3200):
    """Wall time of a smaller scan table and its extrapolation to ``full_runs`` per spread."""
    setup = episodes.EpisodeSetup.from_config()
    out = {}
    for sigma in setup.sigmas_mm:
        row, res = evaluation.evaluate("scan", sigma, runs_per_sigma, seed=0, noise="paper", setup=setup,
                                       batch_size=batch_size, device=device)
        out[sigma] = {"runs": runs_per_sigma, "wall_s": row["wall_s"], "cycles": res.cycles,
                      "steps_mean": row["steps_mean"], "success_rate": row["success_rate"]}
    measured = sum(v["wall_s"] for v in out.values())
    per_episode = measured / (runs_per_sigma * len(out))
    return {"per_sigma": out, "measured_wall_s": measured, "per_episode_s": per_episode,
            "extrapolated_full_table_s": per_episode * full_runs * len(out), "full_runs": full_runs,
            "batch_size": batch_size}


def run(print_fn=print, device="cpu", threads=1, quick=False):
    """All figures; the simulator at 1 and 2 torch threads, the rest at ``threads``."""
    results = {"device": device, "threads": threads, "load_average_start": _load_average()}
    print_fn("Batched simulator on %s (1-min load average %.2f at start; the machine may be shared)"
             % (device, results["load_average_start"]))
    steps = 20 if quick else 100
    rates = {}
    for n_threads in (1, 2):
        torch.set_num_threads(n_threads)
        for dtype in (torch.float32, torch.float64):
            name = str(dtype).replace("torch.", "")
            for n in SIZES:
                rate = sim_rate(n, dtype, device, steps)
                rates["%s_%d_threads%d" % (name, n, n_threads)] = rate
                print_fn("  sim step  %d thread(s) %-7s N=%-5d %12.0f env-steps/s  (%.2f ms per step)"
                         % (n_threads, name, n, rate, 1e3 * n / rate))
    results["sim_env_steps_per_s"] = rates
    torch.set_num_threads(threads)

    times = controller_step_times(60 if quick else 400, device)
    results["scan_act_batch1_s"] = {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99)),
                                    "max": float(times.max()), "calls": int(len(times))}
    print_fn("  scan controller act, batch 1: p50 %.2f ms, p99 %.2f ms, max %.2f ms over %d calls"
             % (1e3 * results["scan_act_batch1_s"]["p50"], 1e3 * results["scan_act_batch1_s"]["p99"],
                1e3 * results["scan_act_batch1_s"]["max"], len(times)))

    setup = episodes.EpisodeSetup.from_config()
    batch = setup.evaluation["batch_size"]
    runs = 16 if quick else 2 * min(batch, 64)
    est = evaluation_estimate(runs, min(batch, runs), device)
    results["evaluation"] = est
    print_fn("  scan table (paper noise): %d runs x %d spreads at batch %d took %.0f s, %.3f s per episode"
             % (runs, len(est["per_sigma"]), est["batch_size"], est["measured_wall_s"], est["per_episode_s"]))
    print_fn("  EXTRAPOLATED full scan table (%d runs x %d spreads): %.0f s (%.1f h), from the run above"
             % (est["full_runs"], len(est["per_sigma"]), est["extrapolated_full_table_s"],
                est["extrapolated_full_table_s"] / 3600.0))
    results["load_average_end"] = _load_average()
    print_fn("  1-min load average at the end: %.2f" % results["load_average_end"])
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the controller and evaluation")
    parser.add_argument("--quick", action="store_true", help="fewer steps and runs (a smoke test)")
    args = parser.parse_args(argv)
    run(device=args.device, threads=args.threads, quick=args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
