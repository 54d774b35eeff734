"""A free-flying probe: the Bayesian searcher with the arm taken away.

What does the arm cost the searcher? Here the probe's pose is commanded directly: the tip moves
``step_mm`` per cycle straight towards the searcher's goal and the axis turns at most
``turn_deg``, exactly, with no inverse kinematics, joint limits or remote centre of motion, and
every candidate pose the planner builds is taken as reachable. The posterior, the planner's
score, the stop rule and the endgame are the shipped ``BayesController``'s (this is a subclass
that replaces only how the pose is reached), the safety box stays unless ``box=False`` (it
bounds the patient's workspace, not the arm), and the episodes' targets, probe model and
counting noise are ``evaluate.py``'s for the same seed and spread (the noise stream differs:
a probe that moves otherwise reads other counts).

The default step, 10 mm, is what the simulated arm makes of the searcher's 12 mm setpoint
steps (it trails its setpoints by about 2 mm: ``bayes_mode``), so the two move at one pace and
differ only in where they can go.

The episodes hold only sources the arm can put its tip on (``EpisodeSetup.acceptable``); a
free probe may also look where no episode's source lies, so compare it with the arm with the
prior cut to the arm's reach as well (``bayes_prior.within_reach``).
"""
import argparse
import json
import math

import numpy as np
import torch

from ..control.bayes_mode import BayesController
from ..control.bayes_planner import _rotate_towards, across
from ..control.modes import controller_config
from ..control.protocol import NOISE_NAMES
from ..probe.probe_model import detection_geometry, expected_cps_dist_angle
from . import episodes as episodes_mod
from .evaluation import (ANYTIME_S, _number, _prior_sigma, _seed, anytime_of_hits, controller_config_for,
                         positive_int)
from .simulator import CONTROL_PERIOD_S, default_kinematics

#: the simulated arm's pace under the searcher's 12 mm setpoint steps (mm per 0.1 s cycle)
ARM_PACE_MM = 10.0


class FreeProbeKinematics:
    """Joint vector of a free probe: q (k, 6) = tip (3, m) and viewing axis (3, any length)."""

    def __init__(self, dtype=torch.float64, device="cpu"):
        self.dtype, self.device = dtype, torch.device(device)

    def probe_tip_axis(self, q):
        axis = q[:, 3:]
        return q[:, :3], axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def probe_pose(self, q):
        """(k, 4, 4): the axis as z, x across it, the tip as the origin."""
        tip, z = self.probe_tip_axis(q)
        x = across(z)
        x = x / x.norm(dim=-1, keepdim=True)
        pose = torch.eye(4, dtype=q.dtype, device=q.device).repeat(q.shape[0], 1, 1)
        pose[:, :3, 0], pose[:, :3, 1], pose[:, :3, 2], pose[:, :3, 3] = x, torch.cross(z, x, dim=-1), z, tip
        return pose

    @staticmethod
    def joints(tip, axis):
        return torch.cat([tip, axis], -1)


class _Anywhere:
    """The planner's reach check for a probe that can take any pose."""

    @staticmethod
    def ok(tip, axis):
        return torch.ones(tip.shape[:-1], dtype=torch.bool, device=tip.device)


class FreeProbeBayesController(BayesController):
    """``BayesController`` moving a free probe (see the module docstring). ``kinematics`` is the
    arm's: the posterior's prior and its reach cut (``bayes_prior.within_reach``) are the arm's
    episodes', only the motion is free."""

    def __init__(self, n, kinematics, probe_params, noise, config, safety=None, step_mm=ARM_PACE_MM,
                 turn_deg=None, box=True):
        if not step_mm > 0.0:
            raise ValueError("step_mm must be > 0, got %r" % (step_mm,))
        self.use_box = bool(box)
        super().__init__(n, kinematics, probe_params, noise, config, safety=safety)
        self.kin = FreeProbeKinematics(self.dtype, self.device)
        self.planner.reach = _Anywhere()
        self.step_m = 1e-3 * float(step_mm)
        turn = self.section["turn_deg"] if turn_deg is None else float(turn_deg)
        if not turn > 0.0:
            raise ValueError("turn_deg must be > 0, got %r" % (turn_deg,))
        self.turn_rad = math.radians(turn)

    def _in_box(self, tip, idx):
        if self.use_box:
            return super()._in_box(tip, idx)
        return torch.ones(tip.shape[:-1], dtype=torch.bool, device=tip.device)

    def _into_box(self, tip, idx, margin_mm):
        return super()._into_box(tip, idx, margin_mm) if self.use_box else tip

    def _step_towards(self, q, tip, axis, goal_tip, goal_axis, q_last=None):
        err = goal_tip - tip
        dist = err.norm(dim=-1, keepdim=True)
        tip_t = tip + err * (self.step_m / dist.clamp_min(1e-12)).clamp_max(1.0)
        return FreeProbeKinematics.joints(tip_t, _rotate_towards(axis, goal_axis, self.turn_rad))


