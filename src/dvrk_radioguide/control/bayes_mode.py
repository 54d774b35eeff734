"""The Bayesian searcher: modes ``bayes`` and ``hybrid_bayes`` behind the ``Controller`` interface.

Each control cycle, for every arm:

1. the reading enters the posterior (``bayes_posterior.BayesPosterior``) with its exact
   likelihood. Counts come from the observation's ``counts`` and ``dwell_s`` when the robot gives
   them (the probe's ``ProbeReading``), else from ``cps_raw`` times the believed dwell (the
   simulator's readings are counts / dwell, so this recovers the counts exactly);
2. the stop rule, from the posterior alone: the posterior mass within ``stop_radius_mm`` of the
   tip is at least ``stop_probability`` for ``confirm_cycles`` cycles in a row while the tip holds
   at the estimate, and that mass's odds are at least ``stop_bayes_factor`` times its odds under
   the prior (so a tight prior alone never declares: the readings must have made it so); and then
   again from a second view, the probe looking at the estimate from ``confirm_turn_deg`` further
   round. Readings from one pose fix only the rate there, which a source farther along the axis
   with more activity gives as well; a cloud that lost that hypothesis is confidently wrong,
   and a second direction of view shows it (its readings then surprise the posterior). An arm
   held ``max_stare_cycles`` at one view without confirming takes the other view (and back):
   staring from one pose narrows the rate there, not the depth along the axis, and a posterior
   hovering at the threshold would otherwise hold the arm there for good;
3. the goal pose: once the posterior's 95 % radius is at most ``approach_radius_mm``, the point
   ``approach_standoff_mm`` short of the posterior mean on the line from the tip, the axis on the
   mean (the source then sits just ahead of the detector face, where it is seen, rather than
   behind it), or on the shaft's line through the mean where the wrist cannot take the first;
   otherwise the planner's most informative pose per second (``bayes_planner.BayesPlanner``);
4. the setpoint: damped least squares on the probe Jacobian towards the goal, the tip moving at
   most ``step_mm`` and the axis turning at most ``turn_deg`` per cycle (both within the safety
   envelope's per-cycle limits, which are applied afterwards anyway, as for every mode), solved
   within the joint limits (a joint the step would push through its limit is held on it and the
   others solved again). With ``travel_look_draws`` > 0 (off as shipped), while the tip is still
   more than ``travel_look_min_mm`` from a planned goal the axis does not turn towards the goal's
   axis but looks, one turn at a time, where a reading says most (that many posterior draws
   scored by the planner's information bound): most of a search's readings are taken on the way.
   It found sources sooner at a 30 mm spread and fewer at 50 and 70 mm (docs/results_poisson.md).

``hybrid_bayes`` runs the paper's Phase I first (``scanner.Scanner``, its rule: at least
``min_rounds`` rounds, more while the peak is on the grid's edge), every Phase I reading entering
the posterior too, then the Bayesian steps above as Phase II. ``bayes`` starts with them.

What the node's markers and report need: ``summary(arm)`` (posterior mean, covariance, 95 %
radius, activity and its 5-95 % range, weighted points) and ``estimate`` (an ``AngleEstimate``
of the posterior mean, so the node's console and status lines work unchanged).
"""
import math

import numpy as np
import torch

from ..config import ConfigError, Field
from ..robot import psm_model
from .angle_module import AngleEstimate
from .bayes_planner import BAYES_PLANNER_SCHEMA, ArmReach, BayesPlanner, _rotate_towards, across
from .bayes_posterior import BAYES_POSTERIOR_SCHEMA, BayesPosterior
from .controller import PHASE_DONE, PHASE_POLICY, PHASE_SCAN, Controller, Decision
from .observation import ProbeHistory
from .posterior_audit import audit
from .safety import load_safety_config
from .scanner import Scanner

BAYES_PRIOR_SCHEMA = {
    # The default prior is the episodes' target spread (config/episodes.yaml): the nominal target in
    # the start probe frame, an isotropic Gaussian of sigma_mm, sources in front of the start face.
    "distance_mm": Field(float, 45.0, "prior mean: distance from the start tip (mm)", low=0.0, high=500.0),
    "angle_deg": Field(float, 30.0, "prior mean: angle off the start probe axis (deg)", low=0.0, high=180.0),
    "azimuth_deg": Field(float, 90.0, "prior mean: azimuth about the start axis from the probe x axis (deg)",
                         low=-360.0, high=360.0),
    "sigma_mm": Field(float, 70.0, "prior sd of the position (mm)", low=0.1, high=1000.0),
    # [1.0]: one Gaussian. Several: an equal-weight mixture of Gaussians about the same centre with
    # sds sigma x each (sigma_mm, or point_sigma_mm for a pre-operative estimate): a prior that
    # puts more mass near the centre and has heavier tails than one Gaussian of the same sd.
    "sigma_scales": Field(list, [1.0], "the position prior's components: sds as multiples of its sigma",
                          low=0.01, high=100.0),
    "min_depth_mm": Field(float, 5.0, "sources at least this far in front of the start detector face (mm)",
                          low=-1000.0, high=1000.0),
    "point_base_m": Field(list, [], "a pre-operative estimate (x, y, z) in the PSM base frame (m); [] = none"),
    "point_sigma_mm": Field(float, 20.0, "its uncertainty, an isotropic sd (mm)", low=0.1, high=1000.0),
    "within_reach": Field(bool, False, "the prior holds only sources the probe tip can be put on (joint limits, "
                          "the wrist straight or turned at most 85 deg): no search touches one elsewhere"),
    "activity_min": Field(float, 0.1, "log-uniform activity prior, lower end (x the calibration source)",
                          low=1e-6, high=1e6),
    "activity_max": Field(float, 20.0, "... upper end", low=1e-6, high=1e6),
}

