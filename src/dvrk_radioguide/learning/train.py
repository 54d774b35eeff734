"""``scripts/train_policy.py``: PPO training of the Phase II policy, logs, curves and the sidecar.

Writes OUT (default policies/hybrid_ppo.pt), OUT.json (the sidecar: the exact command, seed,
git commit, wall time, torch version, training curve summary), OUT_log.csv (one row per update:
update, env steps, Phase II transitions, success rate, mean episode length, mean return, wall
time) and OUT_curves.png. ``--compare`` trains the three reward variants with the same
settings into OUT_DIR and plots their curves together (the paper's Fig. 4).
"""
import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
import torch

from ..paths import package_root
from ..control.policy_file import policy_summary, save_policy
from ..control.policy_network import make_policy
from .ppo import PPOTrainer
from .rewards import REWARD_NAMES
from .training_env import TrainingEnv, load_policy_config

LOG_FIELDS = ("update", "env_steps", "transitions", "episodes", "success_rate", "mean_length", "mean_return",
              "wall_s")


def git_commit():
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package_root(), stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, universal_newlines=True, timeout=10)
        commit = out.stdout.strip() or None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=package_root(),
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, universal_newlines=True,
                               timeout=10).stdout.strip()
        return commit, bool(dirty)
    except (OSError, subprocess.SubprocessError):
        return None, None


def train(reward="composite", seed=0, envs=None, updates=None, minutes=None, out=None, progress=True,
          policy_config=None, print_fn=print, command=None):
    """Train one policy; returns (policy, rows of the CSV log, summary dict)."""
    if updates is None and minutes is None:
        raise ValueError("give updates or minutes")
    torch.manual_seed(int(seed))
    pc = load_policy_config() if policy_config is None else policy_config
    n = int(pc["training"]["envs"] if envs is None else envs)
    t0 = time.perf_counter()
    env = TrainingEnv(n, reward=reward, seed=seed, policy_config=pc)
    policy = make_policy(pc["observation"], pc["network"], seed=seed)
    trainer = PPOTrainer(env, policy, pc["ppo"], seed=seed)
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=updates if updates is not None else int(minutes * 60), unit="upd" if updates else "s",
                   file=sys.stderr, dynamic_ncols=True)
    k = 0
    last_tick = t0
    while True:
        elapsed = time.perf_counter() - t0
        if updates is not None and k >= updates:
            break
        if minutes is not None and elapsed >= minutes * 60.0:
            break
        buf, last, stats = trainer.collect()
        trainer.update(buf, last)
        k += 1
        eps = int(stats["success"].numel())
        row = {"update": k, "env_steps": trainer.env_steps, "transitions": trainer.transitions, "episodes": eps,
               "success_rate": float(stats["success"].mean()) if eps else float("nan"),
               "mean_length": float(stats["length"].mean()) if eps else float("nan"),
               "mean_return": float(stats["return"].mean()) if eps else float("nan"),
               "wall_s": time.perf_counter() - t0}
        rows.append(row)
        if bar is not None:
            bar.set_postfix(succ="%.3f" % row["success_rate"], len="%.1f" % row["mean_length"])
            if updates is not None:
                bar.update(1)
            else:
                now = time.perf_counter()
                bar.update(int(now - last_tick))
                last_tick = now - (now - last_tick) % 1.0
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    commit, dirty = git_commit()
    tail = rows[-5:]
    summary = {
        "command": command, "reward": reward, "seed": int(seed), "envs": n, "updates": k,
        "env_steps": trainer.env_steps, "phase2_transitions": trainer.transitions,
        "wall_time_s": round(wall, 1), "env_steps_per_s": round(trainer.env_steps / max(trainer.sim_time, 1e-9), 1),
        "git_commit": commit, "git_dirty": dirty, "torch_version": torch.__version__,
        "python": platform.python_version(), "threads": torch.get_num_threads(),
        "final_training_success_rate": _nanmean([r["success_rate"] for r in tail]),
        "final_training_mean_length": _nanmean([r["mean_length"] for r in tail]),
        "policy": policy_summary(policy),
    }
    if out is not None:
        save_policy(policy, out, extra_meta={"training": {k2: summary[k2] for k2 in
                                                           ("reward", "seed", "envs", "updates", "git_commit")}})
        base = os.path.splitext(out)[0]
        write_log(rows, base + "_log.csv")
        plot_curves({reward: rows}, base + "_curves.png")
        with open(base + ".json", "w") as stream:
            json.dump(summary, stream, indent=2)
            stream.write("\n")
        print_fn("wrote %s, %s.json, %s_log.csv, %s_curves.png" % (out, base, base, base))
    print_fn("trained %d updates (%d env steps, %d Phase II transitions) in %.0f s: last success rate %.3f"
             % (k, trainer.env_steps, trainer.transitions, wall, summary["final_training_success_rate"] if summary["final_training_success_rate"] is not None else float("nan")))
    return policy, rows, summary


def _nanmean(values):
    values = [v for v in values if v == v]
    return float(np.mean(values)) if values else None


def write_log(rows, path):
    with open(path, "w") as stream:
        w = csv.DictWriter(stream, fieldnames=LOG_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("%.6g" % r[k] if isinstance(r[k], float) else r[k]) for k in LOG_FIELDS})


def plot_curves(runs, path):
    """Success rate and Phase II episode length vs env steps, one line per run (name -> rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, rows in runs.items():
        steps = [r["env_steps"] for r in rows]
        axes[0].plot(steps, [r["success_rate"] for r in rows], label=name)
        axes[1].plot(steps, [r["mean_length"] for r in rows], label=name)
    axes[0].set_ylabel("success rate (Phase II episodes)")
    axes[1].set_ylabel("mean Phase II episode length (steps)")
    for ax in axes:
        ax.set_xlabel("environment steps (all arms, Phase I included)")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylim(-0.02, 1.02)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser():
    p = argparse.ArgumentParser(prog="train_policy.py", description="Train the Phase II PPO policy (docs/policy.md).")
    p.add_argument("--reward", choices=REWARD_NAMES, default="composite")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=None, help="simulated arms (default config/policy.yaml)")
    p.add_argument("--updates", type=int, default=None, help="PPO updates (reproducible length)")
    p.add_argument("--minutes", type=float, default=None, help="or: train for this long")
    p.add_argument("--out", default=os.path.join("policies", "hybrid_ppo.pt"))
    p.add_argument("--compare", action="store_true", help="train all three rewards; --out is then a directory")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None, print_fn=print):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.updates is None and args.minutes is None:
        build_parser().error("give --updates or --minutes")
    torch.set_num_threads(args.threads)
    command = "scripts/train_policy.py " + " ".join(argv)
    if not args.compare:
        return train(args.reward, args.seed, args.envs, args.updates, args.minutes, args.out,
                     not args.no_progress, print_fn=print_fn, command=command)
    os.makedirs(args.out, exist_ok=True)
    runs = {}
    for name in REWARD_NAMES:
        _, rows, _ = train(name, args.seed, args.envs, args.updates, args.minutes,
                           os.path.join(args.out, "%s.pt" % name), not args.no_progress, print_fn=print_fn,
                           command=command)
        runs[name] = rows
    plot_curves(runs, os.path.join(args.out, "reward_comparison.png"))
    print_fn("wrote %s" % os.path.join(args.out, "reward_comparison.png"))
    return runs
