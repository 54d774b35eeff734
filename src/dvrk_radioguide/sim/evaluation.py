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
from ..control.modes import BUDGETED_MODES, MODES, controller_config, make_controller
from ..probe.cps_filter import BatchedCpsKalman
from ..control.observation import ObservationBuilder
from .simulator import BatchedSimulator, SimulatorError, default_kinematics, resolve_device, resolve_dtype

#: Modes judged by probe time alone (their class says ``budgeted``): no phase step caps, the
#: episode ends at the time budget (default: the protocol's ``success.budget_steps``;
#: ``--time-budget-s`` overrides it). The paper's modes keep the paper's step rule.
TIME_BUDGET_MODES = BUDGETED_MODES

#: Probe times (s) of the anytime tables: success by then.
ANYTIME_S = (30.0, 60.0, 120.0, 300.0)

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
#: hit_steps: all steps (both phases) to the first hit; control_period_s: one step's probe time;
#: time_budget_s: the budget the episodes ran under (None: the paper's step rule alone).
EpisodeResults = collections.namedtuple(
    "EpisodeResults",
    "targets success hit_phase1 hit_phase2 declared declared_distance_mm end_reason steps "
    "phase1_steps phase2_steps min_distance_mm cycles wall_s safety_counts hit_steps control_period_s "
    "time_budget_s", defaults=(None, None, 0.1, None))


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


def difference_interval(s1, n1, s2, n2, z=Z_95):
    """95 % interval (low, high) of the difference p1 - p2 of two independent binomial
    proportions: Newcombe's hybrid score interval (1998, method 10), built from each rate's Wilson
    interval. Unlike asking whether one rate lies in the other's interval, it allows for both
    samples' noise (8 of 8 against 7 of 8 is no evidence of a difference, yet 1.0 lies outside
    the Wilson interval of 7 of 8). (nan, nan) when either n is 0."""
    if n1 <= 0 or n2 <= 0:
        return float("nan"), float("nan")
    p1, p2 = s1 / float(n1), s2 / float(n2)
    l1, u1 = wilson_interval(s1, n1, z)
    l2, u2 = wilson_interval(s2, n2, z)
    d = p1 - p2
    return d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def mcnemar_exact_p(only_first, only_second):
    """Two-sided exact McNemar p-value for paired outcomes: of the pairs whose outcomes differ,
    ``only_first`` succeeded in the first sample only and ``only_second`` in the second only; under
    no difference each discordant pair goes either way with probability 1/2."""
    n, k = int(only_first) + int(only_second), min(int(only_first), int(only_second))
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n)


def controller_config_for(mode, prior_sigma_mm=None):
    """The controller config of an evaluation: config/controller.yaml (None), or for a mode of
    ``TIME_BUDGET_MODES`` with its position prior one Gaussian of sd ``prior_sigma_mm`` (the cell's
    target spread when the evaluation matches the prior to it: the targets' own law, which a scale
    mixture is not); the paper's modes have no prior."""
    if prior_sigma_mm is None or mode not in TIME_BUDGET_MODES:
        return None
    cfg = {name: dict(section) for name, section in controller_config(None).items()}
    cfg["bayes_prior"]["sigma_mm"] = float(prior_sigma_mm)
    cfg["bayes_prior"]["sigma_scales"] = [1.0]
    return cfg


def make_mode_controller(mode, n, kinematics, noise_setting, device, factory=None, config=None):
    """``make_controller(mode, ...)``, with an ``EvaluationError`` naming the mode if it fails."""
    if mode not in MODES:
        raise EvaluationError("unknown mode %r; the modes are %s" % (mode, ", ".join(sorted(MODES))))
    factory = make_controller if factory is None else factory
    try:
        return factory(mode, n, kinematics, noise_setting.params, noise_setting.noise, config=config,
                       device=str(device))
    except Exception as exc:  # the modes module decides what it raises for a mode it lacks
        raise EvaluationError("mode %r: its controller cannot be made: %s: %s" % (mode, type(exc).__name__, exc))


