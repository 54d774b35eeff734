"""The PSM joint model shared by the mock PSM and the batched training simulator.

Two pieces:

``ServoJointModel`` -- the arm following ``servo_jp`` setpoints, batched over N arms. Each tick
of ``dt`` seconds it

1. clips the setpoint to the joint limits (as the dVRK does),
2. delays it by ``round(latency_s / dt)`` ticks (a pure delay line),
3. low-pass filters it per joint, first order, bandwidth ``bandwidth_hz``, discretised exactly:
   ``q += alpha * (q_delayed - q)`` with ``alpha = 1 - exp(-2 pi bandwidth_hz dt)``,
4. flags a tracking fault on an arm when ``|setpoint - measured|`` exceeds the tolerance on any
   joint, like the dVRK's PID, which sends the arm to FAULT. A fault is sticky: the faulted arm
   stops (holds its position, velocity 0) and ignores setpoints until ``reset``.

It works on numpy arrays and on torch tensors of shape (N, 6) (any dtype/device; the backend is
picked from the type of the array given to ``reset``), with no Python loop over the batch::

    model = ServoJointModel(bandwidth_hz=10.0, latency_s=0.01, dt=0.01)
    model.reset(q0)                      # (N, 6); state is "holding still at q0"
    q = model.step(q_setpoint)           # (N, 6) measured position after one tick
    model.velocity, model.setpoint, model.fault, model.fault_joints
    model.reset(q_new, mask=done)        # re-initialise only the arms where mask is True

A batch of one is the mock PSM (``q[None]``). The simulator calls ``step`` ten times per 0.1 s
decision at dt = 0.01 s on setpoints from ``interpolate_setpoints(q_from, q_to, 10)``.

``MoveJpTrajectory`` -- a ``move_jp`` for one arm (numpy): the goal clipped to the limits, a
trapezoidal (or triangular, when the move is too short to reach the velocity limit) velocity
profile per joint, time-synchronised so that every joint arrives at the slowest joint's minimum
duration. The node samples it every tick and feeds the samples to ``ServoJointModel.step``.
A zero move has ``duration == 0``; the node must still report ``is_busy`` true then false.

Defaults for the mock are in ``config/mock_psm.yaml`` (section ``joint_model``, schema
``JOINT_MODEL_SCHEMA``; ``ServoJointModel.from_config(section)`` builds the model).
"""
import math

import numpy as np

from . import psm_model
from ..array_backend import strict_array_ops
from ..config import Field

#: Defaults (see config/mock_psm.yaml for the reasons).
DEFAULT_BANDWIDTH_HZ = 10.0
DEFAULT_LATENCY_S = 0.01
DEFAULT_DT = 0.01

JOINT_MODEL_SCHEMA = {
    "bandwidth_hz": Field(float, DEFAULT_BANDWIDTH_HZ, "first-order bandwidth of each joint's position loop",
                          low=0.01, high=1000.0),
    "latency_s": Field(float, DEFAULT_LATENCY_S, "pure delay between a setpoint and its effect", low=0.0, high=1.0),
    "dt": Field(float, DEFAULT_DT, "model tick in seconds", low=1e-4, high=0.1),
}


def _ops_for(x):
    return strict_array_ops(x)


def _positive(name, value):
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError("%s must be a positive finite number, got %r" % (name, value))
    return value


def _joint_vector(name, value):
    value = np.asarray(value, dtype=float)
    if value.shape != (psm_model.N_JOINTS,) or not np.isfinite(value).all():
        raise ValueError("%s must be %d finite numbers, got %r" % (name, psm_model.N_JOINTS, value))
    return value


