"""Localisation modes behind one factory: ``make_controller(mode, ...)`` returns a ``Controller``.

``scan`` is the paper's adaptive-scanning baseline: scanning rounds (``scanner.Scanner``) all the
way to the source, advancing after each round, until the stop rule declares the source localised
(at a round's end, from the angle module's fit of everything seen so far) or the step cap is hit.

The building blocks are shared so that a policy mode needs no change to the scanner:
``PhaseOneController`` owns the scanner, the probe history, the angle module and the stop rule.
A ``hybrid`` mode subclasses it: ``scanner.act(obs)`` runs Phase I with the paper's rule until
``scanner.finished`` (``scanner.finish_step`` tells when); ``estimate_after_round`` gives the
angle module's first estimate from Phase I's data; from then on the mode appends each observation
to ``self.history`` itself, refits (``self.angle.fit_history``, warm-started from ``estimate``),
feeds the estimate to its policy and applies ``self.stop_rule``. A ``drl`` mode does the same
without Phase I. Register a mode (and its config section) with ``register_mode``.
"""
import math
import os

import torch

from .angle_module import ANGLE_MODULE_SCHEMA, AngleEstimate, AngleModule
from ..config import ConfigError, Field, load_config, package_file, validate_section
from .controller import PHASE_DONE, PHASE_SCAN, Controller, Decision
from .observation import ProbeHistory
from .scanner import (ACTION_BACKTRACK, ACTION_CONTINUE, ACTION_HOLD, ACTION_TURN, SCANNER_SCHEMA, Scanner,
                      ScannerError, check_scanner_config)
from .stop_rule import STOP_RULE_SCHEMA, StopRule

DEFAULT_CONFIG = package_file("config", "controller.yaml")

SCAN_SCHEMA = {
    "max_steps": Field(int, 600, "step cap: the arm is done after this many control steps", low=1, high=1000000),
    "history_capacity": Field(int, 156, "probe samples per arm the angle module fits (the latest)", low=8, high=100000),
    "warm_start": Field(bool, True, "also start each fit from the previous estimate"),
    "turn_on_edge": Field(bool, True, "a peak on the grid's edge: reorient without advancing, same alpha"),
    "backtrack_fraction": Field(float, 0.5, "a round's peak below this fraction of the best earlier round's: "
                                "go back there and rescan from alpha0 (0: off)", low=0.0, high=1.0),
}

#: Config sections of config/controller.yaml, name -> schema (modes add theirs).
SCHEMAS = {"scanner": SCANNER_SCHEMA, "angle_module": ANGLE_MODULE_SCHEMA, "stop_rule": STOP_RULE_SCHEMA,
           "scan": SCAN_SCHEMA}

#: mode name -> Controller class.
MODES = {}


class ControllerError(ValueError):
    """A mode, config or input the controllers cannot use."""


def register_mode(name, cls, section_schema=None):
    """Make ``make_controller(name, ...)`` build ``cls``; ``section_schema`` adds a config section."""
    MODES[name] = cls
    if section_schema is not None:
        SCHEMAS[name] = section_schema


def load_controller_config(path=None):
    """Load and validate config/controller.yaml (or ``path``): section name -> values."""
    path = DEFAULT_CONFIG if path is None else os.fspath(path)
    cfg = load_config(path, SCHEMAS)
    return _cross_check(cfg, path)


def controller_config(config=None):
    """A full, validated config from None (the shipped file), a path, or a dict of sections
    (missing sections and keys take their defaults)."""
    if config is None or isinstance(config, (str, os.PathLike)):
        return load_controller_config(config)
    if not isinstance(config, dict):
        raise ConfigError("controller config must be None, a path or a dict of sections, got %r" % (config,))
    unknown = sorted(set(config) - set(SCHEMAS))
    if unknown:
        raise ConfigError("controller config: unknown section(s) %s; known sections: %s"
                          % (unknown, ", ".join(sorted(SCHEMAS))))
    cfg = {name: validate_section(config.get(name), schema, "controller config: %s" % name)
           for name, schema in SCHEMAS.items()}
    return _cross_check(cfg, "controller config")