def time_budget_for(mode, time_budget_s=None, setup=None, control_period_s=0.1):
    """The probe-time budget (s) a mode's episodes run under: the one given, else for a mode of
    ``TIME_BUDGET_MODES`` the protocol's ``budget_steps`` x the control period, else None (the
    paper's step rule alone)."""
    if time_budget_s is not None:
        return float(time_budget_s)
    if mode not in TIME_BUDGET_MODES:
        return None
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    return setup.budget_steps * float(control_period_s)


def step_caps_for(mode, setup, time_budget_s=None, control_period_s=0.1):
    """How an episode of ``mode`` is cut and scored: (Phase I cap, Phase II cap, total steps or
    None, budget s or None). A mode of ``TIME_BUDGET_MODES`` has no phase caps, only the budget;
    the paper's modes keep their phase caps, and a given ``time_budget_s`` adds a total cap. Shared
    with the ROS-stack evaluation, which must cut and score its runs the same way."""
    budget_s = time_budget_for(mode, time_budget_s, setup, control_period_s)
    max_steps = None if budget_s is None else int(round(budget_s / control_period_s))
    return setup.step_caps(mode in TIME_BUDGET_MODES, max_steps) + (budget_s,)


def run_episodes(mode, sigma_mm, runs, seed=0, noise_setting=None, setup=None, batch_size=None,
                 device="cpu", dtype=torch.float64, progress=None, factory=None, time_budget_s=None,
                 prior_sigma_mm=None):
    """Play ``runs`` episodes of ``mode`` with targets of spread ``sigma_mm``; an EpisodeResults.

    ``prior_sigma_mm``: the Bayesian modes' prior sd of the position (None: config/controller.yaml's).
    ``progress(k)`` is called with the number of episodes that just ended. ``time_budget_s``:
    episodes also end after this much probe time (steps x control period), and a hit after it
    does not count; for the ``TIME_BUDGET_MODES`` it replaces the phase step caps (default there:
    their budget).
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
    controller = make_mode_controller(mode, batch, kin, noise_setting, device, factory,
                                      config=controller_config_for(mode, prior_sigma_mm))

    radius = setup.radius_mm
    max_p1, max_p2, max_steps, budget_s = step_caps_for(mode, setup, time_budget_s, sim.control_period_s)
    out = {name: np.zeros(runs, dtype=bool) for name in ("success", "declared")}
    for name in ("hit_phase1", "hit_phase2", "hit_steps", "steps", "phase1_steps", "phase2_steps"):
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
             "hit_steps": zeros(torch.long),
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
        if max_steps is not None:
            in_time = in_time & (state["steps"] <= max_steps)
        new_hit = moving & ~info["fault"] & ~state["hit"] & (d <= radius) & in_time
        state["hit_p1"] = torch.where(new_hit, state["p1"], state["hit_p1"])
        state["hit_p2"] = torch.where(new_hit, state["p2"], state["hit_p2"])
        state["hit_steps"] = torch.where(new_hit, state["steps"], state["hit_steps"])
        state["hit"] = state["hit"] | new_hit
        state["min_d"] = torch.where(moving, torch.minimum(state["min_d"], d), state["min_d"])
        faulted = moving & info["fault"]
        capped = moving & ~faulted & ((state["p2"] >= max_p2) | (state["p1"] >= max_p1))
        if max_steps is not None:
            capped = capped | (moving & ~faulted & (state["steps"] >= max_steps))
        obs = builder.build(q, cps)
        ended = stopping | faulted | capped
        if bool(ended.any()):
            slots = torch.nonzero(ended).flatten()
            ep = episode[slots].cpu().numpy()
            get = lambda t: t[slots].cpu().numpy()  # noqa: E731
            out["success"][ep] = get(state["hit"])
            out["hit_phase1"][ep] = get(state["hit_p1"])
            out["hit_phase2"][ep] = get(state["hit_p2"])
            out["hit_steps"][ep] = get(state["hit_steps"])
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
                for name in ("p1", "p2", "steps", "hit_p1", "hit_p2", "hit_steps"):
                    state[name] = torch.where(refill, torch.zeros_like(state[name]), state[name])
                state["hit"] = state["hit"] & ~refill
                d = sim.last_info["distance_mm"]
                state["min_d"] = torch.where(refill, d, state["min_d"])
        last_d = d.clone()
    envelope = getattr(controller, "envelope", None)
    counts = dict(envelope.counts) if envelope is not None else None
    return EpisodeResults(targets=targets, cycles=cycles, wall_s=time.perf_counter() - t0, safety_counts=counts,
                          control_period_s=sim.control_period_s, time_budget_s=budget_s, **out)


def _mean_or_none(values):
    return float(np.mean(values)) if len(values) else None


def hit_times_s(results):
    """Probe time (s) of each episode's first hit (steps of both phases x the control period);
    inf where the episode did not succeed."""
    steps = results.hit_steps
    if steps is None:  # results built elsewhere (e.g. through ROS): the phases' steps to the hit
        steps = results.hit_phase1 + results.hit_phase2
    dt = results.control_period_s if results.control_period_s is not None else 0.1
    return np.where(results.success, np.asarray(steps, dtype=float) * dt, np.inf)


def anytime(results, times_s=ANYTIME_S):
    """The anytime figures of one cell: success by each probe time (with 95 % Wilson intervals),
    the median probe time to success over the successes, and t50, the time by which half of all
    runs had succeeded (None when fewer did)."""
    return anytime_of_hits(hit_times_s(results), times_s)


def anytime_of_hits(t, times_s=ANYTIME_S):
    """``anytime`` of the runs' first-hit probe times ``t`` (s; inf where a run did not succeed)."""
    t = np.asarray(t, dtype=float)
    runs = len(t)
    # a hit at exactly t counts as by t (steps x 0.1 s is not exact in binary)
    by = {}
    ci = {}
    for limit in times_s:
        k = int((t <= limit + 1e-9).sum())
        by["%g" % limit] = k / float(runs)
        ci["%g" % limit] = list(wilson_interval(k, runs))
    ok = t[np.isfinite(t)]
    # the smallest time by which at least half of all runs had succeeded
    half = int(math.ceil(0.5 * runs))
    t50 = float(np.sort(t)[half - 1]) if runs and len(ok) >= half else None
    return {"success_by_s": by, "success_by_s_ci": ci,
            "median_time_to_success_s": float(np.median(ok)) if len(ok) else None, "t50_s": t50}


