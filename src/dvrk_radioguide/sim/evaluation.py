"""The paper's evaluation protocol: episodes of a controller in the batched simulator, scored.

For a mode and a target spread sigma, ``run_episodes`` plays ``runs`` episodes (targets from
``EpisodeSetup.draw_targets``, the same for every mode at a given seed) on a pool of
``batch_size`` simulated arms: when an arm's episode ends, the arm is reset (masked) and takes
the next episode, so the batch stays full until the last episodes.

The loop of one control cycle, for every arm of the pool::

    decision = controller.act(obs)            # sees the Observation only, never ground truth
    q, cps, info = sim.step(decision.q_setpoint)
    obs = builder.build(q, cps)               # Kalman filter etc., robot side

An episode ends when its controller is done (or declares the source localized), on a joint
tracking fault, when its Phase II has run ``max_phase2_steps`` steps (the paper's 150), or when
its Phase I has run ``max_phase1_steps`` (our cap; the whole episode in scan mode).

Two scores per episode:

- the paper's: success when the probe tip is within ``radius_mm`` (5 mm) of the source after
  some step, counting only steps taken before the episode ended (so a step after a fault never
  counts) and at most ``max_phase2_steps`` steps into Phase II. Steps by phase are those to
  the first such step;
- the honest one: the controller's own declaration (``Decision.localized``). Declared with the
  tip truly within ``radius_mm`` is a true self-stop, declared farther away a false positive.
  The tip is judged where the controller was when it declared (the pose it observed).

``success_rate`` comes with a 95 % Wilson score interval. Rates of self-stops are over all runs.
"""
import argparse
import collections
import json
import math
import os
import sys
import time

import numpy as np
import torch

from . import episodes as episodes_mod
from ..control.protocol import NOISE_NAMES
from ..control.controller import PHASE_POLICY, PHASE_SCAN
from ..control.modes import MODES, make_controller
from ..probe.cps_filter import BatchedCpsKalman
from ..control.observation import ObservationBuilder
from .simulator import BatchedSimulator, SimulatorError, default_kinematics, resolve_device, resolve_dtype

#: The paper's simulation results (Tables I and II): success rate per spread, and mean steps
#: (Phase I, Phase II) among successes; scan mode's steps are only "High" there.
PAPER_SUCCESS = {
    "scan": {30.0: 0.97, 50.0: 0.96, 70.0: 0.94},
    "drl": {30.0: 0.77, 50.0: 0.65, 70.0: 0.48},
    "hybrid": {30.0: 0.98, 50.0: 0.95, 70.0: 0.89},
}
PAPER_STEPS = {"scan": (None, None), "drl": (0, 109), "hybrid": (52, 95)}
PAPER_STEPS_TEXT = {"scan": "High", "drl": "109", "hybrid": "52 + 95"}

END_DONE, END_FAULT, END_CAP, END_REFUSED, END_NOT_RUN = 0, 1, 2, 3, -1

Z_95 = 1.959963984540054

#: What ``run_episodes`` returns: per-episode numpy arrays (targets (runs, 3) m, success, the
#: Phase I/II steps to the first hit, the declaration and the tip's distance then, why the
#: episode ended, its steps by phase, the closest approach), the control cycles the pool ran
#: and the wall time; safety_counts: the safety envelope's verdicts over all commands
#: ({'ok', 'clipped', 'refused'} -> count) or None.
EpisodeResults = collections.namedtuple(
    "EpisodeResults",
    "targets success hit_phase1 hit_phase2 declared declared_distance_mm end_reason steps "
    "phase1_steps phase2_steps min_distance_mm cycles wall_s safety_counts", defaults=(None,))


class EvaluationError(ValueError):
    """An evaluation that cannot be run as asked (e.g. a mode no controller implements)."""