class _Reading:
    """What the controller reads of one cycle (the fields ``BayesController`` uses)."""

    def __init__(self, q, kin, cps, counts, dwell_s):
        self.q = q.clone()
        self.tip, self.axis = kin.probe_tip_axis(q)
        self.cps_raw, self.counts = cps, counts
        self.dwell_s = torch.full_like(cps, dwell_s)


def run_free_episodes(sigma_mm, runs, seed, setting, setup=None, config=None, batch_size=32,
                      budget_steps=None, step_mm=ARM_PACE_MM, turn_deg=None, box=True, dtype=torch.float64):
    """Play ``runs`` episodes of the free probe (batches of ``batch_size``, each to its end).

    ``setting``: a ``NoiseSetting`` (``EpisodeSetup.noise_setting``); ``config``: the controller's
    sections (None: config/controller.yaml). Returns a dict of arrays over the runs:
    ``hit_s`` (probe time of the first reading with the tip within the success radius, inf if
    none), ``declared`` and ``declared_distance_mm`` (the tip's distance from the source when it
    declared, nan if it did not), and ``min_distance_mm``.
    """
    setup = episodes_mod.EpisodeSetup.from_config() if setup is None else setup
    cfg = controller_config(config)
    budget = int(setup.budget_steps if budget_steps is None else budget_steps)
    targets = torch.as_tensor(setup.draw_targets(sigma_mm, runs, seed), dtype=dtype)
    arm = default_kinematics(dtype, "cpu")
    free = FreeProbeKinematics(dtype)
    generator = torch.Generator().manual_seed(episodes_mod.seed_for(seed, sigma_mm, 1))
    noise, params = setting.noise, setting.params
    out = {"hit_s": np.full(runs, np.inf), "declared": np.zeros(runs, dtype=bool),
           "declared_distance_mm": np.full(runs, np.nan), "min_distance_mm": np.full(runs, np.nan)}
    q_start = torch.as_tensor(setup.start_q, dtype=dtype)[None]
    for first in range(0, runs, batch_size):
        rows = slice(first, min(runs, first + batch_size))
        source = targets[rows]
        n = source.shape[0]
        ctl = FreeProbeBayesController(n, arm, params, noise, cfg, step_mm=step_mm, turn_deg=turn_deg, box=box)
        tip0, axis0 = arm.probe_tip_axis(q_start.expand(n, 6))
        q = FreeProbeKinematics.joints(tip0, axis0)

        def read(q):
            tip, axis = free.probe_tip_axis(q)
            d_mm, alpha = detection_geometry(tip, axis, source, validate=False)
            cps, counts = noise.sample(expected_cps_dist_angle(d_mm, alpha, params, validate=False), generator,
                                       check=False)
            return d_mm, _Reading(q, free, cps, counts if noise.kind == "poisson" else None, noise.dwell_s)

        d_mm, obs = read(q)
        ctl.reset(obs)
        active = torch.ones(n, dtype=torch.bool)
        hit = torch.full((n,), math.inf, dtype=dtype)
        declared = torch.zeros(n, dtype=torch.bool)
        declared_d = torch.full((n,), math.nan, dtype=dtype)
        min_d = d_mm.clone()
        step = 0
        while bool(active.any()) and step < budget:
            decision = ctl.act(obs)
            stopping = active & (decision.done | decision.localized)
            now = stopping & decision.localized
            declared |= now
            declared_d = torch.where(now, d_mm, declared_d)
            active &= ~stopping
            step += 1
            q = torch.where(active[:, None], decision.q_setpoint, q)
            d_mm, obs = read(q)
            hit = torch.where(active & torch.isinf(hit) & (d_mm <= setup.radius_mm),
                              torch.full_like(hit, step * CONTROL_PERIOD_S), hit)
            min_d = torch.where(active, torch.minimum(min_d, d_mm), min_d)
        out["hit_s"][rows] = hit.numpy()
        out["declared"][rows] = declared.numpy()
        out["declared_distance_mm"][rows] = declared_d.numpy()
        out["min_distance_mm"][rows] = min_d.numpy()
    return out


