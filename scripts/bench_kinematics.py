#!/usr/bin/env python3
"""Time the PSM kinematics: KDL FK/IK per call, torch FK/IK at batch 1 and batch 4096.

Usage: bench_kinematics.py [--device cpu|cuda] [--dtype float64|float32]
``run(print_fn=print)`` returns the figures (seconds) for a combined benchmark.
"""
import argparse
import sys
import time

import numpy as np
import torch

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics
from dvrk_radioguide.robot.kinematics import PsmKinematics

BIG_BATCH = 4096


def _per_call(fn, calls, rounds=3, sync=None):
    """Best-of-``rounds`` mean time of one ``fn()`` call (after one warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        if sync is not None:
            sync()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def run(print_fn=print, device="cpu", dtype=torch.float64, seed=0):
    """Measure and print the figures; returns a dict of seconds (per call or per config)."""
    rng = np.random.default_rng(seed)
    kin = PsmKinematics.from_config()
    q = rng.uniform(psm_model.JOINT_LOWER, psm_model.JOINT_UPPER, size=(BIG_BATCH, 6))
    seeds = np.clip(q + rng.normal(0.0, 0.1, q.shape), psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
    targets = np.stack([kin.probe_pose(row) for row in q])

    index = [0]

    def kdl_ik():
        i = index[0] = (index[0] + 1) % 200
        kin.ik_probe(targets[i], seeds[i])

    batched = BatchedPsmKinematics.from_kinematics(kin, dtype=dtype, device=device)
    sync = torch.cuda.synchronize if batched.device.type == "cuda" else None
    q_t = torch.as_tensor(q, dtype=dtype, device=batched.device)
    seeds_t = torch.as_tensor(seeds, dtype=dtype, device=batched.device)
    targets_t = torch.as_tensor(targets, dtype=dtype, device=batched.device)
    q1, seed1, target1 = q_t[:1].clone(), seeds_t[:1].clone(), targets_t[:1].clone()
    _, ok = batched.ik_probe(targets_t, seeds_t)
    figures = {
        "kdl_fk_s": _per_call(lambda: kin.probe_pose(q[0]), 2000),
        "kdl_ik_s": _per_call(kdl_ik, 200),
        "torch_fk_batch1_s": _per_call(lambda: batched.probe_pose(q1), 500, sync=sync),
        "torch_fk_batch%d_per_config_s" % BIG_BATCH:
            _per_call(lambda: batched.probe_pose(q_t), 20, sync=sync) / BIG_BATCH,
        "torch_ik_batch1_s": _per_call(lambda: batched.ik_probe(target1, seed1), 50, sync=sync),
        "torch_ik_batch%d_s" % BIG_BATCH: _per_call(lambda: batched.ik_probe(targets_t, seeds_t), 3, sync=sync),
        "torch_ik_batch%d_converged" % BIG_BATCH: float(ok.double().mean()),
    }
    print_fn("PSM kinematics (%s, %s, torch threads %d; IK seeds = targets' joints + N(0, 0.1))"
             % (batched.device, str(dtype).replace("torch.", ""), torch.get_num_threads()))
    for name, value in figures.items():
        if name.endswith("_converged"):
            print_fn("  %-36s %8.1f %%" % (name, 100.0 * value))
        else:
            print_fn("  %-36s %8.1f us" % (name, 1e6 * value))
    return figures


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    args = parser.parse_args(argv)
    run(device=args.device, dtype=getattr(torch, args.dtype))
    return 0


if __name__ == "__main__":
    sys.exit(main())