def wilson_interval(successes, n, z=Z_95):
    """Wilson score interval (low, high) of a binomial proportion; (nan, nan) when n == 0."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / float(n)
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def make_mode_controller(mode, n, kinematics, noise_setting, device, factory=None):
    """``make_controller(mode, ...)``, with an ``EvaluationError`` naming the mode if it fails."""
    if mode not in MODES:
        raise EvaluationError("unknown mode %r; the modes are %s" % (mode, ", ".join(sorted(MODES))))
    factory = make_controller if factory is None else factory
    try:
        return factory(mode, n, kinematics, noise_setting.params, noise_setting.noise, config=None,
                       device=str(device))
    except Exception as exc:  # the modes module decides what it raises for a mode it lacks
        raise EvaluationError("mode %r: its controller cannot be made: %s: %s" % (mode, type(exc).__name__, exc))


def run_episodes(mode, sigma_mm, runs, seed=0, noise_setting=None, setup=None, batch_size=None,
                 device="cpu", dtype=torch.float64, progress=None, factory=None):
    """Play ``runs`` episodes of ``mode`` with targets of spread ``sigma_mm``; an EpisodeResults.

    ``progress(k)`` is called with the number of episodes that just ended.
    """
    t0 = time.perf_counter()
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    noise_setting = setup.noise_setting("paper") if noise_setting is None else noise_setting
    dtype, device = resolve_dtype(dtype), resolve_device(device)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise EvaluationError("runs must be an integer >= 1, got %r" % (runs,))
    batch = int(setup.evaluation["batch_size"] if batch_size is None else batch_size)
    if batch < 1:
        raise EvaluationError("batch_size must be >= 1, got %r" % batch_size)
    batch = min(batch, runs)

    targets = setup.draw_targets(sigma_mm, runs, seed)
    targets_t = torch.as_tensor(targets, dtype=dtype, device=device)
    kin = default_kinematics(dtype, device)
    sim = BatchedSimulator(batch, kinematics=kin, probe_params=noise_setting.params, noise=noise_setting.noise,
                           q_start=setup.start_q, seed=episodes_mod.seed_for(seed, sigma_mm, 1),
                           dtype=dtype, device=device)
    kalman = BatchedCpsKalman.from_config(batch, noise=noise_setting.noise,
                                          like=torch.zeros(batch, dtype=dtype, device=device))
    builder = ObservationBuilder(kin, kalman, dt=sim.control_period_s)
    controller = make_mode_controller(mode, batch, kin, noise_setting, device, factory)

    radius, max_p1, max_p2 = setup.radius_mm, setup.max_phase1_steps, setup.max_phase2_steps
    out = {name: np.zeros(runs, dtype=bool) for name in ("success", "declared")}
    for name in ("hit_phase1", "hit_phase2", "steps", "phase1_steps", "phase2_steps"):
        out[name] = np.zeros(runs, dtype=np.int64)
    out["end_reason"] = np.full(runs, END_NOT_RUN, dtype=np.int64)
    for name in ("declared_distance_mm", "min_distance_mm"):
        out[name] = np.full(runs, np.nan)

    def zeros(kind):
        return torch.zeros(batch, dtype=kind, device=device)

    episode = torch.arange(batch, device=device)  # episode index played by each arm, -1: idle
    next_episode = batch
    state = {"p1": zeros(torch.long), "p2": zeros(torch.long), "steps": zeros(torch.long),
             "hit": zeros(torch.bool), "hit_p1": zeros(torch.long), "hit_p2": zeros(torch.long),
             "min_d": zeros(dtype)}
    q, cps = sim.reset(targets=targets_t[:batch])
    last_d = sim.last_info["distance_mm"].clone()
    state["min_d"] = last_d.clone()
    obs = builder.reset(q, cps)
    controller.reset(obs)
    active = torch.ones(batch, dtype=torch.bool, device=device)
    cycles = 0

    while bool(active.any()):
        cycles += 1
        decision = controller.act(obs)
        stopping = active & (torch.as_tensor(decision.done, device=device)
                             | torch.as_tensor(decision.localized, device=device))
        moving = active & ~stopping
        phase = torch.as_tensor(decision.phase, device=device)
        q, cps, info = sim.step(decision.q_setpoint)
        d = info["distance_mm"]
        state["p1"] += (moving & (phase == PHASE_SCAN)).long()
        state["p2"] += (moving & (phase == PHASE_POLICY)).long()
        state["steps"] += moving.long()
        in_time = (state["p2"] <= max_p2) & (state["p1"] <= max_p1)
        new_hit = moving & ~info["fault"] & ~state["hit"] & (d <= radius) & in_time
        state["hit_p1"] = torch.where(new_hit, state["p1"], state["hit_p1"])
        state["hit_p2"] = torch.where(new_hit, state["p2"], state["hit_p2"])
        state["hit"] = state["hit"] | new_hit
        state["min_d"] = torch.where(moving, torch.minimum(state["min_d"], d), state["min_d"])
        faulted = moving & info["fault"]
        capped = moving & ~faulted & ((state["p2"] >= max_p2) | (state["p1"] >= max_p1))
        obs = builder.build(q, cps)
        ended = stopping | faulted | capped
        if bool(ended.any()):
            slots = torch.nonzero(ended).flatten()
            ep = episode[slots].cpu().numpy()
            get = lambda t: t[slots].cpu().numpy()  # noqa: E731
            out["success"][ep] = get(state["hit"])
            out["hit_phase1"][ep] = get(state["hit_p1"])
            out["hit_phase2"][ep] = get(state["hit_p2"])
            out["steps"][ep] = get(state["steps"])
            out["phase1_steps"][ep] = get(state["p1"])
            out["phase2_steps"][ep] = get(state["p2"])
            out["min_distance_mm"][ep] = get(state["min_d"])
            declared = get(stopping & torch.as_tensor(decision.localized, device=device))
            out["declared"][ep] = declared
            out["declared_distance_mm"][ep] = np.where(declared, get(last_d), np.nan)
            refused = getattr(controller, "refused", None)
            refused = get(refused) if refused is not None else np.zeros(len(ep), dtype=bool)
            out["end_reason"][ep] = np.where(get(stopping), np.where(refused, END_REFUSED, END_DONE),
                                             np.where(get(faulted), END_FAULT, END_CAP))
            if progress is not None:
                progress(len(ep))
            # Refill the ended arms with the next episodes; idle the rest.
            count = min(len(ep), runs - next_episode)
            refill = torch.zeros(batch, dtype=torch.bool, device=device)
            if count > 0:
                refill[slots[:count]] = True
                episode[slots[:count]] = torch.arange(next_episode, next_episode + count, device=device)
                next_episode += count
            idle = slots[count:]
            active[idle] = False
            episode[idle] = -1
            if count > 0:
                new_targets = sim.target.clone()
                new_targets[refill] = targets_t[episode[refill]]
                q, cps = sim.reset(mask=refill, targets=new_targets)
                obs = builder.reset(q, cps, mask=refill)
                controller.reset(obs, mask=refill)
                for name in ("p1", "p2", "steps", "hit_p1", "hit_p2"):
                    state[name] = torch.where(refill, torch.zeros_like(state[name]), state[name])
                state["hit"] = state["hit"] & ~refill
                d = sim.last_info["distance_mm"]
                state["min_d"] = torch.where(refill, d, state["min_d"])
        last_d = d.clone()
    envelope = getattr(controller, "envelope", None)
    counts = dict(envelope.counts) if envelope is not None else None
    return EpisodeResults(targets=targets, cycles=cycles, wall_s=time.perf_counter() - t0, safety_counts=counts,
                          **out)


def _mean_or_none(values):
    return float(np.mean(values)) if len(values) else None


def score(results, mode, sigma_mm, radius_mm=5.0):
    """The summary row of one (mode, spread) from ``run_episodes``' results."""
    runs = len(results.success)
    successes = int(results.success.sum())
    low, high = wilson_interval(successes, runs)
    true_stop = results.declared & (results.declared_distance_mm <= radius_mm)
    false_stop = results.declared & ~true_stop
    ok = results.success
    return {
        "mode": mode, "sigma_mm": float(sigma_mm), "runs": runs, "successes": successes,
        "success_rate": successes / float(runs), "ci_low": low, "ci_high": high,
        "phase1_steps_mean": _mean_or_none(results.hit_phase1[ok]),
        "phase2_steps_mean": _mean_or_none(results.hit_phase2[ok]),
        "selfstop_true": int(true_stop.sum()), "selfstop_false": int(false_stop.sum()),
        "selfstop_true_rate": float(true_stop.mean()), "selfstop_false_rate": float(false_stop.mean()),
        "selfstop_steps_mean": _mean_or_none(results.steps[true_stop]),
        "fault_rate": float((results.end_reason == END_FAULT).mean()),
        "cap_rate": float((results.end_reason == END_CAP).mean()),
        "refused_rate": float((results.end_reason == END_REFUSED).mean()),
        "safety_counts": results.safety_counts,
        "steps_mean": float(results.steps.mean()),
        "min_distance_mm_median": float(np.median(results.min_distance_mm)),
        "paper_success_rate": PAPER_SUCCESS.get(mode, {}).get(float(sigma_mm)),
        "paper_phase1_steps": PAPER_STEPS.get(mode, (None, None))[0],
        "paper_phase2_steps": PAPER_STEPS.get(mode, (None, None))[1],
        "cycles": results.cycles, "wall_s": results.wall_s,
    }