def interpolate_setpoints(q_from, q_to, n):
    """``n`` setpoints going linearly from ``q_from`` (excluded) to ``q_to`` (included).

    Shape ``(n,) + q_from.shape``; numpy or torch like the inputs. Step ``k`` (0-based) is
    ``q_from + (q_to - q_from) * (k + 1) / n``, so the last one is ``q_to``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError("n must be a positive integer, got %r" % (n,))
    ops = _ops_for(q_from)
    if type(q_to) is not type(q_from) or tuple(q_to.shape) != tuple(q_from.shape):
        raise ValueError("q_from and q_to must be arrays of the same type and shape")
    fractions = ops.like(np.arange(1, n + 1, dtype=float) / n, q_from).reshape((n,) + (1,) * q_from.ndim)
    return q_from[None] + (q_to - q_from)[None] * fractions


class ServoJointModel:
    """Batched servo tracking of the six PSM joints; see the module docstring."""

    def __init__(self, bandwidth_hz=DEFAULT_BANDWIDTH_HZ, latency_s=DEFAULT_LATENCY_S, dt=DEFAULT_DT,
                 lower=psm_model.JOINT_LOWER, upper=psm_model.JOINT_UPPER,
                 tracking_tolerance=psm_model.SERVO_TRACKING_TOLERANCE):
        self.bandwidth_hz = _positive("bandwidth_hz", bandwidth_hz)
        self.dt = _positive("dt", dt)
        latency_s = float(latency_s)
        if not math.isfinite(latency_s) or latency_s < 0.0:
            raise ValueError("latency_s must be a finite number >= 0, got %r" % latency_s)
        self.latency_s = latency_s
        self.delay_ticks = int(round(latency_s / self.dt))
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * self.bandwidth_hz * self.dt)
        self.lower = _joint_vector("lower", lower)
        self.upper = _joint_vector("upper", upper)
        if not (self.lower <= self.upper).all():
            raise ValueError("lower limits must not exceed upper limits: %s > %s" % (self.lower, self.upper))
        self.tracking_tolerance = _joint_vector("tracking_tolerance", tracking_tolerance)
        if not (self.tracking_tolerance > 0).all():
            raise ValueError("tracking_tolerance must be positive, got %s" % self.tracking_tolerance)
        self._ops = None  # set by the first reset

    @classmethod
    def from_config(cls, section, **limits):
        """Build from a validated ``joint_model`` config section (bandwidth_hz, latency_s, dt)."""
        return cls(section["bandwidth_hz"], section["latency_s"], section["dt"], **limits)

    # -- state ----------------------------------------------------------------------------
    def _check_batch(self, name, q):
        if self._ops is None:
            raise RuntimeError("call reset(q) before %s" % name)
        if not self._ops.matches(q):
            raise TypeError("%s: expected a %s array like the one given to reset, got %s"
                            % (name, self._ops.name, type(q).__name__))
        if tuple(q.shape) != tuple(self._pos.shape):
            raise ValueError("%s: expected shape %s, got %s" % (name, tuple(self._pos.shape), tuple(q.shape)))
        if q.dtype != self._pos.dtype:
            raise ValueError("%s: expected dtype %s like the reset state, got %s" % (name, self._pos.dtype, q.dtype))
        if not self._ops.all_finite(q):
            raise ValueError("%s: joint values must be finite" % name)

    def reset(self, q, mask=None):
        """Hold still at ``q`` (N, 6), clipped to the limits; clears faults.

        With ``mask`` (bool, shape (N,)) only the arms where it is True are reset (``q`` still has
        the full batch shape); this needs an earlier full reset with the same batch.
        """
        ops = _ops_for(q)
        if q.ndim != 2 or q.shape[1] != psm_model.N_JOINTS:
            raise ValueError("reset: expected joint positions of shape (N, %d), got %s"
                             % (psm_model.N_JOINTS, tuple(q.shape)))
        if mask is None:
            if not ops.is_float(q) or not ops.all_finite(q):
                raise ValueError("reset: joint values must be finite floating-point numbers")
            self._ops = ops
            self._lo, self._hi = ops.like(self.lower, q), ops.like(self.upper, q)
            self._tol = ops.like(self.tracking_tolerance, q)
            q = ops.clip(q, self._lo, self._hi)
            self._pos, self._prev, self._setpoint = q, q, q
            self._buffer = ops.stack_repeat(q, self.delay_ticks) if self.delay_ticks else None
            self._slot = 0
            self._fault = ops.bool_zeros(q.shape[:1], q)
            self._fault_joints = ops.bool_zeros(q.shape, q)
            return
        self._check_batch("reset", q)
        if not ops.matches(mask) or tuple(mask.shape) != tuple(q.shape[:1]) or mask.dtype != self._fault.dtype:
            raise ValueError("reset: mask must be a boolean %s array of shape %s" % (ops.name, tuple(q.shape[:1])))
        q = ops.clip(q, self._lo, self._hi)
        rows = mask[:, None]
        self._pos = ops.where(rows, q, self._pos)
        self._prev = ops.where(rows, q, self._prev)
        self._setpoint = ops.where(rows, q, self._setpoint)
        if self._buffer is not None:
            self._buffer = ops.where(rows[None], q[None], self._buffer)
        self._fault = ops.where(mask, ops.bool_zeros(mask.shape, q), self._fault)
        self._fault_joints = ops.where(rows, ops.bool_zeros(q.shape, q), self._fault_joints)

    def step(self, q_setpoint):
        """Advance one tick of ``dt`` towards ``q_setpoint`` (N, 6); returns the measured position."""
        self._check_batch("step", q_setpoint)
        ops = self._ops
        setpoint = ops.clip(q_setpoint, self._lo, self._hi)
        if self._buffer is None:
            delayed = setpoint
        else:
            delayed = ops.copy(self._buffer[self._slot])  # a copy: the slot is overwritten next
            self._buffer[self._slot] = setpoint
            self._slot = (self._slot + 1) % self.delay_ticks
        held = self._fault[:, None]
        moved = self._pos + self.alpha * (delayed - self._pos)
        new_pos = ops.where(held, self._pos, moved)
        over = abs(setpoint - new_pos) > self._tol
        new_fault = over.any(-1) & ~self._fault
        self._fault_joints = ops.where(new_fault[:, None], over, self._fault_joints)
        self._fault = self._fault | new_fault
        self._prev, self._pos, self._setpoint = self._pos, new_pos, setpoint
        return new_pos

    @property
    def position(self):
        """Measured joint positions (N, 6) after the last tick."""
        return self._pos

    @property
    def velocity(self):
        """Finite difference of the position over the last tick (N, 6); 0 after a reset."""
        return (self._pos - self._prev) / self.dt

    @property
    def setpoint(self):
        """The last setpoint as applied, i.e. clipped to the limits (N, 6) (``setpoint_js``)."""
        return self._setpoint

    @property
    def fault(self):
        """True (N,) for arms that had a tracking error since their last reset."""
        return self._fault

    @property
    def fault_joints(self):
        """(N, 6) bool: the joints over tolerance on the tick the arm faulted."""
        return self._fault_joints


class MoveJpTrajectory:
    """A time-synchronised trapezoidal ``move_jp`` from ``q_start`` to ``q_goal`` for one arm.

    ``q_goal`` is clipped to ``lower``/``upper`` (the dVRK clamps silently). Each joint uses its
    full acceleration limit and the cruise velocity that makes it arrive at ``duration``, the
    longest of the joints' minimum durations, so all joints start and stop together and no
    joint exceeds its velocity or acceleration limit.
    """

    def __init__(self, q_start, q_goal, max_vel=psm_model.MOVE_JP_MAX_VEL, max_acc=psm_model.MOVE_JP_MAX_ACC,
                 lower=psm_model.JOINT_LOWER, upper=psm_model.JOINT_UPPER):
        self.start = _joint_vector("q_start", q_start)
        goal = _joint_vector("q_goal", q_goal)
        max_vel, max_acc = _joint_vector("max_vel", max_vel), _joint_vector("max_acc", max_acc)
        if not ((max_vel > 0).all() and (max_acc > 0).all()):
            raise ValueError("max_vel and max_acc must be positive, got %s and %s" % (max_vel, max_acc))
        self.goal = np.clip(goal, _joint_vector("lower", lower), _joint_vector("upper", upper))
        delta = self.goal - self.start
        self._sign = np.sign(delta)
        self._dist = np.abs(delta)
        # Minimum duration per joint: triangular below dist = v^2/a, trapezoidal above.
        reach = max_vel ** 2 / max_acc
        minimum = np.where(self._dist >= reach, self._dist / max_vel + max_vel / max_acc,
                           2.0 * np.sqrt(self._dist / max_acc))
        self.duration = float(minimum.max())
        # Cruise velocity v with accel a that covers dist in exactly T: v^2/a - v T + dist = 0,
        # smaller root, written in the cancellation-free form.
        big_t, acc = self.duration, max_acc
        disc = np.maximum(acc ** 2 * big_t ** 2 - 4.0 * acc * self._dist, 0.0)
        denom = acc * big_t + np.sqrt(disc)
        self._vel = np.where(self._dist > 0, 2.0 * acc * self._dist / np.where(denom > 0, denom, 1.0), 0.0)
        self._acc = acc
        self._t_acc = self._vel / acc

    def _time(self, t):
        t = float(t)
        if not math.isfinite(t):
            raise ValueError("trajectory time must be finite, got %r" % t)
        return min(max(t, 0.0), self.duration)

    def sample(self, t):
        """Joint setpoint at ``t`` seconds after the start (``t`` clipped to [0, duration])."""
        t = self._time(t)
        if t >= self.duration:
            return self.goal.copy()
        a, v, ta, T = self._acc, self._vel, self._t_acc, self.duration
        accel = 0.5 * a * t ** 2
        cruise = 0.5 * a * ta ** 2 + v * (t - ta)
        decel = self._dist - 0.5 * a * (T - t) ** 2
        travelled = np.where(t < ta, accel, np.where(t <= T - ta, cruise, decel))
        travelled = np.where(self._dist > 0, travelled, 0.0)
        return self.start + self._sign * travelled

    def done(self, t):
        """True once ``t`` (seconds since the start) has reached the duration."""
        return self._time(t) >= self.duration
