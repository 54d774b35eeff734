"""Pure pieces of the localisation node's control cycle and displays (numpy, no ROS).

- ``servo_schedule``: when the interpolated ``servo_jp`` setpoints of one decision go out, so
  that the last lands just before the next probe reading is due (the reading is then taken at
  the pose just commanded, as in the batched simulator, where a reading follows each step);
- ``servo_setpoints``: the setpoints themselves (``joint_model.interpolate_setpoints``, the
  simulator's own interpolation) and ``check_servo_jump``, which refuses a first setpoint the
  arm could not follow within the dVRK's PID tracking tolerance;
- ``estimate_geometry``: angle off the probe axis and distance of an estimated source;
- ``retract_pose``: the probe pose drawn back along its axis;
- ``cone_segments`` and ``heat_colour`` for the RViz markers.
"""
import math

import numpy as np

from . import psm_model
from .joint_model import interpolate_setpoints


class LocalizeError(ValueError):
    """An input the node's control cycle cannot use (a jump, a bad vector...)."""


def _vec(value, n, what):
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise LocalizeError("%s must be %d finite numbers, got %r" % (what, n, value))
    return v


def ticks_per_decision(rate_hz, servo_rate_hz):
    """Setpoints streamed per decision: servo_rate / rate, rounded, at least 1."""
    if not (rate_hz > 0 and servo_rate_hz > 0):
        raise LocalizeError("rates must be > 0 Hz, got rate %r, servo_rate %r" % (rate_hz, servo_rate_hz))
    if servo_rate_hz < rate_hz:
        raise LocalizeError("~servo_rate (%g Hz) must be at least ~rate (%g Hz)" % (servo_rate_hz, rate_hz))
    return max(int(round(servo_rate_hz / rate_hz)), 1)


def servo_schedule(now, next_reading, ticks, servo_period, margin=0.002, min_spacing=0.85):
    """Send times (ticks,) of one decision's setpoints.

    Nominally ``servo_period`` apart, starting as late as lets the last one go out ``margin`` s
    before ``next_reading`` (when the next probe reading is due). A decision that came late is
    streamed from ``now`` with the spacing shrunk to fit before the reading, down to
    ``min_spacing`` times ``servo_period``; later still, it is streamed at the nominal spacing
    from ``now`` and the reading after the next one is used. Never before ``now``.
    """
    if ticks < 1 or not servo_period > 0:
        raise LocalizeError("ticks must be >= 1 and servo_period > 0")
    nominal = servo_period * np.arange(ticks)
    if next_reading is None:
        return now + nominal
    end = next_reading - margin
    start = end - nominal[-1]
    if start >= now:
        return start + nominal
    if ticks == 1:
        return np.array([now])
    spacing = (end - now) / (ticks - 1)
    if spacing >= min_spacing * servo_period:
        return now + spacing * np.arange(ticks)
    return now + nominal


def servo_setpoints(q_from, q_to, ticks):
    """(ticks, 6) setpoints from ``q_from`` (excluded) to ``q_to`` (included), linearly."""
    return interpolate_setpoints(_vec(q_from, 6, "q_from"), _vec(q_to, 6, "q_to"), int(ticks))


def check_servo_jump(q_measured, q_setpoint, q_previous=None, fraction=0.9, step_fraction=0.5):
    """Return ``q_setpoint`` or raise LocalizeError when the arm would see a jump: the setpoint
    farther from ``q_measured`` than ``fraction`` of the dVRK's PID tracking tolerance on any
    joint (the real PSM faults beyond the tolerance), or farther from the previous setpoint
    ``q_previous`` than ``step_fraction`` of it (one servo tick must be a small step)."""
    q_measured = _vec(q_measured, 6, "q_measured")
    q_setpoint = _vec(q_setpoint, 6, "q_setpoint")
    tol = psm_model.SERVO_TRACKING_TOLERANCE
    checks = [("measured", q_measured, fraction * tol)]
    if q_previous is not None:
        checks.append(("previous setpoint", _vec(q_previous, 6, "q_previous"), step_fraction * tol))
    for what, ref, limit in checks:
        excess = np.abs(q_setpoint - ref) > limit
        if np.any(excess):
            joints = [psm_model.JOINT_NAMES[i] for i in np.nonzero(excess)[0]]
            raise LocalizeError("servo setpoint jump on %s: %s is too far from the %s %s (limit %s)" % (
                ", ".join(joints), np.round(q_setpoint, 4).tolist(), what, np.round(ref, 4).tolist(),
                np.round(limit, 4).tolist()))
    return q_setpoint


def estimate_geometry(tip, axis, source):
    """(angle off the axis in degrees, distance in mm) of ``source`` seen from the probe tip."""
    tip, axis, source = _vec(tip, 3, "tip"), _vec(axis, 3, "axis"), _vec(source, 3, "source")
    offset = source - tip
    distance = float(np.linalg.norm(offset))
    norm = float(np.linalg.norm(axis))
    if distance < 1e-12 or norm < 1e-12:
        return 0.0, 1e3 * distance
    cos = float(np.clip(offset.dot(axis) / (distance * norm), -1.0, 1.0))
    return math.degrees(math.acos(cos)), 1e3 * distance


def retract_pose(probe_pose, distance_m):
    """The probe pose (4, 4) moved ``distance_m`` back along its own axis (-z), same orientation."""
    pose = np.array(probe_pose, dtype=float)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise LocalizeError("probe_pose must be a finite 4x4 matrix")
    if not (math.isfinite(distance_m) and distance_m >= 0):
        raise LocalizeError("retract distance must be >= 0 m, got %r" % (distance_m,))
    out = pose.copy()
    out[:3, 3] = pose[:3, 3] - distance_m * pose[:3, 2]
    return out


def cone_half_angle(probe_params):
    """Half-angle (rad) of the probe's detection cone atan(2r / l), inside which f(alpha) = 1."""
    return math.atan(2.0 * probe_params.r_mm / probe_params.l_mm)


def cone_segments(tip, axis, half_angle, length, n=12):
    """Line segments (2n, 3) of a cone: n rays from the tip and n rim chords (pairs of points)."""
    tip, axis = _vec(tip, 3, "tip"), _vec(axis, 3, "axis")
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    radius = length * math.tan(half_angle)
    phis = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    rim = tip + length * axis + radius * (np.cos(phis)[:, None] * u + np.sin(phis)[:, None] * v)
    segments = []
    for k in range(n):
        segments += [tip, rim[k], rim[k], rim[(k + 1) % n]]
    return np.array(segments)


def heat_colour(value, low, high):
    """(r, g, b) in [0, 1] for ``value`` on [low, high]: blue (low) - green - yellow - red (high)."""
    if not (math.isfinite(value) and math.isfinite(low) and math.isfinite(high)) or high <= low:
        return (0.5, 0.5, 0.5)
    x = min(max((value - low) / (high - low), 0.0), 1.0)
    stops = [(0.0, (0.1, 0.2, 0.9)), (0.35, (0.1, 0.8, 0.3)), (0.7, (0.95, 0.9, 0.1)), (1.0, (0.9, 0.1, 0.1))]
    for (x0, c0), (x1, c1) in zip(stops, stops[1:]):
        if x <= x1:
            w = (x - x0) / (x1 - x0)
            return tuple(float(a + w * (b - a)) for a, b in zip(c0, c1))
    return stops[-1][1]
