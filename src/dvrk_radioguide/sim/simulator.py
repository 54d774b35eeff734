"""Batched simulator: N PSMs holding the gamma probe, stepped together on torch.

Physics only, with the very models the mock PSM and the simulated probe use:

- the arm: ``joint_model.ServoJointModel`` with the parameters of ``config/mock_psm.yaml``
  (section ``joint_model``);
- forward kinematics: ``batched_kinematics.BatchedPsmKinematics`` (held equal to the KDL chain
  by the tests);
- the reading: ``probe_model.expected_cps`` at the final pose of the step plus the
  ``counting_noise.NoiseModel``'s noise, drawn from a seeded ``torch.Generator``.

The Kalman filter is *not* here: it runs on the robot side (``ObservationBuilder``), so the
simulator returns what the robot would measure: raw joint positions and the raw reading.

One ``step`` is one control cycle of the robot node (10 Hz): the new joint setpoint is streamed
as ``ticks`` servo setpoints (10 at dt = 0.01 s), linearly interpolated from the previous
command, each one a tick of the joint model; then one reading is taken over the dwell at the
final pose. A joint model tracking fault is reported in ``info['fault']``; the arm then holds
still (the joint model's behaviour) and the caller ends its episode as a failure.

Ground truth (``info['distance_mm']``, ``info['target']``, ...) is for scoring and rewards only;
controllers never see it. Resets are per environment with a mask; automatic resets are the
caller's business (the evaluation and the PPO trainer).
"""
import math

import numpy as np
import torch

from .. import config, paths
from ..robot import psm_model
from ..robot.batched_kinematics import BatchedPsmKinematics
from ..robot.kinematics import PsmKinematics
from ..probe.counting_noise import NoiseModel
from ..robot.joint_model import JOINT_MODEL_SCHEMA, ServoJointModel, interpolate_setpoints
from ..probe.probe_model import ProbeParams, detection_geometry, expected_cps_dist_angle

#: The robot node's control period (10 Hz); one simulator step.
CONTROL_PERIOD_S = 0.1

MOCK_PSM_CONFIG = "mock_psm.yaml"

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


class SimulatorError(ValueError):
    """A simulator set-up or an input it cannot use."""


def resolve_dtype(dtype):
    """``torch.float64``/``torch.float32`` from a dtype or its name."""
    if isinstance(dtype, str):
        if dtype not in _DTYPES:
            raise SimulatorError("dtype %r is not one of %s" % (dtype, sorted(_DTYPES)))
        return _DTYPES[dtype]
    if dtype not in (torch.float64, torch.float32):
        raise SimulatorError("dtype must be torch.float64 or torch.float32, got %r" % (dtype,))
    return dtype


