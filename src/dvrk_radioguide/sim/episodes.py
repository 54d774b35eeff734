"""The episode set-up, in one place: start pose, targets, noise settings, success rule, seeds.

Read from ``config/episodes.yaml`` (strict; reasons in ``docs/episodes.md``):

- every episode starts at ``start.joints``;
- its source sits at the nominal target (``target``: distance, angle off the probe axis and
  azimuth about it, in the start pose's probe frame) plus an isotropic normal offset of
  standard deviation sigma, redrawn while it is closer than ``min_start_distance_mm`` to the
  start tip, less than ``min_depth_mm`` in front of its detector face (outside the phantom the
  probe looks into) or unreachable (``reachable``);
- episode ``i`` of a (seed, sigma) draws from its own seeded stream, so its target does not
  depend on how many episodes are drawn or on the mode evaluated;
- ``noise_setting(name)`` gives the probe parameters and noise model of ``paper`` or ``poisson``;
- ``success`` holds the paper's rule (radius, steps after Phase I) and our Phase I cap.
"""
import collections
import math

import numpy as np
import torch

from .. import config
from ..robot import psm_model
from ..probe.counting_noise import NoiseModel
from ..probe.probe_model import ProbeParams

CONFIG_FILE = ("config", "episodes.yaml")
NOISE_NAMES = ("paper", "poisson")
#: Iterations of the reachability IK. On 1500 points drawn at sigma = 70 mm, 20, 30, 50 and 100
#: iterations accept the same points; 30 leaves a margin (an unreachable point costs all of them).
IK_ITERS = 30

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


class EpisodeError(ValueError):
    """An episode set-up or a request that cannot be met (e.g. targets that stay unreachable)."""


