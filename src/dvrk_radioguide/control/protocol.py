"""The run protocol every controller follows, on the robot and in simulation: config/episodes.yaml.

``RunProtocol`` holds the sections the robot node needs as much as the evaluation: the start
pose (``start.joints``), the success rule and step caps (``success``: the paper's 5 mm within
150 Phase II steps, our Phase I cap; for a mode judged by probe time, its ``budgeted`` class
attribute true, one budget of ``budget_steps`` instead) and the named noise settings (``noise_setting("paper")``,
``noise_setting("poisson")``: the probe parameters and noise model a controller believes). The
target spread and the evaluation's sizes are in the same file; drawing targets from them is the
simulation's business (``sim.episodes.EpisodeSetup``, a ``RunProtocol``). The file's schema is
here, in one place, so that it is checked whole wherever it is read.
"""
import collections

import numpy as np

from .. import config, paths
from ..probe.counting_noise import NoiseModel
from ..probe.probe_model import ProbeParams
from ..robot import psm_model

CONFIG_NAME = "episodes.yaml"
NOISE_NAMES = ("paper", "poisson")

_NOISE_SECTION = {
    "activity_scale": config.Field(float, 1.0, "source activity relative to the paper's calibration source", low=0.0),
    "background_scale": config.Field(float, 1.0, "background relative to the paper's C2", low=0.0),
    "dwell_s": config.Field(float, 0.1, "counting time per reading in s", low=1e-6, high=3600.0),
}

SCHEMAS = {
    "start": {
        "joints": config.Field(list, [0.0, 0.0, 0.08, 0.0, 0.0, 0.0], "start joint configuration", length=6),
    },
    "target": {
        "distance_mm": config.Field(float, 45.0, "nominal target: distance from the start tip (mm)",
                                    low=0.0, high=500.0),
        "angle_deg": config.Field(float, 30.0, "nominal target: angle off the start probe axis (deg)",
                                  low=0.0, high=180.0),
        "azimuth_deg": config.Field(float, 90.0, "nominal target: azimuth about the axis from the probe x axis (deg)",
                                    low=-360.0, high=360.0),
    },
    "spread": {
        "sigmas_mm": config.Field(list, [30.0, 50.0, 70.0], "standard deviations of the target offsets (mm)", low=0.0),
        "min_start_distance_mm": config.Field(float, 5.0, "redraw targets closer than this to the start tip (mm)",
                                              low=0.0),
        "min_depth_mm": config.Field(float, 5.0, "redraw targets less than this far in front of the start "
                                                 "tip's detector face, along the start axis (mm)", low=-1000.0),
        "margin_rad": config.Field(float, 0.05, "joint-limit margin of the revolute joints (rad)", low=0.0, high=0.5),
        "margin_m": config.Field(float, 0.005, "joint-limit margin of the insertion (m)", low=0.0, high=0.05),
        "max_draws": config.Field(int, 200, "draws per target before giving up", low=1, high=100000),
    },
    "success": {
        "radius_mm": config.Field(float, 5.0, "success: probe tip within this distance of the source (mm)", low=0.0),
        "max_phase2_steps": config.Field(int, 150, "success only within this many steps after Phase I", low=1),
        "max_phase1_steps": config.Field(int, 1000, "cap on Phase I steps (the whole scan-mode episode)", low=1),
        "budget_steps": config.Field(int, 3000, "a mode judged by probe time (the Bayesian ones): its steps in all, "
                                                "no phase caps (3000: 300 s at 10 Hz)", low=1),
    },
    "noise_paper": _NOISE_SECTION,
    "noise_poisson": _NOISE_SECTION,
    "evaluation": {
        "runs": config.Field(int, 3200, "episodes per mode and spread", low=1),
        "seed": config.Field(int, 0, "seed of the targets and of the noise", low=0),
        "batch_size": config.Field(int, 64, "environments stepped together", low=1),
        "dtype": config.Field(str, "float64", "dtype of the evaluation", choices=("float64", "float32")),
    },
}

#: The probe parameters and noise model of a named noise setting, and what to state with results.
NoiseSetting = collections.namedtuple("NoiseSetting", "name params noise activity_scale background_scale dwell_s")


class ProtocolError(ValueError):
    """A protocol (start pose, step caps, noise setting) that cannot be used."""


class RunProtocol:
    """The validated contents of config/episodes.yaml that a run of any controller follows."""

    def __init__(self, sections=None):
        if sections is None:
            sections = {name: config.validate_section(None, schema, name) for name, schema in SCHEMAS.items()}
        self.sections = sections
        self.start_q = np.asarray(sections["start"]["joints"], dtype=float)
        if not psm_model.within_limits(self.start_q):
            raise ProtocolError("start.joints %s lies outside the joint limits" % self.start_q.tolist())
        success = sections["success"]
        self.radius_mm = success["radius_mm"]
        self.max_phase1_steps = success["max_phase1_steps"]
        self.max_phase2_steps = success["max_phase2_steps"]
        self.budget_steps = success["budget_steps"]

    def step_caps(self, budgeted, budget_steps=None):
        """(Phase I cap, Phase II cap, total cap or None) in control steps. A mode judged by probe
        time (``budgeted``) has one budget, ``budget_steps`` (default the protocol's), that either
        phase may use; the paper's modes keep their phase caps, and a given ``budget_steps`` adds
        a total cap. The node, the batched and the ROS-stack evaluations cut their runs by it."""
        if budgeted:
            total = self.budget_steps if budget_steps is None else int(budget_steps)
            return total, total, total
        return self.max_phase1_steps, self.max_phase2_steps, None if budget_steps is None else int(budget_steps)

    @classmethod
    def from_config(cls, path=None, **kw):
        path = paths.config_file(CONFIG_NAME) if path is None else path
        return cls(config.load_config(path, SCHEMAS), **kw)

    # -- noise ----------------------------------------------------------------------------
    def noise_setting(self, name, activity_scale=None, background_scale=None, dwell_s=None,
                      sigma_abs=None, sigma_rel=None, probe_config=None):
        """The named noise setting (``paper`` or ``poisson``), with optional overrides
        (``sigma_abs``/``sigma_rel``: the paper-like Gaussian's size); the probe model and the
        noise's defaults from ``probe_config`` (default config/probe.yaml: a calibrated probe's
        file, e.g. from calibrate_probe.py)."""
        if name not in NOISE_NAMES:
            raise ProtocolError("noise setting %r is not one of %s" % (name, list(NOISE_NAMES)))
        section = dict(self.sections["noise_" + name])
        for key, value in (("activity_scale", activity_scale), ("background_scale", background_scale),
                           ("dwell_s", dwell_s)):
            if value is not None:
                section[key] = _NOISE_SECTION[key].check("--%s" % key.replace("_", "-"), value)
        base = NoiseModel.from_config(probe_config)
        noise = NoiseModel(name, dwell_s=section["dwell_s"],
                           sigma_abs=base.sigma_abs if sigma_abs is None else sigma_abs,
                           sigma_rel=base.sigma_rel if sigma_rel is None else sigma_rel)
        params = ProbeParams.from_config(probe_config).replace(activity_scale=section["activity_scale"],
                                                   background_scale=section["background_scale"])
        return NoiseSetting(name, params, noise, section["activity_scale"], section["background_scale"],
                            section["dwell_s"])