def resolve_device(device):
    """A ``torch.device``; asking for CUDA where there is none is an error, not a silent CPU run."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise SimulatorError("device %r is not a torch device: %s" % (device, exc))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SimulatorError("device %r asked for, but torch sees no CUDA device here" % str(device))
    if device.type not in ("cpu", "cuda"):
        raise SimulatorError("device %r: only cpu and cuda are supported" % str(device))
    return device


def load_joint_model(path=None):
    """The ``ServoJointModel`` of ``config/mock_psm.yaml`` (section ``joint_model``), as the mock uses."""
    path = paths.config_file(MOCK_PSM_CONFIG) if path is None else path
    data = config.load_yaml(path)
    section = config.validate_section(data.get("joint_model"), JOINT_MODEL_SCHEMA,
                                      "%s: joint_model" % path)
    return ServoJointModel.from_config(section)


def default_kinematics(dtype=torch.float64, device="cpu"):
    """``BatchedPsmKinematics`` with the probe transform of ``config/kinematics.yaml``."""
    return BatchedPsmKinematics.from_kinematics(PsmKinematics.from_config(), dtype=resolve_dtype(dtype),
                                                device=resolve_device(device))


class BatchedSimulator:
    """N environments: ``reset(mask) -> (q, cps)``, ``step(q_setpoint) -> (q, cps, info)``.

    ``target_sampler(k)`` returns k new source positions (k, 3) in metres (``episodes`` makes
    one); ``reset`` may instead be given the targets. ``q_start`` (6,) is where every episode
    starts (``episodes``' start pose by default the dVRK home pose).
    """

    def __init__(self, n, kinematics=None, probe_params=None, noise=None, joint_model=None,
                 q_start=None, target_sampler=None, seed=0, dtype=torch.float64, device="cpu",
                 control_period_s=CONTROL_PERIOD_S):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise SimulatorError("the simulator needs n >= 1 environments, got %r" % (n,))
        self.n = n
        self.dtype = resolve_dtype(dtype)
        self.device = resolve_device(device)
        if kinematics is None:
            kinematics = default_kinematics(self.dtype, self.device)
        if kinematics.dtype != self.dtype or kinematics.device.type != self.device.type:
            raise SimulatorError("kinematics are %s on %s but the simulator is %s on %s"
                                 % (kinematics.dtype, kinematics.device, self.dtype, self.device))
        self.kinematics = kinematics
        self.probe_params = ProbeParams.from_config() if probe_params is None else probe_params
        self.noise = NoiseModel.from_config() if noise is None else noise
        self.joint_model = load_joint_model() if joint_model is None else joint_model
        if not isinstance(self.joint_model, ServoJointModel):
            raise SimulatorError("joint_model must be a ServoJointModel, got %s" % type(self.joint_model).__name__)
        ticks = control_period_s / self.joint_model.dt
        if not math.isfinite(ticks) or ticks < 0.5 or abs(ticks - round(ticks)) > 1e-6:
            raise SimulatorError("the control period %r s is not a whole number of joint-model ticks of %r s"
                                 % (control_period_s, self.joint_model.dt))
        self.control_period_s = float(control_period_s)
        self.ticks = int(round(ticks))
        q_start = psm_model.HOME_JP if q_start is None else q_start
        q_start = np.asarray(q_start, dtype=float)
        if q_start.shape != (psm_model.N_JOINTS,) or not np.all(np.isfinite(q_start)):
            raise SimulatorError("q_start must be %d finite joint values, got %r" % (psm_model.N_JOINTS, q_start))
        if not psm_model.within_limits(q_start):
            raise SimulatorError("q_start %s is outside the joint limits" % q_start.tolist())
        self.q_start = torch.as_tensor(q_start, dtype=self.dtype, device=self.device)
        self.target_sampler = target_sampler
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        self._command = None  # last commanded setpoint (N, 6); None until the first reset

    # -- helpers --------------------------------------------------------------------------
    def _batch(self, value, tail, what):
        tensor = torch.as_tensor(value, dtype=self.dtype, device=self.device)
        if tuple(tensor.shape) != (self.n,) + tail:
            raise SimulatorError("%s must have shape %s, got %s" % (what, (self.n,) + tail, tuple(tensor.shape)))
        if not bool(torch.isfinite(tensor).all()):
            raise SimulatorError("%s must be finite (found NaN or inf)" % what)
        return tensor

    def _mask(self, mask):
        if mask is None:
            return None
        mask = torch.as_tensor(mask, device=self.device)
        if mask.dtype != torch.bool or tuple(mask.shape) != (self.n,):
            raise SimulatorError("mask must be a bool tensor of shape (%d,), got %s %s"
                                 % (self.n, mask.dtype, tuple(mask.shape)))
        return mask

    def _read(self, q):
        """Tip, axis, ground-truth distance (mm), expected and noisy rate at joints ``q``."""
        tip, axis = self.kinematics.probe_tip_axis(q)
        d_mm, alpha = detection_geometry(tip, axis, self._target, validate=False)
        rate = expected_cps_dist_angle(d_mm, alpha, self.probe_params, validate=False)
        cps, _ = self.noise.sample(rate, self.generator, check=False)
        return tip, axis, d_mm, rate, cps

    def _info(self, tip, axis, d_mm, rate):
        return {"distance_mm": d_mm, "fault": self.joint_model.fault.clone(), "target": self._target,
                "tip": tip, "axis": axis, "cps_expected": rate}

    # -- gym-like interface ---------------------------------------------------------------
    def reset(self, mask=None, targets=None):
        """Start new episodes where ``mask`` (N,) bool is true (all when None).

        ``targets`` (N, 3) in metres gives the sources (only the masked rows are used); without
        it the ``target_sampler`` draws one per reset environment. Returns ``(q_measured,
        cps_raw)`` for the whole batch: the start pose and one reading there for the reset
        environments, the others unchanged. ``self.last_info`` holds the ground truth.
        """
        mask = self._mask(mask)
        if mask is not None and self._command is None:
            raise SimulatorError("the first reset must reset every environment (mask=None)")
        if targets is not None:
            new_targets = self._batch(targets, (3,), "targets")
        else:
            if self.target_sampler is None:
                raise SimulatorError("reset needs targets: give targets= or a target_sampler")
            count = self.n if mask is None else int(mask.sum())
            drawn = torch.as_tensor(self.target_sampler(count), dtype=self.dtype, device=self.device)
            if tuple(drawn.shape) != (count, 3) or not bool(torch.isfinite(drawn).all()):
                raise SimulatorError("target_sampler(%d) must return %d finite targets (k, 3), got %s"
                                     % (count, count, tuple(drawn.shape)))
            if mask is None:
                new_targets = drawn
            else:
                new_targets = self._target.clone()
                new_targets[mask] = drawn
        q0 = self.q_start.expand(self.n, psm_model.N_JOINTS).clone()
        if mask is None:
            self._target = new_targets.clone()
            self.joint_model.reset(q0)
            self._command = self.joint_model.position.clone()
            tip, axis, d_mm, rate, cps = self._read(self.joint_model.position)
            self._cps = cps
        else:
            rows = mask[:, None]
            self._target = torch.where(rows, new_targets, self._target)
            self.joint_model.reset(q0, mask=mask)
            self._command = torch.where(rows, self.joint_model.position, self._command)
            tip, axis, d_mm, rate, cps = self._read(self.joint_model.position)
            self._cps = torch.where(mask, cps, self._cps)
        self.last_info = self._info(tip, axis, d_mm, rate)
        return self.joint_model.position.clone(), self._cps.clone()

    def step(self, q_setpoint):
        """One control cycle towards ``q_setpoint`` (N, 6); returns ``(q_measured, cps_raw, info)``.

        ``info``: ``distance_mm`` (N,) tip-to-source distance at the reading, ``fault`` (N,)
        tracking fault since the last reset, ``target`` (N, 3), ``tip``/``axis`` (N, 3) and
        ``cps_expected`` (N,), the noise-free rate.
        """
        if self._command is None:
            raise SimulatorError("call reset() before step()")
        q_setpoint = self._batch(q_setpoint, (psm_model.N_JOINTS,), "q_setpoint")
        for setpoint in interpolate_setpoints(self._command, q_setpoint, self.ticks):
            self.joint_model.step(setpoint)
        self._command = q_setpoint
        q = self.joint_model.position
        tip, axis, d_mm, rate, cps = self._read(q)
        self._cps = cps
        self.last_info = self._info(tip, axis, d_mm, rate)
        return q.clone(), cps.clone(), self.last_info

    @property
    def target(self):
        """Source positions (N, 3), metres (ground truth)."""
        return self._target

    @property
    def fault(self):
        return self.joint_model.fault