def success_curve(results, times_s):
    """Share of the runs (array) that succeeded by each probe time of ``times_s``."""
    t = hit_times_s(results)
    return np.array([(t <= x + 1e-9).mean() for x in times_s])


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
        "time_budget_s": results.time_budget_s,
        "paper_success_rate": PAPER_SUCCESS.get(mode, {}).get(float(sigma_mm)),
        "paper_phase1_steps": PAPER_STEPS.get(mode, (None, None))[0],
        "paper_phase2_steps": PAPER_STEPS.get(mode, (None, None))[1],
        "cycles": results.cycles, "wall_s": results.wall_s,
        **anytime(results),
    }


def evaluate(mode, sigma_mm, runs, seed=0, noise="paper", activity_scale=None, background_scale=None,
             dwell_s=None, setup=None, batch_size=None, device="cpu", dtype=None, progress=None, factory=None,
             sigma_abs=None, sigma_rel=None, time_budget_s=None, prior_sigma_mm=None):
    """One result row (dict) of the tables: ``run_episodes`` + ``score`` + the set-up stated.
    ``prior_sigma_mm``: as ``run_episodes`` (``"spread"``: the cell's ``sigma_mm``)."""
    if prior_sigma_mm == "spread":
        prior_sigma_mm = sigma_mm
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    setting = setup.noise_setting(noise, activity_scale, background_scale, dwell_s, sigma_abs, sigma_rel)
    dtype = setup.evaluation["dtype"] if dtype is None else dtype
    batch = setup.evaluation["batch_size"] if batch_size is None else batch_size
    results = run_episodes(mode, sigma_mm, runs, seed, setting, setup, batch, device, dtype, progress, factory,
                           time_budget_s=time_budget_s, prior_sigma_mm=prior_sigma_mm)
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
    if mode in TIME_BUDGET_MODES:
        prior = (controller_config_for(mode, prior_sigma_mm) or controller_config(None))["bayes_prior"]
        row["prior_sigma_mm"] = float(prior["sigma_mm"])
        row["prior_sigma_scales"] = [float(v) for v in prior["sigma_scales"]]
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
    ] + ["Rows with a budget: the episode ends after that much probe time (0.1 s per reading); a mode in %s "
         "has no phase step caps, only the budget. Success by t s: the tip first within %g mm by then."
         % (", ".join(sorted(TIME_BUDGET_MODES)), r["radius_mm"])
         for _ in [0] if any(row.get("time_budget_s") is not None for row in rows)]
      + ["Prior of the Bayesian modes: the nominal target, sigma %s mm (%s)%s." % (
          ", ".join(sorted({"%g" % row["prior_sigma_mm"] for row in rows if "prior_sigma_mm" in row})),
          "the cell's spread" if all(row["prior_sigma_mm"] == row["sigma_mm"]
                                     and _one_gaussian(row.get("prior_sigma_scales"))
                                     for row in rows if "prior_sigma_mm" in row) else "as given",
          "".join(sorted({_describe_scales(row.get("prior_sigma_scales")) for row in rows
                          if "prior_sigma_mm" in row})))
         for _ in [0] if any("prior_sigma_mm" in row for row in rows)])


