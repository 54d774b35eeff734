#!/usr/bin/env python3
"""Speed of the policy modes (figures only; no timed unit tests).

1. One ``hybrid`` controller step (``Controller.act``, behind the safety envelope) at batch size
   1 with the shipped policy, p50 and p99: over all steps, for ordinary steps (scan grid steps
   and policy steps without a refit) and for the heavy ones (a scan round's end: the next
   round's 25 IK poses, or Phase I's fit; a Phase II refit). Measured over ``--episodes``
   simulated episodes at sigma 50 mm, paper noise. Beside the times, the mean number of torch
   operator calls per step of each kind (from torch's profiler, one episode): it does not
   depend on the machine's load, and at batch 1 the time is mostly their dispatch.
2. Simulator + controller + policy env-steps per second in the training environment
   (``TrainingEnv``, ``--envs`` arms, a few rollout steps with the shipped policy's mean action).
3. Training wall time and full-table evaluation wall time: read from the policy's sidecar
   (policies/hybrid_ppo.json) and from an evaluation's results.json (``--table``), when present.

Wall times include waiting for the CPU on a shared machine; process CPU times (time.process_time)
are printed beside them. Usage: benchmark_policy.py [--episodes 8] [--envs 256] [--steps 120] [--table results/full_paper/results.json]
``run(print_fn=print) -> dict`` returns the figures.
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from dvrk_radioguide.sim import episodes
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman
from dvrk_radioguide.control.modes import make_controller
from dvrk_radioguide.paths import package_file
from dvrk_radioguide.control.observation import ObservationBuilder
from dvrk_radioguide.sim.simulator import BatchedSimulator, default_kinematics


def _percentiles(values):
    values = [v[0] if isinstance(v, tuple) else v for v in values]
    if not values:
        return {"n": 0, "p50_ms": None, "p99_ms": None}
    a = np.asarray(values) * 1e3
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def controller_step_times(episodes_n=8, sigma_mm=50.0, seed=0):
    """Per-step wall times (s) of the hybrid controller at batch 1: (ordinary, heavy)."""
    setup = episodes.EpisodeSetup.from_config()
    setting = setup.noise_setting("paper")
    kin = default_kinematics(torch.float64, "cpu")
    targets = setup.draw_targets(sigma_mm, episodes_n, seed)
    sim = BatchedSimulator(1, kinematics=kin, probe_params=setting.params, noise=setting.noise,
                           q_start=setup.start_q, seed=episodes.seed_for(seed, sigma_mm, 1))
    kalman = BatchedCpsKalman.from_config(1, noise=setting.noise, like=torch.zeros(1, dtype=torch.float64))
    builder = ObservationBuilder(kin, kalman, dt=sim.control_period_s)
    ctrl = make_controller("hybrid", 1, kin, setting.params, setting.noise)
    ordinary, heavy, ordinary_cpu, heavy_cpu = [], [], [], []
    for i in range(episodes_n):
        q, cps = sim.reset(targets=torch.as_tensor(targets[i:i + 1]))
        obs = builder.reset(q, cps)
        ctrl.reset(obs)
        for _ in range(400):
            in_policy = bool(ctrl.in_phase2[0])
            c0 = time.process_time()
            t0 = time.perf_counter()
            dec = ctrl.act(obs)
            dt = time.perf_counter() - t0
            dc = time.process_time() - c0
            is_heavy = bool(ctrl.last_refit[0] | ctrl.last_round_end[0])
            (heavy if is_heavy else ordinary).append((dt, in_policy))
            (heavy_cpu if is_heavy else ordinary_cpu).append((dc, in_policy))
            if bool(dec.done[0] | dec.localized[0]):
                break
            q, cps, _ = sim.step(dec.q_setpoint)
            obs = builder.build(q, cps)
    return ordinary, heavy, ordinary_cpu, heavy_cpu


def controller_step_ops(episodes_n=1, sigma_mm=50.0, seed=0):
    """Mean torch operator calls (top-level, as dispatched from Python) per hybrid batch-1 step,
    by kind: {'scan', 'policy', 'round_end', 'refit'} -> (steps, ops per step)."""
    from torch.autograd import profiler

    from dvrk_radioguide.control import modes

    counts, steps = {}, {}
    act = modes.EnvelopedController.act

    def counted(self, obs):
        in_policy = bool(self.inner.in_phase2[0])
        with profiler.profile() as prof:
            out = act(self, obs)
        heavy = bool(self.last_refit[0] | self.last_round_end[0])
        kind = ("refit" if in_policy else "round_end") if heavy else ("policy" if in_policy else "scan")
        ops = sum(1 for e in prof.function_events if e.name.startswith("aten::")
                  and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")))
        counts[kind] = counts.get(kind, 0) + ops
        steps[kind] = steps.get(kind, 0) + 1
        return out

    modes.EnvelopedController.act = counted
    try:
        controller_step_times(episodes_n, sigma_mm, seed)
    finally:
        modes.EnvelopedController.act = act
    return {k: (steps[k], counts[k] / float(steps[k])) for k in steps}


def training_steps_per_s(envs=256, steps=40, seed=0):
    from dvrk_radioguide.control.policy_file import load_policy
    from dvrk_radioguide.learning.training_env import TrainingEnv

    env = TrainingEnv(envs, seed=seed)
    policy = load_policy(package_file("policies", "hybrid_ppo.pt"))
    x, need = env.reset()
    t0 = time.perf_counter()
    transitions = 0
    for _ in range(steps):
        with torch.no_grad():
            u = policy.model.mean(x)
        x, need, r, done, info = env.step(u)
        transitions += int(need.sum())
    wall = time.perf_counter() - t0
    return envs * steps / wall, transitions / wall


def run(print_fn=print, episodes_n=8, envs=256, steps=120, table=None):
    out = {"threads": torch.get_num_threads(), "load_average": os.getloadavg()[0]}
    ordinary, heavy, ordinary_cpu, heavy_cpu = controller_step_times(episodes_n)
    out["hybrid_step_all"] = _percentiles(ordinary + heavy)
    out["hybrid_step_all_cpu"] = _percentiles(ordinary_cpu + heavy_cpu)
    out["hybrid_step_ordinary"] = _percentiles(ordinary)
    for tag, flag in (("scan", False), ("policy", True)):
        w = [v for v in ordinary if v[1] == flag]
        c = [v for v in ordinary_cpu if v[1] == flag]
        out["hybrid_step_ordinary_%s" % tag], out["hybrid_step_ordinary_%s_cpu" % tag] = _percentiles(w), _percentiles(c)
    out["hybrid_step_round_end_or_refit"] = _percentiles(heavy)
    out["hybrid_step_ordinary_cpu"] = _percentiles(ordinary_cpu)
    out["hybrid_step_round_end_or_refit_cpu"] = _percentiles(heavy_cpu)
    for tag, flag in (("round_end", False), ("refit", True)):
        w = [v for v in heavy if v[1] == flag]
        c = [v for v in heavy_cpu if v[1] == flag]
        out["hybrid_step_heavy_%s" % tag], out["hybrid_step_heavy_%s_cpu" % tag] = _percentiles(w), _percentiles(c)
    for name in ("hybrid_step_all", "hybrid_step_ordinary", "hybrid_step_ordinary_scan", "hybrid_step_ordinary_policy",
                 "hybrid_step_round_end_or_refit", "hybrid_step_heavy_round_end", "hybrid_step_heavy_refit"):
        r, c = out[name], out[name + "_cpu"]
        print_fn("hybrid act() at batch 1, %-24s n=%5d  wall p50 %.3f ms p99 %.3f ms | process CPU p50 %.3f ms p99 %.3f ms"
                 % (name.split("_", 2)[2].replace("_", " ") + ":", r["n"], r["p50_ms"] or float("nan"), r["p99_ms"] or float("nan"),
                    c["p50_ms"] or float("nan"), c["p99_ms"] or float("nan")))
    ops = controller_step_ops(1)
    out["hybrid_step_torch_ops"] = {k: v[1] for k, v in ops.items()}
    print_fn("torch operator calls per step (one episode): " + ", ".join(
        "%s %.0f (n=%d)" % (k.replace("_", " "), ops[k][1], ops[k][0]) for k in ("scan", "policy", "round_end", "refit")
        if k in ops))
    sps, tps = training_steps_per_s(envs, steps)
    out["training_env_steps_per_s"] = sps
    out["training_phase2_transitions_per_s"] = tps
    print_fn("training env (%d arms, sim + controller + policy): %.0f env steps/s, %.0f Phase II transitions/s"
             % (envs, sps, tps))
    sidecar = package_file("policies", "hybrid_ppo.json")
    if os.path.isfile(sidecar):
        with open(sidecar) as stream:
            meta = json.load(stream)
        out["training_wall_s"] = meta.get("wall_time_s")
        out["training_env_steps_per_s_during_training"] = meta.get("env_steps_per_s")
        print_fn("training wall time (sidecar %s): %s s for %s updates, %s env steps; %s env steps/s while "
                 "collecting rollouts" % (sidecar, meta.get("wall_time_s"), meta.get("updates"), meta.get("env_steps"),
                                          meta.get("env_steps_per_s")))
    table = table or os.path.join("results", "full_paper", "results.json")
    if os.path.isfile(table):
        with open(table) as stream:
            rows = json.load(stream)
        total = sum(r["wall_s"] for r in rows)
        out["full_table_wall_s"] = total
        print_fn("full-table evaluation wall time (%s): %.0f s (%d cells, %s)"
                 % (table, total, len(rows), ", ".join("%s/%g: %.0f s" % (r["mode"], r["sigma_mm"], r["wall_s"])
                                                         for r in rows)))
    else:
        print_fn("no full-table results at %s (run scripts/evaluate.py --out results/full_paper first)" % table)
    print_fn("(one torch thread; load average %.2f at the start)" % out["load_average"])
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--table", default=None)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    run(episodes_n=args.episodes, envs=args.envs, steps=args.steps, table=args.table)


if __name__ == "__main__":
    main()
    sys.exit(0)
