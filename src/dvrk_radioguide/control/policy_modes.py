"""The policy modes: ``hybrid`` (Phase I scan, then the PPO policy) and ``drl`` (the policy alone).

Both are ``PhaseOneController``s (``scan_mode.py``; ``modes.py`` registers them). One control cycle is split in
two so that the PPO training environment runs exactly the code the robot node runs:

- ``prepare(obs)`` -> (x, need): Phase I arms take their scanner step (the paper's rule: at
  least ``min_rounds`` rounds, more while the peak is on the grid's edge, at most
  ``max_rounds``); an arm finishing Phase I gets the angle module's first estimate from Phase
  I's history. Phase II arms append the observation to the history, refit every
  ``refit_every`` steps (warm-started from their estimate, ``refit_iterations`` LM iterations)
  and apply the stop rule after each refit (reading level: the Kalman-filtered CPS). x (N, D)
  is the policy observation of every arm (all zeros when no arm needs one this cycle), ``need``
  (N,) the arms that take a policy action now.
- ``command(u)`` -> ``Decision``: the Phase II arms move by the action (``PolicyObservation.
  setpoint``), the Phase I arms by their scanner setpoint, done arms hold.

``act(obs)`` = ``prepare`` + the policy's deterministic action + ``command``.

Settle (not learned, ``settle_distance_mm``; off in training): once the estimate is sure
(sigma_mm <= ``settle_sigma_mm``) and within ``settle_distance_mm`` of the tip, the arm takes the
bounded least-squares step to the point ``goal_standoff_mm`` short of the estimate with the axis
on it, so the source ends up just ahead of the probe face where the stop rule can see it (the
policy, trained to reach 5 mm, tends to pass the source). These steps are Phase II steps.

An arm is done when the stop rule declares it localised or after ``max_phase2_steps`` Phase II
steps. ``drl`` skips Phase I: its first estimate is a guess ``init_distance_mm`` along the probe
axis (no fit, ok False), refitted from the history as it grows.
"""
import math

import torch

from .. import paths
from ..config import Field
from .angle_module import AngleEstimate, AngleModule
from .controller import PHASE_DONE, PHASE_POLICY, PHASE_SCAN, ControllerError, Decision
from .policy_file import load_policy
from .policy_network import PolicyError
from .policy_observation import PolicyObservation
from .scan_mode import PhaseOneController
from .scanner import ACTION_CONTINUE, ACTION_FINISH, implied_distance_mm

_COMMON = {
    "policy_path": Field(str, "policies/hybrid_ppo.pt", "policy file (relative paths: the package root)"),
    "history_capacity": Field(int, 156, "probe samples per arm the refits use (the latest)", low=8, high=100000),
    "refit_every": Field(int, 2, "Phase II: refit the estimate every this many steps", low=1, high=1000),
    "refit_iterations": Field(int, 10, "LM iterations of a Phase II refit (warm-started)", low=1, high=500),
    "refit_restarts": Field(int, 2, "extra LM starts of a Phase II refit", low=0, high=14),
    "max_phase2_steps": Field(int, 150, "policy steps before the arm is done (the paper's 150)", low=1, high=100000),
    "settle_distance_mm": Field(float, 10.0, "settle (not learned): estimate this close and sure -> the arm steps "
                                "straight to the standoff point, axis on the estimate (0: off)", low=0.0, high=100.0),
    "settle_sigma_mm": Field(float, 1.5, "settle only when the estimate's sigma_mm is at most this", low=0.0,
                             high=100.0),
}

HYBRID_SCHEMA = dict(_COMMON)
DRL_SCHEMA = dict(_COMMON)
DRL_SCHEMA["init_distance_mm"] = Field(float, 50.0, "first guess: this far along the start probe axis (mm)",
                                       low=1.0, high=500.0)


def _any(mask):
    """``bool(mask.any())``, in one torch call where the mask has one element (a batch of one)."""
    return bool(mask) if mask.numel() == 1 else bool(mask.any())


