"""The localisation modes, in one explicit registry, and the factory every caller uses.

``make_controller(mode, n, ...)`` returns a ``Controller`` for ``n`` arms behind the safety
envelope (``enveloped.EnvelopedController``): the batched evaluation, the training and the robot
node all build their controllers here. A new mode is a ``Controller`` subclass (see
``controller.py``) added to ``MODES`` below, with its section of config/controller.yaml (if any)
added to ``SCHEMAS``.
"""
import os

import torch

from .. import paths
from ..config import ConfigError, load_config, validate_section
from .angle_module import ANGLE_MODULE_SCHEMA
from .bayes_mode import SECTIONS as BAYES_SECTIONS
from .bayes_mode import BayesController, HybridBayesController, check_bayes_config
from .controller import ControllerError
from .enveloped import EnvelopedController
from .policy_modes import DRL_SCHEMA, HYBRID_SCHEMA, DrlController, HybridController
from .safety import BatchedSafetyEnvelope, load_safety_config
from .scan_mode import SCAN_SCHEMA, ScanController
from .scanner import SCANNER_SCHEMA, ScannerError, check_scanner_config
from .stop_rule import STOP_RULE_SCHEMA

CONFIG_NAME = "controller.yaml"

#: mode name -> Controller class.
MODES = {
    "scan": ScanController,
    "hybrid": HybridController,
    "drl": DrlController,
    "bayes": BayesController,
    "hybrid_bayes": HybridBayesController,
}

#: Modes judged by probe time (their class says ``budgeted``): one step budget for the whole
#: run, no phase caps (``protocol.RunProtocol.step_caps``).
BUDGETED_MODES = tuple(sorted(name for name, cls in MODES.items() if getattr(cls, "budgeted", False)))

#: Sections of config/controller.yaml, name -> schema.
SCHEMAS = {
    "scanner": SCANNER_SCHEMA,
    "angle_module": ANGLE_MODULE_SCHEMA,
    "stop_rule": STOP_RULE_SCHEMA,
    "scan": SCAN_SCHEMA,
    "hybrid": HYBRID_SCHEMA,
    "drl": DRL_SCHEMA,
    # the Bayesian searcher's prior, posterior, planner and mode (one section for both modes)
    **BAYES_SECTIONS,
}


def load_controller_config(path=None):
    """Load and validate config/controller.yaml (or ``path``): section name -> values."""
    path = paths.config_file(CONFIG_NAME) if path is None else os.fspath(path)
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
    check_bayes_config(cfg)
    am = cfg["angle_module"]
    if am["init_distance_max_mm"] < am["init_distance_min_mm"]:
        raise ConfigError("%s: angle_module.init_distance_max_mm must be >= init_distance_min_mm" % where)
    return cfg


def _same_device(a, b):
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def make_controller(mode, n, kinematics, probe_params, noise, config=None, device="cpu", safety=None,
                    control_period_s=0.1):
    """A ``Controller`` for ``n`` arms, behind the safety envelope.

    mode: a registered mode name (``MODES``). kinematics: ``BatchedPsmKinematics`` (its dtype is
    used; its device must be ``device``). probe_params: the believed ``ProbeParams``. noise: the
    ``NoiseModel`` that weights readings in the angle module. config: None (config/controller.yaml),
    a path, or a dict of sections. safety: None (config/safety.yaml), a path, or an ``envelope``
    section dict; there is no way to leave the envelope out. control_period_s: one ``act`` cycle.
    """
    if mode not in MODES:
        raise ControllerError("unknown mode %r; available: %s" % (mode, ", ".join(sorted(MODES))))
    if not _same_device(torch.device(device), kinematics.device):
        raise ControllerError("device %s differs from the kinematics' device %s" % (device, kinematics.device))
    cfg = controller_config(config)
    section = safety if isinstance(safety, dict) else load_safety_config(safety)
    envelope = BatchedSafetyEnvelope(kinematics, n, section, control_period_s=control_period_s)
    cls = MODES[mode]
    extra = {"safety": section} if getattr(cls, "takes_safety", False) else {}
    return EnvelopedController(cls(n, kinematics, probe_params, noise, cfg, **extra), envelope)