def _rotation_between(a, b):
    """Rotation matrices (k, 3, 3) turning unit vectors a (k, 3) onto b (k, 3) by the shortest way.

    Undefined for opposite vectors; those rows get the identity and ``valid`` False.
    """
    v = np.cross(a, b)
    c = np.einsum("ij,ij->i", a, b)
    valid = c > -1.0 + 1e-6
    skew = np.zeros((len(a), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -v[:, 2], v[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = v[:, 2], -v[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -v[:, 1], v[:, 0]
    factor = np.where(valid, 1.0 / np.maximum(1.0 + c, 1e-6), 0.0)
    rot = np.eye(3)[None] + skew + np.matmul(skew, skew) * factor[:, None, None]
    rot[~valid] = np.eye(3)
    return rot, valid


class EpisodeSetup(object):
    """The validated contents of ``config/episodes.yaml`` and what follows from them."""

    def __init__(self, sections=None, kinematics=None):
        if sections is None:
            sections = {name: config.validate_section(None, schema, name) for name, schema in SCHEMAS.items()}
        self.sections = sections
        self.start_q = np.asarray(sections["start"]["joints"], dtype=float)
        if not psm_model.within_limits(self.start_q):
            raise EpisodeError("start.joints %s lies outside the joint limits" % self.start_q.tolist())
        spread = sections["spread"]
        self.sigmas_mm = tuple(spread["sigmas_mm"])
        self.min_start_distance_m = spread["min_start_distance_mm"] / 1000.0
        self.min_depth_m = spread["min_depth_mm"] / 1000.0
        self.max_draws = spread["max_draws"]
        revolute = np.array([k == psm_model.REVOLUTE for k in psm_model.JOINT_TYPES])
        self.joint_margin = np.where(revolute, spread["margin_rad"], spread["margin_m"])
        if np.any((self.start_q < psm_model.JOINT_LOWER + self.joint_margin)
                  | (self.start_q > psm_model.JOINT_UPPER - self.joint_margin)):
            raise EpisodeError("start.joints %s is within the joint-limit margins" % self.start_q.tolist())
        success = sections["success"]
        self.radius_mm = success["radius_mm"]
        self.max_phase1_steps = success["max_phase1_steps"]
        self.max_phase2_steps = success["max_phase2_steps"]
        self.evaluation = dict(sections["evaluation"])
        self._kinematics = kinematics
        self._start = None

    @classmethod
    def from_config(cls, path=None, kinematics=None):
        path = config.package_file(*CONFIG_FILE) if path is None else path
        return cls(config.load_config(path, SCHEMAS), kinematics=kinematics)

    # -- geometry -------------------------------------------------------------------------
    @property
    def kinematics(self):
        """float64 CPU ``BatchedPsmKinematics`` used for the set-up (built on first use)."""
        if self._kinematics is None:
            from .simulator import default_kinematics

            self._kinematics = default_kinematics(torch.float64, "cpu")
        return self._kinematics

    def start_pose(self):
        """Probe-tip pose (4, 4) at the start joints (numpy)."""
        if self._start is None:
            q = torch.as_tensor(self.start_q[None], dtype=self.kinematics.dtype, device=self.kinematics.device)
            self._start = self.kinematics.probe_pose(q)[0].detach().cpu().numpy().astype(float)
        return self._start.copy()

    def nominal_target(self):
        """The nominal source position (3,) in metres, PSM_base."""
        pose = self.start_pose()
        t = self.sections["target"]
        angle, azimuth = math.radians(t["angle_deg"]), math.radians(t["azimuth_deg"])
        direction = (math.cos(angle) * pose[:3, 2]
                     + math.sin(angle) * (math.cos(azimuth) * pose[:3, 0] + math.sin(azimuth) * pose[:3, 1]))
        return pose[:3, 3] + t["distance_mm"] / 1000.0 * direction

    def reachable(self, points, return_q=False):
        """Which points (k, 3) the probe tip can be put on, within the joint limits less the margins.

        Two probe orientations are tried, each by batched damped-least-squares IK of the full
        probe pose seeded at the start joints: the probe axis along the line from the RCM (the
        PSM_base origin) through the point, i.e. looking down the instrument shaft, and the
        axis along the line from the start tip to the point (arriving head-on). Each is the
        start orientation turned by the shortest rotation onto that axis. A point is reachable
        if either IK converges (1e-6 m, 1e-6 rad, ``IK_ITERS`` iterations) to joints inside the
        shrunk limits.
        """
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
            raise EpisodeError("points must be a finite (k, 3) array, got shape %s" % (points.shape,))
        k = len(points)
        start = self.start_pose()
        ok_any = np.zeros(k, dtype=bool)
        q_found = np.tile(self.start_q, (k, 1))
        lower = psm_model.JOINT_LOWER + self.joint_margin
        upper = psm_model.JOINT_UPPER - self.joint_margin
        for origin in (np.zeros(3), start[:3, 3]):
            rows = np.nonzero(~ok_any)[0]
            if len(rows) == 0:
                break
            axis = points[rows] - origin
            norm = np.linalg.norm(axis, axis=1)
            usable = norm > 1e-9
            axis = axis / np.where(usable, norm, 1.0)[:, None]
            turn, valid = _rotation_between(np.tile(start[:3, 2], (len(rows), 1)), axis)
            poses = np.tile(np.eye(4), (len(rows), 1, 1))
            poses[:, :3, :3] = np.matmul(turn, start[:3, :3])
            poses[:, :3, 3] = points[rows]
            kin = self.kinematics
            q, ok = kin.ik_probe(torch.as_tensor(poses, dtype=kin.dtype, device=kin.device),
                                 torch.as_tensor(np.tile(self.start_q, (len(rows), 1)), dtype=kin.dtype,
                                                 device=kin.device), max_iters=IK_ITERS)
            q = q.detach().cpu().numpy().astype(float)
            ok = ok.cpu().numpy() & usable & valid & np.all((q >= lower) & (q <= upper), axis=1)
            ok_any[rows[ok]] = True
            q_found[rows[ok]] = q[ok]
        return (ok_any, q_found) if return_q else ok_any

    def acceptable(self, points):
        """Reachable, at least ``min_start_distance_mm`` from the start tip and in the phantom:
        at least ``min_depth_mm`` in front of the start tip's detector face."""
        points = np.asarray(points, dtype=float)
        start = self.start_pose()
        offset = points - start[:3, 3]
        far = (np.linalg.norm(offset, axis=1) >= self.min_start_distance_m) \
            & (offset.dot(start[:3, 2]) >= self.min_depth_m)
        out = np.zeros(len(points), dtype=bool)
        if far.any():
            out[far] = self.reachable(points[far])
        return out

    # -- targets --------------------------------------------------------------------------
    def draw_targets(self, sigma_mm, n, seed, first=0, return_draws=False):
        """Targets (n, 3) in metres of episodes ``first .. first + n - 1`` for (seed, sigma).

        Episode ``i`` draws isotropic normal offsets from its own stream
        ``numpy.random.default_rng([seed, round(sigma_mm * 1000), i])`` until one is
        acceptable, so a target does not depend on ``n``, ``first`` or the mode evaluated.
        ``return_draws`` also returns how many draws each target took.
        """
        sigma_mm = float(sigma_mm)
        if not math.isfinite(sigma_mm) or sigma_mm < 0.0:
            raise EpisodeError("sigma_mm must be a finite number >= 0, got %r" % sigma_mm)
        for name, value in (("n", n), ("seed", seed), ("first", first)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise EpisodeError("%s must be an integer >= 0, got %r" % (name, value))
        nominal = self.nominal_target()
        key = int(round(sigma_mm * 1000.0))
        streams = [np.random.default_rng([int(seed), key, int(first) + i]) for i in range(n)]
        targets = np.zeros((n, 3))
        draws = np.zeros(n, dtype=int)
        pending = np.arange(n)
        while len(pending):
            if draws[pending].max() >= self.max_draws:
                raise EpisodeError("sigma %g mm: %d target(s) still unreachable after %d draws; the nominal "
                                   "target or the spread does not fit the workspace"
                                   % (sigma_mm, len(pending), self.max_draws))
            candidates = nominal + np.stack([streams[i].standard_normal(3) for i in pending]) * (sigma_mm / 1000.0)
            draws[pending] += 1
            ok = self.acceptable(candidates)
            targets[pending[ok]] = candidates[ok]
            pending = pending[~ok]
        return (targets, draws) if return_draws else targets

    def target_sampler(self, sigma_mm, seed, dtype=torch.float64, device="cpu"):
        """A callable ``sampler(k) -> (k, 3)`` tensor giving the next k episodes' targets (for training)."""
        state = {"next": 0}

        def sampler(k):
            targets = self.draw_targets(sigma_mm, int(k), seed, first=state["next"])
            state["next"] += int(k)
            return torch.as_tensor(targets, dtype=dtype, device=device)

        return sampler

    # -- noise ----------------------------------------------------------------------------
    def noise_setting(self, name, activity_scale=None, background_scale=None, dwell_s=None,
                      sigma_abs=None, sigma_rel=None):
        """The named noise setting (``paper`` or ``poisson``), with optional overrides
        (``sigma_abs``/``sigma_rel``: the paper-like Gaussian's size, default config/probe.yaml)."""
        if name not in NOISE_NAMES:
            raise EpisodeError("noise setting %r is not one of %s" % (name, list(NOISE_NAMES)))
        section = dict(self.sections["noise_" + name])
        for key, value in (("activity_scale", activity_scale), ("background_scale", background_scale),
                           ("dwell_s", dwell_s)):
            if value is not None:
                section[key] = _NOISE_SECTION[key].check("--%s" % key.replace("_", "-"), value)
        base = NoiseModel.from_config()
        noise = NoiseModel(name, dwell_s=section["dwell_s"],
                           sigma_abs=base.sigma_abs if sigma_abs is None else sigma_abs,
                           sigma_rel=base.sigma_rel if sigma_rel is None else sigma_rel)
        params = ProbeParams.from_config().replace(activity_scale=section["activity_scale"],
                                                   background_scale=section["background_scale"])
        return NoiseSetting(name, params, noise, section["activity_scale"], section["background_scale"],
                            section["dwell_s"])


def seed_for(seed, sigma_mm, stream):
    """A 63-bit torch seed for one (seed, sigma, stream) (e.g. the simulator's noise)."""
    state = np.random.SeedSequence([int(seed), int(round(float(sigma_mm) * 1000.0)), int(stream)]).generate_state(2)
    return int((int(state[0]) << 31 ^ int(state[1])) & ((1 << 63) - 1))