class PolicyController(PhaseOneController):
    """Shared Phase II machinery; ``use_scan`` selects hybrid (True) or drl (False).

    ``policy``: a ``policy.Policy`` (default: the file of the mode's ``policy_path``); the
    training environment passes its own. ``obs_config`` overrides the policy's observation
    config (for a controller that is only fed actions from outside).
    """

    use_scan = True

    def __init__(self, n, kinematics, probe_params, noise, config, policy=None, obs_config=None):
        section = config[self.mode]
        super().__init__(n, kinematics, probe_params, noise, config,
                                               section["history_capacity"], config["scanner"]["max_rounds"])
        self.section = section
        if policy is None and obs_config is None:
            policy = load_policy(paths.resolve(section["policy_path"]))
        self.policy = policy
        obs_config = policy.obs_config if obs_config is None else obs_config
        self.features = PolicyObservation(n, kinematics, probe_params, obs_config)
        if policy is not None and policy.obs_size != self.features.size:
            raise PolicyError("policy %s expects observations of size %d, the controller builds %d"
                              % (policy.meta.get("path", "<memory>"), policy.obs_size, self.features.size))
        refit_cfg = dict(config["angle_module"], iterations=section["refit_iterations"],
                         restarts=section["refit_restarts"])
        self.refit_module = AngleModule(probe_params, noise, refit_cfg, self.dtype, self.device)
        self.max_phase2_steps = section["max_phase2_steps"]
        self.refit_every = section["refit_every"]
        zb = lambda: torch.zeros(n, dtype=torch.bool, device=self.device)  # noqa: E731
        self.in_phase2 = zb()
        self.need = zb()
        self.p2_steps = torch.zeros(n, dtype=torch.long, device=self.device)
        self.setpoint = torch.zeros(n, 6, dtype=self.dtype, device=self.device)
        self._obs = None
        self._scan_q = None
        self.last_refit = zb()      # arms refitted (or given their first estimate) in the last prepare
        self.last_round_end = zb()  # arms at a scan round's end in the last prepare
        self._need_any, self._need_of = False, None  # need.any() of the last prepare, and that need
        # the phase codes as (N,) tensors, for command's torch.where (no per-cycle full_like)
        self._phase_codes = {c: torch.full((n,), c, dtype=torch.long, device=self.device)
                             for c in (PHASE_SCAN, PHASE_POLICY, PHASE_DONE)}

    # -- episodes ---------------------------------------------------------------------------------

    def reset(self, obs, mask=None):
        mask = self._mask(mask)
        if self.use_scan:
            super().reset(obs, mask)
        else:
            self.done &= ~mask
            self.localized &= ~mask
            self.has_estimate &= ~mask
            self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
            self.history.reset(mask)
            self.history.append(obs.tip, obs.axis, obs.cps_raw, mask)
            idx = torch.nonzero(mask).flatten()
            tip = torch.as_tensor(obs.tip, dtype=self.dtype, device=self.device)[idx]
            axis = torch.as_tensor(obs.axis, dtype=self.dtype, device=self.device)[idx]
            d = torch.full((idx.shape[0],), self.section["init_distance_mm"], dtype=self.dtype, device=self.device)
            self._est["source"][idx] = self.angle.initial_guess(tip, axis, d)
            self._est["activity"][idx] = self.params.activity_scale
            self._est["sigma_mm"][idx] = math.inf
            self._est["ok"][idx] = False
        self._est["activity"][mask] = self.params.activity_scale
        self.in_phase2 = torch.where(mask, torch.full_like(self.in_phase2, not self.use_scan), self.in_phase2)
        self.p2_steps = torch.where(mask, torch.zeros_like(self.p2_steps), self.p2_steps)
        q = torch.as_tensor(obs.q, dtype=self.dtype, device=self.device)
        self.setpoint = torch.where(mask[:, None], q, self.setpoint)
        self.features.reset(obs, mask)

    # -- one cycle ----------------------------------------------------------------------------

    def refit(self, idx, tip, axis):
        """Warm-started refit of arms ``idx`` (drl also restarts from its axis guess)."""
        # starts: the previous estimate, and a guess along the axis at the distance the filtered
        # reading implies (the lower cost wins; it pulls a fit back from a run-away estimate)
        level = torch.as_tensor(self._obs.cps_filtered, dtype=self.dtype, device=self.device)[idx]
        starts = [self._est["source"][idx], self.angle.initial_guess(tip, axis, implied_distance_mm(level, self.params))]
        est = self.refit_module.fit_history(self.history, torch.stack(starts, 1), tip, axis, index=idx,
                                            init_activity=self._est["activity"][idx])
        for name, value in zip(AngleEstimate._fields, est):
            self._est[name][idx] = value
        self.has_estimate[idx] = True
        return est

    def prepare(self, obs):
        """Phase I steps, Phase I -> II hand-over, refits and the stop rule; returns (x, need)."""
        dt, dev = self.dtype, self.device
        self._obs = obs
        tip = torch.as_tensor(obs.tip, dtype=dt, device=dev)
        axis = torch.as_tensor(obs.axis, dtype=dt, device=dev)
        live = ~self.done
        scanning = live & ~self.in_phase2
        phase2 = live & self.in_phase2
        self.last_refit = torch.zeros_like(self.done)
        self.last_round_end = torch.zeros_like(self.done)
        self._scan_q = None
        if self.use_scan and _any(scanning):
            sc = self.scanner
            round_end = sc.observe(obs) & scanning
            self.last_round_end = round_end
            if _any(round_end):
                action = sc.phase1_action(round_end)
                finishing = round_end & (action == ACTION_FINISH)
                if _any(finishing):
                    idx = torch.nonzero(finishing).flatten()
                    self.estimate_after_round(idx, tip[idx])
                    self.last_refit[idx] = True
            else:  # no round ends: every arm goes on with its grid (what phase1_action gives)
                action = torch.full_like(sc.k, ACTION_CONTINUE)
                finishing = torch.zeros_like(self.done)
            self._scan_q = sc.command(action)
            entering = finishing
        else:
            entering = torch.zeros_like(self.done)
        if _any(phase2):
            self.history.append(obs.tip, obs.axis, obs.cps_raw, phase2)
            due = phase2 & (self.p2_steps % self.refit_every == 0) & (self.history.n_valid() >= self.angle.cfg["min_samples"])
            if _any(due):
                idx = torch.nonzero(due).flatten()
                est = self.refit(idx, tip[idx], axis[idx])
                self.last_refit[idx] = True
                level = torch.as_tensor(obs.cps_filtered, dtype=dt, device=dev)[idx]
                found = self.stop_rule.decide(est, level)
                self.localized[idx] = self.localized[idx] | found
                self.done[idx] = self.done[idx] | found
        self.features.update(obs)
        self.need = phase2 & ~self.done
        self._need_any = need_any = _any(self.need)
        self._need_of = self.need
        if need_any:
            x = self.features.build(obs, self.estimate, self.has_estimate)
        else:  # no arm takes a policy action this cycle (all scanning or done): nothing to build
            x = torch.zeros(self.n, self.features.size)
        self.settle = torch.zeros_like(self.need)
        if self.section["settle_distance_mm"] > 0 and need_any:
            est = self._est
            rel = (est["source"] - tip).norm(dim=-1) * 1e3
            self.settle = self.need & self.has_estimate & est["ok"] & (est["sigma_mm"] <= self.section["settle_sigma_mm"]) \
                & (rel <= self.section["settle_distance_mm"])
        self._settle_obs = obs
        self._entering = entering
        return x, self.need.clone()

    def command(self, u):
        """The Decision for pre-squash actions ``u`` (N, 6) (rows of arms not in ``need`` are ignored)."""
        if self._obs is None:
            raise ControllerError("command() before prepare()")
        q = torch.as_tensor(self._obs.q, dtype=self.dtype, device=self.device)
        need = self.need
        setpoint = self.setpoint
        need_any = self._need_any if self._need_of is need else _any(need)
        if need_any:
            u = torch.as_tensor(u, dtype=self.dtype, device=self.device)
            if _any(self.settle):
                # settle: the tip to the standoff point and the axis onto the estimate, in one
                # bounded least-squares step (the observation's joint-step features)
                o = self._settle_obs
                step = self.features.settle_step(q, o.tip, o.axis, self._est["source"]).clamp(-0.999, 0.999)
                u = torch.where(self.settle[:, None], torch.atanh(step), u)
            setpoint = torch.where(need[:, None], self.features.setpoint(q, u), setpoint)
        scanning = ~self.done & ~self.in_phase2
        if self._scan_q is not None:
            setpoint = torch.where(scanning[:, None], self._scan_q, setpoint)
        self.setpoint = setpoint
        codes = self._phase_codes
        phase = torch.where(need, codes[PHASE_POLICY], torch.where(scanning, codes[PHASE_SCAN], codes[PHASE_DONE]))
        self.steps = self.steps + (~self.done).to(self.steps.dtype)
        self.p2_steps = self.p2_steps + need.to(self.p2_steps.dtype)
        capped = need & (self.p2_steps >= self.max_phase2_steps)
        self.in_phase2 = self.in_phase2 | self._entering
        decision = Decision(setpoint.clone(), self.done.clone(), self.localized.clone(), phase)
        self.done = self.done | capped
        self._obs = None
        return decision

    def act(self, obs):
        x, need = self.prepare(obs)
        if self.policy is None:
            raise ControllerError("this %s controller has no policy: feed actions with prepare()/command()" % self.mode)
        u = self.policy.act(x) if self._need_any else torch.zeros(self.n, 6)
        return self.command(u)


class HybridController(PolicyController):
    """Phase I adaptive scanning (the paper's rule), then the PPO policy."""

    mode = "hybrid"
    use_scan = True


class DrlController(PolicyController):
    """The PPO policy alone from the start pose (the paper's DRL baseline)."""

    mode = "drl"
    use_scan = False