def _one_gaussian(scales):
    """Whether a results row's position prior is one Gaussian (rows from before the mixture
    carry no scales)."""
    return not scales or list(scales) == [1.0]


def _describe_scales(scales):
    """How a results row's position prior is shaped: one Gaussian, or the scale mixture's sds."""
    if _one_gaussian(scales):
        return ", one Gaussian of that sd"
    return ", an equal-weight mixture of Gaussians of sd sigma x %s" % ", ".join("%g" % v for v in scales)


def format_anytime_table(rows):
    """The anytime table: success by each probe time (95 % Wilson interval), the median probe time
    to success over the successes, t50 (half of all runs succeeded by then) and self-stops."""
    times = ["%g" % t for t in ANYTIME_S]
    head = "| mode | sigma (mm) | runs | budget (s) | " + " | ".join("by %s s" % t for t in times) + \
        " | median to success (s) | t50 (s) | self-stop true / false |"
    lines = [head, "|" + "---|" * (7 + len(times))]
    for r in rows:
        by, ci = r.get("success_by_s", {}), r.get("success_by_s_ci", {})
        cells = ["%.3f [%.3f, %.3f]" % (by[t], ci[t][0], ci[t][1]) if t in by else "-" for t in times]
        budget = r.get("time_budget_s")
        lines.append("| %s | %g | %d | %s | %s | %s | %s | %.3f / %.3f |" % (
            r["mode"], r["sigma_mm"], r["runs"], "steps" if budget is None else "%g" % budget, " | ".join(cells),
            _fmt(r.get("median_time_to_success_s")), _fmt(r.get("t50_s")), r["selfstop_true_rate"],
            r["selfstop_false_rate"]))
    return "\n".join(lines)