def evaluate(mode, sigma_mm, runs, seed=0, noise="paper", activity_scale=None, background_scale=None,
             dwell_s=None, setup=None, batch_size=None, device="cpu", dtype=None, progress=None, factory=None,
             sigma_abs=None, sigma_rel=None):
    """One result row (dict) of the tables: ``run_episodes`` + ``score`` + the set-up stated."""
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    setting = setup.noise_setting(noise, activity_scale, background_scale, dwell_s, sigma_abs, sigma_rel)
    dtype = setup.evaluation["dtype"] if dtype is None else dtype
    batch = setup.evaluation["batch_size"] if batch_size is None else batch_size
    results = run_episodes(mode, sigma_mm, runs, seed, setting, setup, batch, device, dtype, progress, factory)
    row = score(results, mode, sigma_mm, setup.radius_mm)
    row.update({
        "noise": noise, "noise_description": setting.noise.describe(),
        "activity_scale": setting.activity_scale, "background_scale": setting.background_scale,
        "dwell_s": setting.dwell_s, "r_mm": setting.params.r_mm, "seed": seed,
        "sigma_abs": setting.noise.sigma_abs if noise == "paper" else None,
        "sigma_rel": setting.noise.sigma_rel if noise == "paper" else None,
        "radius_mm": setup.radius_mm, "max_phase1_steps": setup.max_phase1_steps,
        "max_phase2_steps": setup.max_phase2_steps, "batch_size": min(int(batch), runs),
        "dtype": str(resolve_dtype(dtype)).replace("torch.", ""), "device": str(device),
    })
    return row, results


