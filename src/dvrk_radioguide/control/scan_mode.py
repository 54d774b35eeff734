"""The paper's adaptive-scanning baseline (mode ``scan``) and the Phase I parts every mode shares.

``PhaseOneController`` owns the scanner (``scanner.Scanner``), the probe history, the angle
module and the stop rule for N arms. ``ScanController`` (``scan``) runs scanning rounds all
the way to the source, advancing after each round, until the stop rule declares the source
localised (at a round's end, from the angle module's fit of everything seen so far) or the step
cap is hit.

A policy mode (``policy_modes``) subclasses ``PhaseOneController``: ``scanner.act(obs)`` runs
Phase I with the paper's rule until ``scanner.finished`` (``scanner.finish_step`` tells when);
``estimate_after_round`` gives the angle module's first estimate from Phase I's data; from then on
the mode appends each observation to ``self.history`` itself, refits
(``self.angle.fit_history``, warm-started from ``estimate``), feeds the estimate to its policy and
applies ``self.stop_rule``.
"""
import math

import torch

from ..config import Field
from .angle_module import AngleEstimate, AngleModule
from .controller import PHASE_DONE, PHASE_SCAN, Controller, ControllerError, Decision
from .observation import ProbeHistory
from .scanner import ACTION_BACKTRACK, ACTION_CONTINUE, ACTION_HOLD, ACTION_TURN, Scanner
from .stop_rule import StopRule

SCAN_SCHEMA = {
    "max_steps": Field(int, 600, "step cap: the arm is done after this many control steps", low=1, high=1000000),
    "history_capacity": Field(int, 156, "probe samples per arm the angle module fits (the latest)", low=8, high=100000),
    "warm_start": Field(bool, True, "also start each fit from the previous estimate"),
    "turn_on_edge": Field(bool, True, "a peak on the grid's edge: reorient without advancing, same alpha"),
    "backtrack_fraction": Field(float, 0.5, "a round's peak below this fraction of the best earlier round's: "
                                "go back there and rescan from alpha0 (0: off)", low=0.0, high=1.0),
}


class PhaseOneController(Controller):
    """Shared parts: scanner + probe history + angle module + stop rule for N arms.

    ``estimate`` holds each arm's latest angle-module result (an ``AngleEstimate`` of (N, ...)
    tensors; sigma_mm = inf and ok = False where there is none yet).
    """

    def __init__(self, n, kinematics, probe_params, noise, config, history_capacity, record_rounds):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ControllerError("n must be an integer >= 1, got %r" % (n,))
        self.n = n
        self.cfg = config
        self.kin = kinematics
        self.params = probe_params
        self.noise = noise
        self.dtype, self.device = kinematics.dtype, kinematics.device
        self.history = ProbeHistory(n, history_capacity, self.dtype, self.device)
        self.scanner = Scanner(kinematics, probe_params, n, config["scanner"], history=self.history,
                               record_rounds=record_rounds, noise=noise)
        self.angle = AngleModule(probe_params, noise, config["angle_module"], self.dtype, self.device)
        self.stop_rule = StopRule(probe_params, config["stop_rule"])
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        self._est = {
            "source": z(n, 3), "activity": torch.full((n,), probe_params.activity_scale, dtype=self.dtype,
                                                      device=self.device),
            "cov_mm2": torch.full((n, 3, 3), math.inf, dtype=self.dtype, device=self.device),
            "sigma_mm": torch.full((n,), math.inf, dtype=self.dtype, device=self.device),
            "angle_rad": z(n), "distance_mm": torch.full((n,), math.inf, dtype=self.dtype, device=self.device),
            "chi2": torch.full((n,), math.inf, dtype=self.dtype, device=self.device),
            "n_used": torch.zeros(n, dtype=torch.long, device=self.device),
            "ok": torch.zeros(n, dtype=torch.bool, device=self.device),
        }
        self.has_estimate = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.done = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.localized = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.steps = torch.zeros(n, dtype=torch.long, device=self.device)
        self.warm_start = True

    @property
    def estimate(self):
        return AngleEstimate(**self._est)

    def _mask(self, mask):
        if mask is None:
            return torch.ones(self.n, dtype=torch.bool, device=self.device)
        mask = torch.as_tensor(mask, device=self.device) != 0
        if tuple(mask.shape) != (self.n,):
            raise ControllerError("mask must have shape (%d,), got %s" % (self.n, tuple(mask.shape)))
        return mask

    def reset(self, obs, mask=None):
        mask = self._mask(mask)
        self.scanner.reset(obs, mask)
        self.done &= ~mask
        self.localized &= ~mask
        self.has_estimate &= ~mask
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        self._est["sigma_mm"][mask] = math.inf
        self._est["ok"][mask] = False

    def estimate_after_round(self, idx, tip):
        """Fit the arms ``idx`` that just finished a round; starts: the round's peak guess (tip +
        implied distance * peak axis) and, with warm start, their previous estimate."""
        sc = self.scanner
        axis = sc.last_peak_axis[idx]
        starts = [self.angle.initial_guess(tip, axis, sc.last_distance_mm[idx])]
        if self.warm_start:
            prev = torch.where(self.has_estimate[idx].unsqueeze(-1), self._est["source"][idx], starts[0])
            starts.append(prev)
        est = self.angle.fit_history(self.history, torch.stack(starts, 1), tip, axis, index=idx)
        for name, value in zip(AngleEstimate._fields, est):
            self._est[name][idx] = value
        self.has_estimate[idx] = True
        return est