BAYES_SCHEMA = {
    "max_steps": Field(int, 3000, "the arm is done after this many cycles (300 s at 10 Hz)", low=1, high=10000000),
    "seed": Field(int, 0, "seed of the particle filter's and planner's random draws", low=0),
    "dwell_s": Field(float, 0.0, "believed dwell per reading where the observation has none (0: the noise "
                     "model's)", low=0.0, high=3600.0),
    # Stop and stare: the arm goes to the planned pose and holds it for min_dwell_cycles (its
    # readings then join one history entry), and plans again then, or max_plan_age cycles after
    # the last plan (a goal it cannot reach).
    "min_dwell_cycles": Field(int, 5, "hold a reached goal this many cycles before planning again", low=0,
                              high=1000),
    "max_plan_age": Field(int, 15, "plan again after this many cycles at the latest", low=1, high=10000),
    "step_mm": Field(float, 12.0, "largest move of the tip's setpoint per cycle (mm)", low=0.1, high=100.0),
    "max_lead_mm": Field(float, 12.0, "the tip's setpoint at most this far ahead of the tip (mm; the envelope's "
                         "tip limit is 15 mm per cycle)", low=0.1, high=100.0),
    "turn_deg": Field(float, 40.0, "largest axis turn per cycle (deg)", low=0.1, high=180.0),
    "ik_iterations": Field(int, 3, "damped least-squares iterations per cycle", low=1, high=100),
    "ik_damping": Field(float, 0.002, "damping of the least-squares step", low=0.0, high=1.0),
    "rotation_weight_m": Field(float, 0.03, "metres a radian of axis error counts as in the step", low=1e-4,
                               high=1.0),
    "approach_radius_mm": Field(float, 5.0, "95 % radius at most this: go to the estimate (mm)", low=0.0,
                                high=100.0),
    "approach_standoff_mm": Field(float, 1.0, "stand this far short of the estimate (mm)", low=0.0, high=50.0),
    "stop_radius_mm": Field(float, 3.5, "declare when the source is this close to the tip ... (mm)", low=0.1,
                            high=100.0),
    "stop_probability": Field(float, 0.99, "... with this posterior probability", low=0.5, high=1.0),
    "stop_bayes_factor": Field(float, 100.0, "... and the readings raised its odds this many times over the "
                               "prior's", low=1.0, high=1e12),
    "stop_max_surprise": Field(float, 3.0, "... and each of those readings within this many sd of the posterior's "
                               "prediction of it", low=0.1, high=1000.0),
    "confirm_cycles": Field(int, 3, "... for this many cycles in a row, the tip at the goal", low=1, high=1000),
    "confirm_turn_deg": Field(float, 30.0, "... and then as long again from a second view turned this far about "
                              "the estimate (0: one view)", low=0.0, high=90.0),
    # Staring from one pose fixes the rate there and little else (not the depth along the axis),
    # so a posterior that hovers at the threshold from one view can stay there: after this many
    # cycles held at a view without confirming, the probe takes the other view.
    "max_stare_cycles": Field(int, 20, "held this long at one view without confirming: take the other", low=1,
                              high=100000),
    "stop_audit_draws": Field(int, 0, "before declaring, importance-sample this many draws about the particles and "
                              "the tip; declare only if they too put the stop probability within the stop radius "
                              "(0: off; control/posterior_audit.py)", low=0, high=1000000),
    "stop_audit_reach_mm": Field(float, 30.0, "... the draws about the tip reach this far (mm)", low=1.0,
                                 high=500.0),
    "hold_tol_mm": Field(float, 1.0, "the tip is at the goal within this (mm)", low=0.01, high=50.0),
    "travel_look_draws": Field(int, 0, "while the tip travels to a goal, the axis looks at the best of this "
                               "many posterior draws (0: at the goal's)", low=0, high=256),
    "travel_look_min_mm": Field(float, 15.0, "... when the goal is farther than this (mm)", low=0.0, high=1000.0),
    "travel_look_s": Field(float, 0.5, "... scored over this long a reading (s)", low=0.01, high=10.0),
}


def check_bayes_config(cfg):
    prior = cfg["bayes_prior"]
    if len(prior["point_base_m"]) not in (0, 3):
        raise ConfigError("bayes_prior.point_base_m must be [] or three numbers (x, y, z) in m, got %r"
                          % (prior["point_base_m"],))
    if not prior["activity_min"] < prior["activity_max"]:
        raise ConfigError("bayes_prior.activity_min must be < activity_max")
    if not 1 <= len(prior["sigma_scales"]) <= 16:
        raise ConfigError("bayes_prior.sigma_scales must hold 1 to 16 numbers (1.0: one Gaussian), got %r"
                          % (prior["sigma_scales"],))
    return cfg


