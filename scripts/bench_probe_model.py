#!/usr/bin/env python3
"""Speed of the probe model and the CPS Kalman filter (figures for docs/probe_model.md).

Prints probe-model evaluations per second for a batch of 4096 probe poses (numpy float64, torch
float32 on CPU, and on CUDA when there is one), the time of one Kalman update (filterpy single
stream; batched numpy/torch over 4096 streams) and, for the record, how well the default filter
smooths a Poisson 5 -> 20 cps step. ``run(print_fn=print)`` returns the figures as a dict.
"""
import os
import sys
import time

try:
    import dvrk_radioguide  # noqa: F401
except ImportError:  # run from a checkout without the package on the path
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

import numpy as np

from dvrk_radioguide.probe.counting_noise import NoiseModel
from dvrk_radioguide.probe.cps_filter import BatchedCpsKalman, CpsKalmanFilter, MeasurementVariance
from dvrk_radioguide.probe.probe_model import ProbeParams, expected_cps

BATCH = 4096


def _per_second(fn, min_time=0.5, sync=None):
    """Calls per second of ``fn`` (after a warm-up), timed over at least ``min_time`` s."""
    fn()
    if sync:
        sync()
    calls, start = 0, time.perf_counter()
    while True:
        for _ in range(10):
            fn()
        calls += 10
        if sync:
            sync()
        elapsed = time.perf_counter() - start
        if elapsed >= min_time:
            return calls / elapsed


def _poses(rng, n):
    tip = rng.uniform(-0.05, 0.05, (n, 3))
    axis = rng.normal(size=(n, 3))
    source = rng.uniform(-0.05, 0.05, (n, 3))
    return tip, axis, source


def _step_quality(q=2.0, dwell_s=0.1, streams=2000, steps=200, seed=0):
    noise = NoiseModel("poisson", dwell_s=dwell_s)
    truth = np.r_[np.full(steps, 5.0), np.full(steps, 20.0)]
    z, _ = noise.sample(np.tile(truth, (streams, 1)), np.random.default_rng(seed))
    kf = BatchedCpsKalman(streams, q, MeasurementVariance(noise=noise, rate_floor=1.0))
    out = np.stack([kf.update(z[:, k]).copy() for k in range(2 * steps)], axis=1)
    skip = 40
    res = {}
    for name, part in (("5cps", slice(skip, steps)), ("20cps", slice(steps + skip, 2 * steps))):
        raw = np.sqrt(np.mean((z[:, part] - truth[part]) ** 2))
        filt = np.sqrt(np.mean((out[:, part] - truth[part]) ** 2))
        res["rmse_ratio_" + name] = filt / raw
        res["bias_" + name] = float(np.mean(out[:, part] - truth[part]))
    mean = out[:, steps:].mean(axis=0)
    res["steps_to_10pct"] = int(np.argmax(np.abs(mean - 20.0) <= 2.0))
    return res


def run(print_fn=print):
    rng = np.random.default_rng(0)
    params = ProbeParams()
    tip, axis, source = _poses(rng, BATCH)
    out = {"batch": BATCH}

    rate = _per_second(lambda: expected_cps(tip, axis, source, params))
    out["numpy_evals_per_s"] = rate * BATCH
    rate = _per_second(lambda: expected_cps(tip, axis, source, params, validate=False))
    out["numpy_evals_per_s_unchecked"] = rate * BATCH

    try:
        import torch
    except ImportError:
        torch = None
    devices = []
    if torch is not None:
        devices.append("cpu")
        if torch.cuda.is_available():
            devices.append("cuda")
    for dev in devices:
        t = [torch.as_tensor(a, dtype=torch.float32, device=dev) for a in (tip, axis, source)]
        sync = torch.cuda.synchronize if dev == "cuda" else None
        for checked in (True, False):
            rate = _per_second(lambda: expected_cps(t[0], t[1], t[2], params, validate=checked), sync=sync)
            out["torch_%s_f32_evals_per_s%s" % (dev, "" if checked else "_unchecked")] = rate * BATCH
    if torch is not None and torch.get_num_threads() > 1:
        # Intra-op threads can cost more than they bring on a batch this small (see the docs).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            t = [torch.as_tensor(a, dtype=torch.float32) for a in (tip, axis, source)]
            rate = _per_second(lambda: expected_cps(t[0], t[1], t[2], params))
            out["torch_cpu_f32_1thread_evals_per_s"] = rate * BATCH
        finally:
            torch.set_num_threads(threads)
        out["torch_cpu_threads"] = threads

    noise = NoiseModel("poisson", dwell_s=0.1)
    single = CpsKalmanFilter(2.0, MeasurementVariance(noise=noise))
    readings = iter(np.random.default_rng(1).poisson(1.0, 10 ** 7) * 10.0)
    out["filterpy_update_us"] = 1e6 / _per_second(lambda: single.update(next(readings)))
    z = np.random.default_rng(2).poisson(1.0, BATCH) * 10.0
    batched = BatchedCpsKalman(BATCH, 2.0, MeasurementVariance(noise=noise))
    out["batched_numpy_update_us"] = 1e6 / _per_second(lambda: batched.update(z))
    for dev in devices:
        zt = torch.as_tensor(z, dtype=torch.float32, device=dev)
        bt = BatchedCpsKalman(BATCH, 2.0, MeasurementVariance(noise=noise), like=zt)
        sync = torch.cuda.synchronize if dev == "cuda" else None
        for checked in (True, False):
            rate = _per_second(lambda: bt.update(zt, check=checked), sync=sync)
            out["batched_torch_%s_update_us%s" % (dev, "" if checked else "_unchecked")] = 1e6 / rate

    out.update(_step_quality())

    print_fn("probe model, batch of %d poses (expected_cps incl. geometry):" % BATCH)
    if "torch_cpu_threads" in out:
        print_fn("  (torch CPU with %d intra-op threads unless marked 1thread)" % out["torch_cpu_threads"])
    for key in sorted(k for k in out if k.endswith("evals_per_s") or k.endswith("evals_per_s_unchecked")):
        print_fn("  %-40s %12.3g evals/s" % (key, out[key]))
    print_fn("Kalman update (batched: %d streams at once):" % BATCH)
    for key in sorted(k for k in out if "update_us" in k):
        print_fn("  %-40s %12.1f us" % (key, out[key]))
    print_fn("default filter (q=2) on Poisson readings, 0.1 s dwell, 2000 seeded streams:")
    print_fn("  filtered/raw RMSE at 5 cps %.3f, at 20 cps %.3f; mean bias %+.2f / %+.2f cps; "
             "mean within 10%% of 20 cps %d steps after the step"
             % (out["rmse_ratio_5cps"], out["rmse_ratio_20cps"], out["bias_5cps"], out["bias_20cps"],
                out["steps_to_10pct"]))
    return out


def main():
    run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