# -- reporting ------------------------------------------------------------------------------------

def _fmt(value, spec="%.1f"):
    return "-" if value is None else spec % value


def _clipped_text(counts):
    """Share of all commands the safety envelope clipped (or '-' without an envelope)."""
    if not counts:
        return "-"
    total = sum(counts.values())
    return "%.4f" % (counts.get("clipped", 0) / float(total)) if total else "-"


def format_table(rows):
    """The results as a Markdown table like the paper's Tables I and II, with its numbers beside."""
    lines = [
        "| mode | sigma (mm) | runs | success [95% CI] | paper | phase I steps | phase II steps | paper steps "
        "| self-stop true | self-stop false | faults | capped | refused | clipped cmds |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = r.get("paper_success_rate")
        lines.append("| %s | %g | %d | %.3f [%.3f, %.3f] | %s | %s | %s | %s | %.3f | %.3f | %.3f | %.3f | %s | %s |"
                     % (r["mode"], r["sigma_mm"], r["runs"], r["success_rate"], r["ci_low"], r["ci_high"],
                        "-" if paper is None else "%.2f" % paper, _fmt(r["phase1_steps_mean"]),
                        _fmt(r["phase2_steps_mean"]), PAPER_STEPS_TEXT.get(r["mode"], "-"), r["selfstop_true_rate"],
                        r["selfstop_false_rate"], r["fault_rate"], r["cap_rate"], _fmt(r.get("refused_rate"), "%.3f"),
                        _clipped_text(r.get("safety_counts"))))
    return "\n".join(lines)


def describe_setup(rows, setup):
    """The lines stating what the numbers were measured with."""
    if not rows:
        return ""
    r = rows[0]
    return "\n".join([
        "Noise: %s (%s); activity_scale %g, background_scale %g, dwell %g s, r = %g mm."
        % (r["noise"], r["noise_description"], r["activity_scale"], r["background_scale"], r["dwell_s"], r["r_mm"]),
        "Success (paper's metric): probe tip within %g mm of the source at any step, at most %d steps after "
        "Phase I; Phase I capped at %d steps. Steps are means over the successes, to the first such step."
        % (r["radius_mm"], r["max_phase2_steps"], r["max_phase1_steps"]),
        "Self-stop: the controller's own 'localized' declaration, true if the tip is then within %g mm, "
        "false otherwise; rates over all runs. Faults: joint tracking faults; capped: step cap reached; "
        "refused: stopped by the safety envelope (config/safety.yaml); clipped cmds: share of all commands "
        "it shortened."
        % r["radius_mm"],
        "Targets: nominal %s mm from the start tip, isotropic normal spread sigma, seed %d; simulator %s on %s, "
        "%d arms stepped together." % (
            "%g" % setup.sections["target"]["distance_mm"], r["seed"], r["dtype"], r["device"], r["batch_size"]),
    ])


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_results(rows, per_episode, out_dir, setup):
    """DIR/results.json, DIR/results.md and one CSV of per-episode outcomes per (mode, spread)."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "results.json"), "w") as stream:
        json.dump([{k: _json_safe(v) for k, v in row.items()} for row in rows], stream, indent=2)
        stream.write("\n")
    with open(os.path.join(out_dir, "results.md"), "w") as stream:
        stream.write("# Evaluation results\n\n" + format_table(rows) + "\n\n" + describe_setup(rows, setup) + "\n")
    for (mode, sigma), res in per_episode.items():
        path = os.path.join(out_dir, "episodes_%s_sigma%g.csv" % (mode, sigma))
        with open(path, "w") as stream:
            stream.write("episode,target_x,target_y,target_z,success,hit_phase1,hit_phase2,declared,"
                         "declared_distance_mm,end_reason,steps,phase1_steps,phase2_steps,min_distance_mm\n")
            for i in range(len(res.success)):
                stream.write("%d,%.6f,%.6f,%.6f,%d,%d,%d,%d,%s,%s,%d,%d,%d,%.3f\n" % (
                    i, res.targets[i, 0], res.targets[i, 1], res.targets[i, 2], res.success[i],
                    res.hit_phase1[i], res.hit_phase2[i], res.declared[i],
                    "" if np.isnan(res.declared_distance_mm[i]) else "%.3f" % res.declared_distance_mm[i],
                    {END_DONE: "done", END_FAULT: "fault", END_CAP: "cap", END_REFUSED: "refused"}.get(int(res.end_reason[i]), "not_run"),
                    res.steps[i], res.phase1_steps[i], res.phase2_steps[i], res.min_distance_mm[i]))


# -- command line ---------------------------------------------------------------------------------

def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError("expected a positive integer, got %r" % text)
    if value < 1:
        raise argparse.ArgumentTypeError("expected a positive integer, got %r" % text)
    return value


def _number(low, strict, what):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError("expected a number (%s), got %r" % (what, text))
        if not math.isfinite(value) or value < low or (strict and value == low):
            raise argparse.ArgumentTypeError("%s must be %s %g, got %r" % (what, ">" if strict else ">=", low, text))
        return value
    return parse


def _seed(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError("expected an integer seed >= 0, got %r" % text)
    if value < 0:
        raise argparse.ArgumentTypeError("expected an integer seed >= 0, got %r" % text)
    return value


def build_parser(setup=None):
    ev = (setup.evaluation if setup is not None else
          {"runs": 3200, "seed": 0, "batch_size": 64, "dtype": "float64"})
    sigmas = list(setup.sigmas_mm) if setup is not None else [30.0, 50.0, 70.0]
    parser = argparse.ArgumentParser(
        prog="evaluate.py",
        description="Evaluate localisation modes in the batched simulator with the paper's protocol "
                    "(config/episodes.yaml, docs/episodes.md).")
    parser.add_argument("--mode", nargs="+", choices=sorted(MODES), default=["scan"], help="modes to evaluate")
    parser.add_argument("--sigma-mm", nargs="+", type=_number(0.0, False, "--sigma-mm"), default=sigmas,
                        help="target spreads (standard deviation, mm); default %s" % sigmas)
    parser.add_argument("--runs", type=_positive_int, default=ev["runs"], help="episodes per mode and spread")
    parser.add_argument("--seed", type=_seed, default=ev["seed"], help="seed of targets and noise")
    parser.add_argument("--noise", choices=NOISE_NAMES, default="paper",
                        help="paper: the paper-like low noise; poisson: counting statistics")
    parser.add_argument("--activity-scale", type=_number(0.0, False, "--activity-scale"), default=None,
                        help="source activity relative to the paper's calibration source")
    parser.add_argument("--background-scale", type=_number(0.0, False, "--background-scale"), default=None)
    parser.add_argument("--dwell-s", type=_number(0.0, True, "--dwell-s"), default=None,
                        help="counting time per reading (s)")
    parser.add_argument("--sigma-abs", type=_number(0.0, False, "--sigma-abs"), default=None,
                        help="paper noise: absolute Gaussian sd in cps (default config/probe.yaml)")
    parser.add_argument("--sigma-rel", type=_number(0.0, False, "--sigma-rel"), default=None,
                        help="paper noise: relative Gaussian sd, fraction of the rate")
    parser.add_argument("--out", default=os.path.join("results", "evaluation"), help="output directory")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--batch-size", type=_positive_int, default=ev["batch_size"],
                        help="arms simulated together")
    parser.add_argument("--dtype", choices=("float64", "float32"), default=ev["dtype"])
    parser.add_argument("--threads", type=_positive_int, default=1,
                        help="torch CPU threads (1: on a shared 2-core machine 2 threads were 5x slower)")
    parser.add_argument("--config", default=None, help="episodes config (default config/episodes.yaml)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv=None, print_fn=print):
    """The ``scripts/evaluate.py`` command line; returns the result rows."""
    argv = sys.argv[1:] if argv is None else argv
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=None)
    known, _ = pre.parse_known_args(argv)
    parser = build_parser()
    try:
        setup = episodes_mod.EpisodeSetup.from_config(known.config)
    except (ValueError, OSError) as exc:
        parser.error("--config: %s" % exc)
    parser = build_parser(setup)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)
        setting = setup.noise_setting(args.noise, args.activity_scale, args.background_scale, args.dwell_s,
                                      args.sigma_abs, args.sigma_rel)
    except (SimulatorError, ValueError) as exc:
        parser.error(str(exc))
    modes = list(dict.fromkeys(args.mode))
    kin = default_kinematics(args.dtype, device)
    for mode in modes:  # fail early, before any long run, for a mode that is not there yet
        try:
            make_mode_controller(mode, 1, kin, setting, device)
        except EvaluationError as exc:
            parser.error("--mode: %s" % exc)
    sigmas = list(dict.fromkeys(args.sigma_mm))
    total = len(modes) * len(sigmas) * args.runs
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="episode", file=sys.stderr, dynamic_ncols=True)
    rows, per_episode = [], {}
    try:
        for mode in modes:
            for sigma in sigmas:
                if bar is not None:
                    bar.set_description("%s sigma=%g mm" % (mode, sigma))
                row, res = evaluate(mode, sigma, args.runs, args.seed, args.noise, args.activity_scale,
                                    args.background_scale, args.dwell_s, setup, args.batch_size, device,
                                    args.dtype, progress=bar.update if bar is not None else None,
                                    sigma_abs=args.sigma_abs, sigma_rel=args.sigma_rel)
                rows.append(row)
                per_episode[(mode, sigma)] = res
    finally:
        if bar is not None:
            bar.close()
    write_results(rows, per_episode, args.out, setup)
    print_fn(format_table(rows))
    print_fn("")
    print_fn(describe_setup(rows, setup))
    print_fn("Wrote %s and %s" % (os.path.join(args.out, "results.json"), os.path.join(args.out, "results.md")))
    return rows
