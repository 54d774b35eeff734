"""The evaluation's episodes: the run protocol (``control.protocol``) plus targets and seeds.

Read from ``config/episodes.yaml`` (strict; reasons in ``docs/episodes.md``):

- every episode starts at ``start.joints`` (the protocol);
- its source sits at the nominal target (``target``: distance, angle off the probe axis and
  azimuth about it, in the start pose's probe frame) plus an isotropic normal offset of
  standard deviation sigma, redrawn while it is closer than ``min_start_distance_mm`` to the
  start tip, less than ``min_depth_mm`` in front of its detector face (outside the phantom the
  probe looks into) or unreachable (``reachable``);
- episode ``i`` of a (seed, sigma) draws from its own seeded stream, so its target does not
  depend on how many episodes are drawn or on the mode evaluated;
- ``noise_setting(name)`` (the protocol) gives the probe parameters and noise model of ``paper``
  or ``poisson``; ``success`` holds the paper's rule (radius, steps after Phase I) and our Phase I cap.
"""
import math

import numpy as np
import torch

from ..control.protocol import ProtocolError, RunProtocol
from ..robot import psm_model
from .simulator import default_kinematics

#: Iterations of the reachability IK. On 1500 points drawn at sigma = 70 mm, 20, 30, 50 and 100
#: iterations accept the same points; 30 leaves a margin (an unreachable point costs all of them).
IK_ITERS = 30


class EpisodeError(ProtocolError):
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


class EpisodeSetup(RunProtocol):
    """The run protocol plus what the simulation draws from config/episodes.yaml: the targets."""

    def __init__(self, sections=None, kinematics=None):
        super().__init__(sections)
        spread = self.sections["spread"]
        self.sigmas_mm = tuple(spread["sigmas_mm"])
        self.min_start_distance_m = spread["min_start_distance_mm"] / 1000.0
        self.min_depth_m = spread["min_depth_mm"] / 1000.0
        self.max_draws = spread["max_draws"]
        revolute = np.array([k == psm_model.REVOLUTE for k in psm_model.JOINT_TYPES])
        self.joint_margin = np.where(revolute, spread["margin_rad"], spread["margin_m"])
        if np.any((self.start_q < psm_model.JOINT_LOWER + self.joint_margin)
                  | (self.start_q > psm_model.JOINT_UPPER - self.joint_margin)):
            raise EpisodeError("start.joints %s is within the joint-limit margins" % self.start_q.tolist())
        self.evaluation = dict(self.sections["evaluation"])
        self._kinematics = kinematics
        self._start = None

    # -- geometry -------------------------------------------------------------------------
    @property
    def kinematics(self):
        """float64 CPU ``BatchedPsmKinematics`` used for the set-up (built on first use)."""
        if self._kinematics is None:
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


def seed_for(seed, sigma_mm, stream):
    """A 63-bit torch seed for one (seed, sigma, stream) (e.g. the simulator's noise)."""
    state = np.random.SeedSequence([int(seed), int(round(float(sigma_mm) * 1000.0)), int(stream)]).generate_state(2)
    return int((int(state[0]) << 31 ^ int(state[1])) & ((1 << 63) - 1))