def summarise(out, radius_mm, times_s=ANYTIME_S):
    """The anytime row of one cell: success by each probe time (with its 95 % Wilson interval),
    the median time to success, and true and false self-stops (the tip within ``radius_mm`` of
    the source when it declared, or not)."""
    runs = len(out["hit_s"])
    cell = anytime_of_hits(out["hit_s"], times_s)
    by = {key: {"found": int(round(rate * runs)), "rate": rate, "ci": cell["success_by_s_ci"][key]}
          for key, rate in cell["success_by_s"].items()}
    true_stop = out["declared"] & (out["declared_distance_mm"] <= radius_mm)
    return {"runs": runs, "success_by_s": by,
            "median_time_to_success_s": cell["median_time_to_success_s"],
            "selfstop_true": int(true_stop.sum()), "selfstop_false": int((out["declared"] & ~true_stop).sum()),
            "min_distance_mm_median": float(np.median(out["min_distance_mm"]))}


def build_parser():
    parser = argparse.ArgumentParser(
        prog="evaluate_free_probe.py",
        description="The Bayesian searcher moving a free-flying probe (no arm) in the episodes of evaluate.py: "
                    "what the arm costs the search (dvrk_radioguide.sim.free_probe).")
    parser.add_argument("--sigma-mm", type=_number(0.0, False, "--sigma-mm"), required=True,
                        help="target spread (standard deviation, mm)")
    parser.add_argument("--runs", type=positive_int, default=32)
    parser.add_argument("--seed", type=_seed, default=1, help="seed of the targets and the noise")
    parser.add_argument("--noise", choices=NOISE_NAMES, default="poisson")
    parser.add_argument("--activity-scale", type=_number(0.0, True, "--activity-scale"), default=None,
                        help="source activity relative to the paper's calibration source")
    parser.add_argument("--prior-sigma-mm", type=_prior_sigma, default=None,
                        help="the prior's position sd: 'config' (default, the node's), 'spread' or a number")
    parser.add_argument("--within-reach", action="store_true",
                        help="cut the prior to the arm's reach, where the episodes' sources lie")
    parser.add_argument("--no-box", action="store_true", help="no safety box either")
    parser.add_argument("--step-mm", type=_number(0.0, True, "--step-mm"), default=ARM_PACE_MM,
                        help="tip move per 0.1 s cycle (default %g mm: the simulated arm's pace)" % ARM_PACE_MM)
    parser.add_argument("--turn-deg", type=_number(0.0, True, "--turn-deg"), default=None,
                        help="axis turn per cycle (default: config/controller.yaml's bayes.turn_deg)")
    parser.add_argument("--batch-size", type=positive_int, default=32)
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--out", default=None, help="write the row and the per-run arrays here (JSON)")
    return parser


def main(argv=None, print_fn=print):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    setup = episodes_mod.EpisodeSetup.from_config()
    setting = setup.noise_setting(args.noise, args.activity_scale)
    prior = args.sigma_mm if args.prior_sigma_mm == "spread" else args.prior_sigma_mm
    # (each call reads the file afresh, so the within_reach change below touches no shared dict)
    cfg = controller_config_for("bayes", prior) or controller_config(None)
    if args.within_reach:
        cfg["bayes_prior"]["within_reach"] = True
    out = run_free_episodes(args.sigma_mm, args.runs, args.seed, setting, setup, cfg, args.batch_size,
                            step_mm=args.step_mm, turn_deg=args.turn_deg, box=not args.no_box)
    row = summarise(out, setup.radius_mm)
    row.update({"probe": "free", "sigma_mm": args.sigma_mm, "seed": args.seed, "noise": args.noise,
                "activity_scale": setting.activity_scale, "dwell_s": setting.dwell_s, "r_mm": setting.params.r_mm,
                "prior_sigma_mm": cfg["bayes_prior"]["sigma_mm"],
                "prior_sigma_scales": cfg["bayes_prior"]["sigma_scales"], "within_reach": cfg["bayes_prior"]["within_reach"],
                "box": not args.no_box, "step_mm": args.step_mm,
                "turn_deg": cfg["bayes"]["turn_deg"] if args.turn_deg is None else args.turn_deg})
    print_fn(json.dumps(row))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"row": row, "runs": {k: [None if not np.isfinite(v) else float(v) for v in out[k]]
                                             if out[k].dtype.kind == "f" else out[k].tolist() for k in out}}, f)
    return 0