def _cross_check(cfg, where):
    try:
        check_scanner_config(cfg["scanner"])
    except ScannerError as exc:
        raise ConfigError("%s: %s" % (where, exc))
    am = cfg["angle_module"]
    if am["init_distance_max_mm"] < am["init_distance_min_mm"]:
        raise ConfigError("%s: angle_module.init_distance_max_mm must be >= init_distance_min_mm" % where)
    return cfg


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
        super(ScanController, self).__init__(n, kinematics, probe_params, noise, config,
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


register_mode("scan", ScanController)

def _same_device(a, b):
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


_LATER = {}


class EnvelopedController(Controller):
    """A mode's controller behind the safety envelope (``safety.BatchedSafetyEnvelope``).

    Every setpoint the mode returns is filtered against the arm's measured joints; an arm whose
    command is refused holds its last setpoint and is done from then on, never localised (the
    robot node aborts there). ``refused`` (N,) says which arms were stopped. Other attributes
    are the mode's own.
    """

    def __init__(self, inner, envelope):
        self.inner = inner
        self.envelope = envelope
        self.mode = inner.mode
        n, dev = envelope.n, envelope.lower.device
        self.last_setpoint = torch.zeros(n, 6, dtype=envelope.lower.dtype, device=dev)
        self.refused = torch.zeros(n, dtype=torch.bool, device=dev)
        self.was_done = torch.zeros(n, dtype=torch.bool, device=dev)

    def __getattr__(self, name):  # the mode's estimate, scanner, step caps...
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self, obs, mask=None):
        self.inner.reset(obs, mask)
        m = self.inner._mask(mask) if hasattr(self.inner, "_mask") else (
            torch.ones(self.envelope.n, dtype=torch.bool, device=self.refused.device) if mask is None
            else torch.as_tensor(mask, device=self.refused.device) != 0)
        self.envelope.set_box(obs.tip, obs.axis, m)
        self.last_setpoint = torch.where(m.unsqueeze(-1), obs.q.to(self.last_setpoint.dtype), self.last_setpoint)
        self.refused &= ~m
        self.was_done &= ~m

    def act(self, obs):
        from .safety import STATUS_REFUSED

        decision = self.inner.act(obs)
        q, status = self.envelope.filter(obs.q, decision.q_setpoint, self.last_setpoint)
        self.refused = self.refused | (status == STATUS_REFUSED)
        # Refused, or done at an earlier cycle: hold the last setpoint sent (no creeping on after
        # a clipped final move).
        q = torch.where((self.refused | self.was_done).unsqueeze(-1), self.last_setpoint, q)
        self.last_setpoint = q
        done = torch.as_tensor(decision.done, device=q.device) | self.refused
        self.was_done = self.was_done | done
        localized = torch.as_tensor(decision.localized, device=q.device) & ~self.refused
        return Decision(q, done, localized, decision.phase)


def make_controller(mode, n, kinematics, probe_params, noise, config=None, device="cpu", safety=None,
                    control_period_s=0.1):
    """A ``Controller`` for ``n`` arms, behind the safety envelope.

    mode: a registered mode name ('scan', 'hybrid', 'drl'). kinematics: ``BatchedPsmKinematics`` (its dtype is
    used; its device must be ``device``). probe_params: the believed ``ProbeParams``. noise: the
    ``NoiseModel`` that weights readings in the angle module. config: None (config/controller.yaml),
    a path, or a dict of sections. safety: None (config/safety.yaml), a path, or an ``envelope``
    section dict; there is no way to leave the envelope out. control_period_s: one ``act`` cycle.
    """
    from .safety import BatchedSafetyEnvelope, load_safety_config
    if mode not in MODES:
        if mode in _LATER:
            raise ControllerError("mode %r (%s) is not implemented yet; available: %s"
                                  % (mode, _LATER[mode], ", ".join(sorted(MODES))))
        raise ControllerError("unknown mode %r; available: %s" % (mode, ", ".join(sorted(MODES))))
    if not _same_device(torch.device(device), kinematics.device):
        raise ControllerError("device %s differs from the kinematics' device %s" % (device, kinematics.device))
    cfg = controller_config(config)
    section = safety if isinstance(safety, dict) else load_safety_config(safety)
    envelope = BatchedSafetyEnvelope(kinematics, n, section, control_period_s=control_period_s)
    return EnvelopedController(MODES[mode](n, kinematics, probe_params, noise, cfg), envelope)


# The policy modes live in policy_modes.py (they build on PhaseOneController above).
from .policy_modes import DRL_SCHEMA, HYBRID_SCHEMA, DrlController, HybridController  # noqa: E402

register_mode("hybrid", HybridController, HYBRID_SCHEMA)
register_mode("drl", DrlController, DRL_SCHEMA)
