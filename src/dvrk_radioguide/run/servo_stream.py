"""The servo stream of one decision (numpy, no ROS): how many setpoints, which, and when.

- ``ticks_per_decision``: setpoints streamed per decision (servo_rate / rate);
- ``next_reading_time``: when the probe reading that follows is due, from recent stamps;
- ``servo_schedule``: when the interpolated ``servo_jp`` setpoints of one decision go out, so
  that the last lands just before the next probe reading is due (the reading is then taken at
  the pose just commanded, as in the batched simulator, where a reading follows each step);
- ``servo_setpoints``: the setpoints themselves (``joint_model.interpolate_setpoints``, the
  simulator's own interpolation) and ``servo_jump_reason``, which refuses a first setpoint the
  arm could not follow within the dVRK's PID tracking tolerance.
"""
import numpy as np

from ..robot import psm_model
from ..robot.joint_model import interpolate_setpoints
from .outcomes import LocalizeError, finite_vector


def ticks_per_decision(rate_hz, servo_rate_hz):
    """Setpoints streamed per decision: servo_rate / rate, rounded, at least 1."""
    if not (rate_hz > 0 and servo_rate_hz > 0):
        raise LocalizeError("rates must be > 0 Hz, got rate %r, servo_rate %r" % (rate_hz, servo_rate_hz))
    if servo_rate_hz < rate_hz:
        raise LocalizeError("~servo_rate (%g Hz) must be at least ~rate (%g Hz)" % (servo_rate_hz, rate_hz))
    return max(int(round(servo_rate_hz / rate_hz)), 1)


def next_reading_time(stamps, after, period):
    """When the first probe reading at or after ``after`` is due, from recent reading stamps.

    A probe driver publishes on a fixed period, each reading a little late by its own wake-up
    jitter: every recent stamp is projected forward by whole ``period`` s to its first slot at
    or after ``after``, and the earliest projection is the answer (the least-delayed phase, so a
    reading that comes on time is not missed after a late one). ``stamps`` in s, any order.
    """
    s = np.asarray(stamps, dtype=float).reshape(-1)
    s = s[np.isfinite(s)]
    if s.size == 0 or not period > 0:
        raise LocalizeError("next_reading_time needs reading stamps and a period > 0")
    k = np.maximum(np.ceil((after - s) / period - 1e-9), 0.0)
    return float(np.min(s + k * period))


def servo_schedule(now, next_reading, ticks, servo_period, margin=0.002, min_spacing=0.5, rate_fraction=0.0):
    """Send times (ticks,) of one decision's setpoints.

    Nominally ``servo_period`` apart, starting as late as lets the last one go out ``margin`` s
    before ``next_reading`` (when the next probe reading is due). A decision that came late is
    streamed from ``now`` with the spacing shrunk to fit before the reading, down to
    ``max(min_spacing, rate_fraction)`` times ``servo_period``; later still, it is streamed at
    the nominal spacing from ``now`` and the reading after the next one is used. Never before
    ``now``.

    ``rate_fraction`` is the step's share of what the safety envelope allows per control cycle
    (``SafetyEnvelope.step_fraction``): a stream at that spacing moves every joint and the tip at
    most as fast as the envelope's per-cycle limits spread over a whole cycle, so shrinking the
    spacing never makes the arm faster than the envelope allows.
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
    floor = max(float(min_spacing), float(rate_fraction)) * servo_period
    if spacing >= floor:
        return now + spacing * np.arange(ticks)
    return now + nominal


def servo_setpoints(q_from, q_to, ticks):
    """(ticks, 6) setpoints from ``q_from`` (excluded) to ``q_to`` (included), linearly."""
    return interpolate_setpoints(finite_vector(q_from, 6, "q_from"), finite_vector(q_to, 6, "q_to"), int(ticks))


def servo_jump_fraction(q_measured, q_setpoint, fraction=0.9):
    """How far ``q_setpoint`` is from ``q_measured`` as a share of the jump limit against the
    measured joints (``fraction`` of the PID tracking tolerance), the largest over the joints:
    above 1 ``servo_jump_reason`` refuses it."""
    q_measured = finite_vector(q_measured, 6, "q_measured")
    q_setpoint = finite_vector(q_setpoint, 6, "q_setpoint")
    return float(np.max(np.abs(q_setpoint - q_measured) / (fraction * psm_model.SERVO_TRACKING_TOLERANCE)))


def servo_jump_reason(q_measured, q_setpoint, q_previous=None, fraction=0.9, step_fraction=0.5):
    """``None`` when ``q_setpoint`` may be sent, else ``(what, text)``: ``what`` is "measured" when
    the setpoint is farther from ``q_measured`` than ``fraction`` of the dVRK's PID tracking
    tolerance on some joint (the real PSM faults beyond the tolerance), "previous setpoint" when
    it is farther from ``q_previous`` than ``step_fraction`` of it (one servo tick must be a small
    step). ``text`` names the joints, the values and the limit."""
    q_measured = finite_vector(q_measured, 6, "q_measured")
    q_setpoint = finite_vector(q_setpoint, 6, "q_setpoint")
    tol = psm_model.SERVO_TRACKING_TOLERANCE
    checks = [("measured", q_measured, fraction * tol)]
    if q_previous is not None:
        checks.append(("previous setpoint", finite_vector(q_previous, 6, "q_previous"), step_fraction * tol))
    for what, ref, limit in checks:
        excess = np.abs(q_setpoint - ref) > limit
        if np.any(excess):
            joints = [psm_model.JOINT_NAMES[i] for i in np.nonzero(excess)[0]]
            return what, "servo setpoint jump on %s: %s is too far from the %s %s (limit %s)" % (
                ", ".join(joints), np.round(q_setpoint, 4).tolist(), what, np.round(ref, 4).tolist(),
                np.round(limit, 4).tolist())
    return None