class ScanController(PhaseOneController):
    """The adaptive-scanning baseline: scan rounds until the stop rule fires or the step cap.

    Between rounds (all beyond the paper's Phase I, which fixes only the first rounds; each can be
    turned off in section ``scan``): a peak on the grid's edge means the direction was not
    bracketed, so the probe turns without advancing (``turn_on_edge``); a round whose blurred peak
    fell below ``backtrack_fraction`` of the best earlier round's means the probe passed or lost
    the source, so it returns to that round's peak pose and rescans from alpha0.
    """

    mode = "scan"

    def __init__(self, n, kinematics, probe_params, noise, config):
        scan = config["scan"]
        g2 = config["scanner"]["grid_size"] ** 2
        rounds = scan["max_steps"] // (g2 + 1) + 1
        super().__init__(n, kinematics, probe_params, noise, config,
                                             scan["history_capacity"], rounds)
        self.max_steps = scan["max_steps"]
        self.warm_start = scan["warm_start"]
        self.turn_on_edge = scan["turn_on_edge"]
        self.backtrack_fraction = scan["backtrack_fraction"]

    def round_policy(self, action):
        """Actions for the arms at a round's end (before the stop rule, which overrides)."""
        sc = self.scanner
        if self.turn_on_edge:
            action = torch.where(sc.last_on_edge, torch.full_like(action, ACTION_TURN), action)
        if self.backtrack_fraction > 0:
            lost = sc.last_peak_cps < self.backtrack_fraction * sc.prev_best_cps
            action = torch.where(lost, torch.full_like(action, ACTION_BACKTRACK), action)
        return action

    def act(self, obs):
        sc = self.scanner
        round_end = sc.observe(obs)
        action = torch.full((self.n,), ACTION_CONTINUE, dtype=torch.long, device=self.device)
        if bool(round_end.any()):
            action = self.round_policy(action)
        # Only arms whose round peak is bright enough for the stop rule are fitted (a dimmer
        # one cannot be declared, so its fit would change nothing; their estimate is not refreshed).
        bright = round_end & (sc.last_peak_cps >= self.stop_rule.cfg["min_cps"])
        if bool(bright.any()):
            idx = torch.nonzero(bright).flatten()
            tip = torch.as_tensor(obs.tip, dtype=self.dtype, device=self.device)[idx]
            est = self.estimate_after_round(idx, tip)
            found = self.stop_rule.decide(est, sc.last_peak_cps[idx])
            self.localized[idx] = self.localized[idx] | found
            action[idx] = torch.where(found, torch.full_like(idx, ACTION_HOLD), torch.full_like(idx, ACTION_CONTINUE))
        q = sc.command(action)
        self.steps = self.steps + (~self.done).to(self.steps.dtype)
        capped = ~self.done & (self.steps >= self.max_steps)
        sc.stop(capped)
        self.done = self.done | capped | sc.finished
        phase = torch.where(self.done, torch.full_like(self.steps, PHASE_DONE), torch.full_like(self.steps, PHASE_SCAN))
        return Decision(q, self.done.clone(), self.localized.clone(), phase)