def plot_success_curves(per_episode, out_dir, times_s=None):
    """DIR/success_vs_time_<mode>.png: the share of runs that succeeded by each probe time, one
    curve per spread. Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    paths = []
    modes = list(dict.fromkeys(mode for mode, _ in per_episode))
    for mode in modes:
        cells = [(sigma, res) for (m, sigma), res in per_episode.items() if m == mode]
        horizon = max([res.time_budget_s or 0.0 for _, res in cells] +
                      [float(np.max(np.where(np.isfinite(hit_times_s(res)), hit_times_s(res), 0.0))) for _, res in cells]
                      + [ANYTIME_S[-1]])
        grid = np.linspace(0.0, horizon, 601) if times_s is None else np.asarray(times_s, dtype=float)
        fig, ax = plt.subplots(figsize=(6.0, 4.0))
        for sigma, res in cells:
            ax.plot(grid, success_curve(res, grid), label="sigma %g mm (%d runs)" % (sigma, len(res.success)))
        for t in ANYTIME_S:
            ax.axvline(t, color="0.85", lw=0.8, zorder=0)
        ax.set_xlabel("probe time (s), 0.1 s per reading")
        ax.set_ylabel("success (tip within 5 mm) by then")
        ax.set_ylim(0.0, 1.0)
        ax.set_xlim(0.0, horizon)
        ax.set_title("%s: success versus time" % mode)
        ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        path = os.path.join(out_dir, "success_vs_time_%s.png" % mode)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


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
        stream.write("# Evaluation results\n\n" + format_table(rows) + "\n\n## Success by probe time\n\n"
                     + format_anytime_table(rows) + "\n\n" + describe_setup(rows, setup) + "\n")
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

def positive_int(text):
    """argparse type: a whole number >= 1 (the command-line tools share it)."""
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


def _prior_sigma(text):
    """--prior-sigma-mm: 'spread', 'config' (None: the config's) or a positive number."""
    if text in ("spread", "config"):
        return None if text == "config" else text
    return _number(0.0, True, "--prior-sigma-mm")(text)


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
    parser.add_argument("--runs", type=positive_int, default=ev["runs"], help="episodes per mode and spread")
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
    parser.add_argument("--batch-size", type=positive_int, default=ev["batch_size"],
                        help="arms simulated together")
    parser.add_argument("--dtype", choices=("float64", "float32"), default=ev["dtype"])
    parser.add_argument("--time-budget-s", type=_number(0.0, True, "--time-budget-s"), default=None,
                        help="probe time per episode (s); default: the paper's step rule for scan, drl and "
                             "hybrid, the protocol's success.budget_steps x 0.1 s for %s"
                             % ", ".join(TIME_BUDGET_MODES))
    parser.add_argument("--prior-sigma-mm", type=_prior_sigma, default=None,
                        help="the Bayesian modes' prior sd of the source position (mm): 'config' (default: "
                             "config/controller.yaml's, the node's, so the figures describe the node), 'spread' "
                             "(each cell's target spread, the prior that knows what the targets' spread is) or a "
                             "number")
    parser.add_argument("--no-plot", action="store_true", help="no success-versus-time PNG")
    parser.add_argument("--threads", type=positive_int, default=1,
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
                                    sigma_abs=args.sigma_abs, sigma_rel=args.sigma_rel,
                                    time_budget_s=args.time_budget_s, prior_sigma_mm=args.prior_sigma_mm)
                rows.append(row)
                per_episode[(mode, sigma)] = res
    finally:
        if bar is not None:
            bar.close()
    write_results(rows, per_episode, args.out, setup)
    if not args.no_plot:
        plot_success_curves(per_episode, args.out)
    print_fn(format_table(rows))
    print_fn("")
    print_fn(format_anytime_table(rows))
    print_fn("")
    print_fn(describe_setup(rows, setup))
    print_fn("Wrote %s and %s" % (os.path.join(args.out, "results.json"), os.path.join(args.out, "results.md")))
    return rows