SECTIONS = {"bayes_prior": BAYES_PRIOR_SCHEMA, "bayes_posterior": BAYES_POSTERIOR_SCHEMA,
            "bayes_planner": BAYES_PLANNER_SCHEMA, "bayes": BAYES_SCHEMA}


def _any(mask):
    return bool(mask) if mask.numel() == 1 else bool(mask.any())


class BayesController(Controller):
    """The Bayesian searcher for N arms (see the module docstring)."""

    mode = "bayes"
    use_scan = False
    #: ``modes.make_controller`` passes the envelope's section (``safety=``): the planner keeps
    #: its candidates inside the same box the envelope enforces.
    takes_safety = True
    #: Judged by probe time: one step budget for the whole episode (the protocol's
    #: ``success.budget_steps``), no phase caps, rather than the paper's phase rule.
    budgeted = True
    #: What the operator's console calls each phase: the search is no policy.
    phase_names = {PHASE_SCAN: "phase I (scan)", PHASE_POLICY: "bayes search", PHASE_DONE: "done"}

    def __init__(self, n, kinematics, probe_params, noise, config, safety=None):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError("n must be an integer >= 1, got %r" % (n,))
        check_bayes_config(config)
        self.n = n
        self.cfg = config
        self.section = config["bayes"]
        self.prior_cfg = config["bayes_prior"]
        self.kin = kinematics
        self.params = probe_params
        self.noise = noise
        self.dtype, self.device = kinematics.dtype, kinematics.device
        dev, dt = self.device, self.dtype
        self.dwell = self.section["dwell_s"] or noise.dwell_s
        self.posterior = BayesPosterior(n, probe_params, noise, config["bayes_posterior"],
                                        (self.prior_cfg["activity_min"], self.prior_cfg["activity_max"]),
                                        dt, dev, seed=self.section["seed"],
                                        sigma_scales=self.prior_cfg["sigma_scales"])
        self._box_cfg = safety if isinstance(safety, dict) else load_safety_config(safety)
        self.planner = BayesPlanner(kinematics, self.posterior, noise, config["bayes_planner"], box=self._in_box,
                                    anchors=self._anchors)
        heights = config["bayes_planner"]["anchor_heights_mm"]
        self._anchor_heights_m = 1e-3 * torch.tensor(heights, dtype=dt, device=dev)
        if self.prior_cfg["within_reach"]:
            # looser than the planner's check (no margins, the whole wrist): a source the arm can
            # just touch stays in the prior
            self._reach_all = ArmReach(kinematics, dict(config["bayes_planner"], max_wrist_deg=85.0,
                                                        joint_margin_rad=0.0, insertion_margin_m=0.0))
            self.posterior.support = self._within_reach
        zb = lambda: torch.zeros(n, dtype=torch.bool, device=dev)  # noqa: E731
        z = lambda *s: torch.zeros(*s, dtype=dt, device=dev)  # noqa: E731
        self.done, self.localized, self.has_estimate = zb(), zb(), zb()
        self.in_phase2 = zb()
        self.approaching = zb()
        self.steps = torch.zeros(n, dtype=torch.long, device=dev)
        self.p2_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self.confirm = torch.zeros(n, dtype=torch.long, device=dev)
        self.view = torch.zeros(n, dtype=torch.long, device=dev)      # 0: first view, 1: the second
        self.view_u = z(n, 2, 3)                                      # each view's direction once fixed
        self.view_fixed = torch.zeros(n, 2, dtype=torch.bool, device=dev)
        self.view_ok = torch.zeros(n, 2, dtype=torch.bool, device=dev)  # confirmed from that view
        self.stare = torch.zeros(n, dtype=torch.long, device=dev)     # cycles held at this view
        self.plan_age = torch.zeros(n, dtype=torch.long, device=dev)
        self.dwelt = torch.zeros(n, dtype=torch.long, device=dev)
        self.goal_tip, self.goal_axis = z(n, 3), z(n, 3)
        self.setpoint = z(n, 6)
        self.box_origin, self.box_frame = z(n, 3), torch.eye(3, dtype=dt, device=dev).repeat(n, 1, 1)
        self.last_near = z(n)
        # the stop's audit: its own random stream, and how often it ran and said no, per arm
        self._audit_gen = torch.Generator(device=dev)
        self._audit_gen.manual_seed(int(self.section["seed"]) + 1)
        self.audits = torch.zeros(n, dtype=torch.long, device=dev)
        self.vetoes = torch.zeros(n, dtype=torch.long, device=dev)
        self.lower = torch.as_tensor(self._limits()[0], dtype=dt, device=dev)
        self.upper = torch.as_tensor(self._limits()[1], dtype=dt, device=dev)
        self._eye6 = torch.eye(6, dtype=dt, device=dev)
        lam2 = self.section["ik_damping"] ** 2
        # per joint (yaw, pitch, insertion, roll, wrist pitch, wrist yaw): damping, and the pull
        # towards the middle of the range (units: the Jacobian's rows are metres)
        self._ik_weights = (torch.diag(torch.tensor([lam2, lam2, lam2, 1e-4, lam2, lam2], dtype=dt, device=dev)),
                            torch.tensor([0.0, 0.0, 0.0, 1e-5, 1e-5, 1e-5], dtype=dt, device=dev))
        self._q_mid = 0.5 * (self.lower + self.upper)
        self._phase_codes = {c: torch.full((n,), c, dtype=torch.long, device=dev)
                             for c in (PHASE_SCAN, PHASE_POLICY, PHASE_DONE)}
        if self.use_scan:
            self.history = ProbeHistory(n, 8, dt, dev)
            self.scanner = Scanner(kinematics, probe_params, n, config["scanner"], history=self.history,
                                   record_rounds=config["scanner"]["max_rounds"], noise=noise)

    def _limits(self):
        revolute = np.array([t == psm_model.REVOLUTE for t in psm_model.JOINT_TYPES])
        margin = np.where(revolute, self._box_cfg["joint_margin_rad"], self._box_cfg["joint_margin_m"])
        return psm_model.JOINT_LOWER + margin, psm_model.JOINT_UPPER - margin

    # -- geometry ------------------------------------------------------------------------------

    def _in_box(self, tip, idx):
        """Tips (k, C, 3) m inside the safety box (config/safety.yaml) less the planner's margin."""
        m = 1e-3 * self.cfg["bayes_planner"]["box_margin_mm"]
        c = self._box_cfg
        local = torch.einsum("kji,kcj->kci", self.box_frame[idx], tip - self.box_origin[idx][:, None])
        side = c["box_side_m"] - m
        return (local[..., 0].abs() <= side) & (local[..., 1].abs() <= side) \
            & (local[..., 2] >= -c["box_above_m"] + m) & (local[..., 2] <= c["box_below_m"] - m)

    def _anchors(self, idx):
        """The planner's anchors (k, A, 3) m for arms idx: the start tip (the box's origin) raised by
        each of ``bayes_planner.anchor_heights_mm`` against the start axis, above the start face."""
        h = self._anchor_heights_m
        return self.box_origin[idx][:, None] - h[None, :, None] * self.box_frame[idx][:, None, :, 2]

    def _within_reach(self, p_mm, idx):
        """(k, P) bool: points p_mm (k, P, 3) the probe tip can be put on, looking down the shaft
        or along the line from the arm's start tip (the two poses the episodes' rule tries)."""
        p = 1e-3 * p_mm
        down = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rel = p - self.box_origin[idx][:, None]
        head_on = rel / rel.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return self._reach_all.ok(p, down) | self._reach_all.ok(p, head_on)

    def _into_box(self, tip, idx, margin_mm):
        """Tips (k, 3) m moved into the safety box less ``margin_mm`` (the nearest point)."""
        m = 1e-3 * margin_mm
        c = self._box_cfg
        frame, origin = self.box_frame[idx], self.box_origin[idx]
        local = torch.einsum("kji,kj->ki", frame, tip - origin)
        side = c["box_side_m"] - m
        lo = torch.tensor([-side, -side, -c["box_above_m"] + m], dtype=self.dtype, device=self.device)
        hi = torch.tensor([side, side, c["box_below_m"] - m], dtype=self.dtype, device=self.device)
        local = torch.max(torch.min(local, hi), lo)
        return origin + torch.einsum("kij,kj->ki", frame, local)

    def _prior(self, q, idx):
        """Prior mean (k, 3) m and sigma (k,) mm, and the start face plane, for arms idx."""
        pr = self.prior_cfg
        pose = self.kin.probe_pose(q)
        tip, x_ax, y_ax, z_ax = pose[:, :3, 3], pose[:, :3, 0], pose[:, :3, 1], pose[:, :3, 2]
        if len(pr["point_base_m"]) == 3:
            mean = torch.tensor(pr["point_base_m"], dtype=self.dtype, device=self.device).expand(idx.shape[0], 3)
            sigma = pr["point_sigma_mm"]
        else:
            a, az = math.radians(pr["angle_deg"]), math.radians(pr["azimuth_deg"])
            direction = math.cos(a) * z_ax + math.sin(a) * (math.cos(az) * x_ax + math.sin(az) * y_ax)
            mean = tip + 1e-3 * pr["distance_mm"] * direction
            sigma = pr["sigma_mm"]
        return mean, sigma, tip, z_ax

    def _counts(self, obs, dwell):
        counts = getattr(obs, "counts", None)
        cps = torch.as_tensor(obs.cps_raw, dtype=self.dtype, device=self.device)
        if counts is None:
            return torch.round(cps * dwell)
        return torch.as_tensor(counts, dtype=self.dtype, device=self.device)

    def _ingest(self, obs, mask):
        if not _any(mask):
            return
        dwell = getattr(obs, "dwell_s", None)
        dwell = self.dwell if dwell is None else torch.as_tensor(dwell, dtype=self.dtype, device=self.device)
        counts = self._counts(obs, dwell) if self.noise.kind == "poisson" else None
        self.posterior.update(obs.tip, obs.axis, obs.cps_raw, counts=counts,
                              dwell_s=dwell if self.noise.kind == "poisson" else None, mask=mask)

    # -- episodes ------------------------------------------------------------------------------

    def _mask(self, mask):
        if mask is None:
            return torch.ones(self.n, dtype=torch.bool, device=self.device)
        mask = torch.as_tensor(mask, device=self.device) != 0
        if tuple(mask.shape) != (self.n,):
            raise ValueError("mask must have shape (%d,), got %s" % (self.n, tuple(mask.shape)))
        return mask

    def reset(self, obs, mask=None):
        mask = self._mask(mask)
        idx = torch.nonzero(mask).flatten()
        if idx.numel() == 0:
            return
        q = torch.as_tensor(obs.q, dtype=self.dtype, device=self.device)
        mean, sigma, tip, axis = self._prior(q[idx], idx)
        full = lambda v, k: torch.zeros(self.n, k, dtype=self.dtype, device=self.device).index_copy(0, idx, v)  # noqa
        sig = torch.full((self.n,), float(sigma), dtype=self.dtype, device=self.device)
        depth = torch.full((self.n,), self.prior_cfg["min_depth_mm"], dtype=self.dtype, device=self.device)
        # the safety box's frame (as BatchedSafetyEnvelope.set_box): across, across, start axis;
        # its origin, the start tip, is also where the prior's reach test looks from
        u = across(axis)
        u = u / u.norm(dim=-1, keepdim=True)
        v = torch.cross(axis, u, dim=-1)
        self.box_origin[idx] = tip
        self.box_frame[idx] = torch.stack([u, v, axis], dim=-1)
        self.posterior.reset(mask, full(mean, 3), sig, full(tip, 3), full(axis, 3) + (~mask)[:, None].to(self.dtype),
                             depth)
        self.done &= ~mask
        self.localized &= ~mask
        self.approaching &= ~mask
        self.has_estimate |= mask
        self.in_phase2 = torch.where(mask, torch.full_like(mask, not self.use_scan), self.in_phase2)
        self.steps[idx] = 0
        self.p2_steps[idx] = 0
        self.confirm[idx] = 0
        self.audits[idx] = 0
        self.vetoes[idx] = 0
        self._leave_views(idx)
        self.plan_age[idx] = 10 ** 6  # plan at the first cycle
        self.dwelt[idx] = 0
        self.last_near[idx] = 0.0
        self.setpoint[idx] = q[idx]
        obs_tip = torch.as_tensor(obs.tip, dtype=self.dtype, device=self.device)
        obs_axis = torch.as_tensor(obs.axis, dtype=self.dtype, device=self.device)
        self.goal_tip[idx], self.goal_axis[idx] = obs_tip[idx], obs_axis[idx]
        if self.use_scan:
            self.scanner.reset(obs, mask)
        self._ingest(obs, mask)

    # -- one cycle -----------------------------------------------------------------------------

    def act(self, obs):
        dt, dev = self.dtype, self.device
        live = ~self.done
        self._ingest(obs, live)
        q = torch.as_tensor(obs.q, dtype=dt, device=dev)
        tip = torch.as_tensor(obs.tip, dtype=dt, device=dev)
        axis = torch.as_tensor(obs.axis, dtype=dt, device=dev)
        setpoint = self.setpoint.clone()
        scanning = live & ~self.in_phase2
        entering = torch.zeros_like(live)
        if self.use_scan and _any(scanning):
            sc = self.scanner
            round_end = sc.observe(obs) & scanning
            action = sc.phase1_action(round_end)
            q_scan = sc.command(action)
            setpoint = torch.where(scanning[:, None], q_scan, setpoint)
            entering = scanning & sc.finished
        phase2 = live & self.in_phase2
        if _any(phase2):
            idx = torch.nonzero(phase2).flatten()
            setpoint[idx] = self._phase2(idx, q[idx], tip[idx], axis[idx])
        self.setpoint = setpoint
        codes = self._phase_codes
        phase = torch.where(phase2, codes[PHASE_POLICY], torch.where(scanning, codes[PHASE_SCAN], codes[PHASE_DONE]))
        self.steps = self.steps + live.to(self.steps.dtype)
        self.p2_steps = self.p2_steps + phase2.to(self.p2_steps.dtype)
        self.in_phase2 = self.in_phase2 | entering
        decision = Decision(setpoint.clone(), self.done.clone(), self.localized.clone(), phase)
        self.done = self.done | (live & (self.steps >= self.section["max_steps"]))
        return decision

    def _phase2(self, idx, q, tip, axis):
        """Stop rule, goal and setpoint for the Phase II arms idx; returns their setpoints (k, 6)."""
        s = self.section
        post = self.posterior
        near = post.mass_within(tip, s["stop_radius_mm"], idx)
        prior = post.prior_mass_within(tip, s["stop_radius_mm"], idx)
        odds = lambda p: p / (1.0 - p).clamp_min(1e-300)  # noqa: E731
        evidence = odds(near) >= s["stop_bayes_factor"] * odds(prior)
        held = (tip - self.goal_tip[idx]).norm(dim=-1) <= 1e-3 * s["hold_tol_mm"]
        # and the reading agreed with what the posterior predicted: a cloud that has settled in the
        # wrong place predicts the readings at its estimate badly (sharp readings show it at once)
        agree = post.surprise[idx].abs() <= s["stop_max_surprise"]
        good = (near >= s["stop_probability"]) & evidence & held & agree & self.approaching[idx]
        self.confirm[idx] = torch.where(good, self.confirm[idx] + 1, torch.zeros_like(self.confirm[idx]))
        self.last_near[idx] = near
        confirmed = self.confirm[idx] >= s["confirm_cycles"]
        self.stare[idx] = torch.where(held & self.approaching[idx], self.stare[idx] + 1,
                                      torch.zeros_like(self.stare[idx]))
        stared = ~confirmed & (self.stare[idx] >= s["max_stare_cycles"])
        found = torch.zeros_like(confirmed)
        if _any(confirmed | stared):
            found = self._views(idx, confirmed, stared)
            if _any(found) and s["stop_audit_draws"] > 0:
                found = self._audited(idx, tip, found)
        self.localized[idx] = self.localized[idx] | found
        self.done[idx] = self.done[idx] | found
        # goal: approach the estimate once the posterior is tight, else the planner's choice
        r95 = post.radius(0.95, idx)
        close = r95 <= s["approach_radius_mm"]
        self._leave_views(idx[~close])
        goal_tip, goal_axis = self.goal_tip[idx], self.goal_axis[idx]
        self.dwelt[idx] = torch.where(held, self.dwelt[idx] + 1, torch.zeros_like(self.dwelt[idx]))
        age = self.plan_age[idx] + 1
        due = ((self.dwelt[idx] >= s["min_dwell_cycles"]) | (age >= s["max_plan_age"])) & ~close
        self.plan_age[idx] = torch.where(due, torch.zeros_like(age), age)
        if _any(due):
            d = torch.nonzero(due).flatten()
            gt, ga, _ = self.planner.plan(idx[d], tip[d], axis[d], goal_tip[d], goal_axis[d], r95[d])
            goal_tip[d], goal_axis[d] = gt, ga
        if _any(close):
            c = torch.nonzero(close).flatten()
            mean, _ = post.mean_cov(idx[c])
            rel = mean - tip[c]
            dist = rel.norm(dim=-1, keepdim=True)
            u = torch.where(dist > 1e-3 * (s["approach_standoff_mm"] + 1.0), rel / dist.clamp_min(1e-12), axis[c])
            # the way in from the tip if the arm can take that pose, else down the shaft (from
            # below, the wrist cannot turn the probe back up at an estimate above the tip)
            u_rcm = mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            stand = 1e-3 * s["approach_standoff_mm"]
            u = torch.where(self.planner.reach.ok(mean - stand * u, u)[:, None], u, u_rcm)
            ic = idx[c]
            at = self.view[ic]
            u = torch.where(self.view_fixed[ic, at][:, None], self.view_u[ic, at], u)
            goal_tip[c] = mean - stand * u
            goal_axis[c] = u
        self.approaching[idx] = close
        # the goal inside the safety box (the envelope would hold an arm pushing against its wall)
        goal_tip = self._into_box(goal_tip, idx, 1.0)
        self.goal_tip[idx], self.goal_axis[idx] = goal_tip, goal_axis
        look = goal_axis
        if s["travel_look_draws"] > 0:
            far = ~close & ((goal_tip - tip).norm(dim=-1) > 1e-3 * s["travel_look_min_mm"])
            if _any(far):
                f = torch.nonzero(far).flatten()
                look = goal_axis.clone()
                look[f] = self._travel_axis(idx[f], tip[f], axis[f], goal_axis[f])
        return self._step_towards(q, tip, axis, goal_tip, look, self.setpoint[idx])

    def _travel_axis(self, idx, tip, axis, goal_axis):
        """The axis for the next cycle of arms idx on their way to a goal: of the axes one turn
        (turn_deg) from the current one towards posterior draws, the goal's axis or none, the
        one whose reading says most about the source (the way is walked anyway: look meanwhile)."""
        s = self.section
        draws = self.posterior.sample(s["travel_look_draws"], idx)
        rel = 1e-3 * draws[..., :3] - tip[:, None]
        u = torch.cat([rel / rel.norm(dim=-1, keepdim=True).clamp_min(1e-9), goal_axis[:, None]], 1)
        k, c = u.shape[0], u.shape[1]
        turned = _rotate_towards(axis[:, None].expand(k, c, 3).reshape(-1, 3), u.reshape(-1, 3),
                                 math.radians(s["turn_deg"])).reshape(k, c, 3)
        cand = torch.cat([turned, axis[:, None]], 1)
        tips = tip[:, None].expand_as(cand)
        info = self.planner.information(idx, 1e3 * tips, cand, s["travel_look_s"])
        ok = self.planner.reach.ok(tips, cand)
        ok[:, -2:] = True  # towards the goal's axis, or as it is: the move does that anyway
        info = torch.nan_to_num(torch.where(ok, info, torch.full_like(info, -math.inf)), nan=-math.inf)
        best = info.argmax(-1)
        return cand[torch.arange(k, device=cand.device), best]

    def _leave_views(self, idx):
        """Arms idx are not at the estimate (any more): the next approach starts from view 0."""
        self.view[idx] = 0
        self.view_fixed[idx] = False
        self.view_ok[idx] = False
        self.stare[idx] = 0

    def _views(self, idx, confirmed, stared):
        """The views of the stop rule, for the arms idx that confirmed from their view or stared
        at it too long. A confirmation counts for its view; both views confirmed, or one where the
        arm cannot take a second: found. Otherwise the arm takes the other view (view 0's
        direction is kept from when it was left). Returns found (k,) bool."""
        at = self.view[idx]
        rows = torch.arange(idx.shape[0], device=idx.device)
        ok = self.view_ok[idx]
        ok[rows, at] = ok[rows, at] | confirmed
        self.view_ok[idx] = ok
        found = ok.all(-1)
        move = (confirmed | stared) & ~found
        if not _any(move):
            return found
        m = torch.nonzero(move).flatten()
        arms = idx[m]
        from0 = at[m] == 0
        # leaving view 0: its direction is the current goal axis
        u0 = torch.where((from0 & ~self.view_fixed[arms, 0])[:, None], self.goal_axis[arms], self.view_u[arms, 0])
        self.view_u[arms, 0] = u0
        self.view_fixed[arms, 0] = True
        second = self._second_view(arms, u0)
        if second is None:
            reach2 = torch.zeros_like(from0)
        else:
            u2, reach2 = second
            self.view_u[arms[reach2], 1] = u2[reach2]
            self.view_fixed[arms[reach2], 1] = True
        # no second view the arm can take: a confirmed first view stands alone
        found[m] = found[m] | (~reach2 & confirmed[m] & from0)
        # (back to view 0 is always possible: the arm was there)
        switch = torch.where(from0, reach2, torch.ones_like(reach2)) & ~found[m]
        self.view[arms[switch]] = 1 - at[m][switch]
        self.confirm[arms[switch]] = 0
        self.stare[arms] = 0
        return found

    def _audited(self, idx, tip, found):
        """Of the arms idx about to declare (found), those the audit (control/posterior_audit.py)
        also puts at the tip; the others start again from the audit's draws and first view."""
        s = self.section
        f = torch.nonzero(found).flatten()
        mass, _, drawn = audit(self.posterior, idx[f], tip[f], s["stop_radius_mm"], s["stop_audit_draws"],
                               s["stop_audit_reach_mm"], self._audit_gen)
        ok = mass >= s["stop_probability"]
        self.audits[idx[f]] += 1
        if not _any(~ok):
            return found
        bad = torch.nonzero(~ok).flatten()
        arms = idx[f[bad]]
        self.posterior.replace(arms, *(t[bad] for t in drawn), generator=self._audit_gen)
        self.vetoes[arms] += 1
        self._leave_views(arms)
        self.confirm[arms] = 0
        found = found.clone()
        found[f[bad]] = False
        return found

    def _second_view(self, idx, u):
        """The second confirming view of arms idx whose first looked along u (k, 3): u turned by
        ``confirm_turn_deg`` about the estimate, towards the shaft's line if the arm can take that
        pose, else away from it. Returns (directions (k, 3), reachable (k,)), or None when the
        rule has one view."""
        turn = math.radians(self.section["confirm_turn_deg"])
        if turn <= 0.0:
            return None
        mean, _ = self.posterior.mean_cov(idx)
        shaft = mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        perp = shaft - (shaft * u).sum(-1, keepdim=True) * u
        # (looking down the shaft already: any direction across it)
        perp = torch.where(perp.norm(dim=-1, keepdim=True) > 0.05, perp, across(u))
        perp = perp / perp.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        stand = 1e-3 * self.section["approach_standoff_mm"]
        reach = self.planner.reach.ok
        towards, away = (math.cos(turn) * u + sign * math.sin(turn) * perp for sign in (1.0, -1.0))
        ok_t, ok_a = (reach(mean - stand * view, view) & self._in_box((mean - stand * view)[:, None], idx)[:, 0]
                      for view in (towards, away))
        return torch.where(ok_t[:, None], towards, away), ok_t | ok_a

    def _step_towards(self, q, tip, axis, goal_tip, goal_axis, q_last=None):
        """Joint setpoints (k, 6): damped least squares of the probe tip and axis towards the goal,
        the tip's setpoint moving at most step_mm from the last one (``q_last``, else from the
        tip) and at most max_lead_mm ahead of the tip, the axis turning at most turn_deg.

        The arm trails its setpoints (it is a servo): stepped from where the arm is, it moves only
        part of step_mm per cycle (on the simulated arm 9.9 of 12 mm). Stepping the setpoint
        itself with max_lead_mm above step_mm moves it faster (11.5 mm at a lead of 14), the lead
        keeping the command within the envelope's tip limit however far the arm falls behind; the
        shipped lead equals step_mm, the arm's own pace, because the faster passes found no more
        sources (docs/results_poisson.md)."""
        s = self.section
        base = tip if q_last is None else self.kin.probe_tip_axis(q_last)[0]
        err = goal_tip - base
        dist = err.norm(dim=-1, keepdim=True)
        step = 1e-3 * s["step_mm"]
        tip_t = base + err * (step / dist.clamp_min(1e-12)).clamp_max(1.0)
        lead = tip_t - tip
        ln = lead.norm(dim=-1, keepdim=True)
        tip_t = tip + lead * (1e-3 * s["max_lead_mm"] / ln.clamp_min(1e-12)).clamp_max(1.0)
        axis_t = _rotate_towards(axis, goal_axis, math.radians(s["turn_deg"]))
        w = s["rotation_weight_m"]
        # (J^T J + D) dq = J^T e - C (q - q_mid): damped least squares whose damping D also holds
        # back the roll, with a weak pull C of the roll and the wrist towards the middle of their
        # range. Roll about the probe axis does not change the pose the planner asks for, so
        # without these the minimal-norm steps let it (and then the wrist) drift into their limits.
        damp, pull = self._ik_weights
        qk = q
        for _ in range(s["ik_iterations"]):
            pose, jac = self.kin._probe_pose_jacobian(qk)
            tip_k, ax_k = pose[:, :3, 3], pose[:, :3, 2]
            e_p = tip_t - tip_k
            cross = torch.cross(ax_k, axis_t, dim=-1)
            sin_a = cross.norm(dim=-1, keepdim=True)
            ang = torch.atan2(sin_a, (ax_k * axis_t).sum(-1, keepdim=True))
            e_r = cross / sin_a.clamp_min(1e-12) * ang
            # only turns across the axis change it: project the angular rows
            proj = self._eye6[:3, :3] - ax_k[:, :, None] * ax_k[:, None, :]
            j_ang = torch.matmul(proj, jac[:, 3:])
            jm = torch.cat([jac[:, :3], w * j_ang], 1)
            e = torch.cat([e_p, w * e_r], -1).unsqueeze(-1)
            qk = self._limited_step(qk, jm, e, damp, pull)
        return qk

    def _limited_step(self, qk, jm, e, damp, pull):
        """One damped least-squares step within the joint limits. A joint the step would push
        through its limit is put on the limit and the others are solved again for what is left
        of the error (a few passes): clamping the free solution instead would keep the other
        joints' share of a move the clamped joint no longer makes, and with the wrist on its
        limit such steps can carry the tip away from the goal for good."""
        fixed = torch.zeros_like(qk, dtype=torch.bool)
        fixed_dq = torch.zeros_like(qk)
        for _ in range(3):
            free = (~fixed).to(qk.dtype)
            jf = jm * free[:, None, :]
            rest = e - torch.matmul(jm, fixed_dq.unsqueeze(-1))
            jtj = torch.matmul(jf.transpose(1, 2), jf) + damp + torch.diag_embed(1.0 - free)
            rhs = torch.matmul(jf.transpose(1, 2), rest).squeeze(-1) - free * pull * (qk - self._q_mid)
            dq = torch.linalg.solve(jtj, rhs.unsqueeze(-1)).squeeze(-1) * free + fixed_dq
            qn = qk + dq
            over = ~fixed & ((qn > self.upper) | (qn < self.lower))
            if not bool(over.any()):
                break
            fixed = fixed | over
            fixed_dq = torch.where(fixed, torch.max(torch.min(qn, self.upper), self.lower) - qk, fixed_dq)
        return torch.max(torch.min(qk + dq, self.upper), self.lower)

    # -- what the node reads -------------------------------------------------------------------

    @property
    def estimate(self):
        """The posterior mean as an ``AngleEstimate`` (N, ...) (sigma_mm: sqrt of the covariance's trace)."""
        mean, cov = self.posterior.mean_cov()
        act, _ = self.posterior.activity()
        sigma = torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1))
        q = self.setpoint
        tip, axis = self.kin.probe_tip_axis(q)
        rel = (mean - tip) * 1e3
        dist = rel.norm(dim=-1)
        angle = torch.acos(((rel * axis).sum(-1) / dist.clamp_min(1e-12)).clamp(-1.0, 1.0))
        return AngleEstimate(mean, act, cov, sigma, angle, dist, torch.zeros_like(dist),
                             self.posterior.readings.clone(), self.has_estimate.clone())

    def summary(self, arm=0, points=200):
        """One arm's posterior for markers and reports: mean (3,) m, covariance (3, 3) mm^2, 95 %
        radius (mm), activity mean and 5-95 % range, ``points`` (k, 3) m with weights (k,)."""
        idx = torch.tensor([arm], device=self.device)
        mean, cov = self.posterior.mean_cov(idx)
        act, rng = self.posterior.activity(idx)
        w = self.posterior.weights(idx)[0]
        order = torch.argsort(w, descending=True)[:points]
        return {"mean_m": mean[0].tolist(), "cov_mm2": cov[0].tolist(),
                "radius95_mm": float(self.posterior.radius(0.95, idx)[0]),
                "activity": float(act[0]), "activity_range": rng[0].tolist(),
                "points_m": (1e-3 * self.posterior.theta[arm, order, :3]).tolist(),
                "weights": w[order].tolist(), "near_tip": float(self.last_near[arm]),
                "readings": int(self.posterior.readings[arm]), "counts": float(self.posterior.total_counts[arm])}


class HybridBayesController(BayesController):
    """The paper's Phase I scanning, then the Bayesian searcher as Phase II."""

    mode = "hybrid_bayes"
    use_scan = True
