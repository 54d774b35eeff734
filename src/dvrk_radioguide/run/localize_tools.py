"""Pure pieces of the localisation node's control cycle and displays (numpy, no ROS).

- ``servo_schedule``: when the interpolated ``servo_jp`` setpoints of one decision go out, so
  that the last lands just before the next probe reading is due (the reading is then taken at
  the pose just commanded, as in the batched simulator, where a reading follows each step);
- ``servo_setpoints``: the setpoints themselves (``joint_model.interpolate_setpoints``, the
  simulator's own interpolation) and ``check_servo_jump``, which refuses a first setpoint the
  arm could not follow within the dVRK's PID tracking tolerance;
- ``estimate_geometry``: angle off the probe axis and distance of an estimated source;
- ``retract_pose``: the probe pose drawn back along its axis;
- ``cone_segments`` and ``heat_colour`` for the RViz markers;
- the node's fail-closed checks: ``JointStateValidator`` (every ``measured_js`` sample: finite,
  six positions, the PSM's joint names, stamps never going backwards), ``watchdog`` (the checks
  made before every command: operating state, homing, new error texts, data ages) and
  ``check_arm_name`` / ``arm_topic`` (the node commands only its own arm's namespace).
"""
import math
import re

import numpy as np

from ..robot import psm_model
from ..robot.joint_model import interpolate_setpoints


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


# -- the node's fail-closed checks -----------------------------------------------------------------

#: ~arm: the dVRK's PSM names, or any ROS name of one plain component (a renamed console arm).
ARM_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
KNOWN_ARMS = ("PSM1", "PSM2", "PSM3")
#: The topics ArmClient publishes on, relative to ``/<arm>/``.
ARM_COMMAND_TOPICS = ("state_command", "servo_jp", "move_jp", "hold")


def check_arm_name(name):
    """The arm name without slashes, or LocalizeError naming the fix (PSM1/PSM2/PSM3...)."""
    text = str(name).strip()
    stripped = text.strip("/")
    if not ARM_NAME_RE.match(stripped):
        raise LocalizeError("~arm %r is not an arm name. Fix: use PSM1, PSM2 or PSM3 (or the name of your "
                            "console's arm: a letter, then letters, digits or _; no '/')" % (name,))
    return stripped


def arm_topic(arm, name):
    """``/<arm>/<name>``: the absolute name of one of the arm's topics (never resolved elsewhere)."""
    arm = check_arm_name(arm)
    if name not in ARM_COMMAND_TOPICS and not re.match(r"^[a-z][a-z_/]*[a-z_]$", name):
        raise LocalizeError("not an arm topic name: %r" % (name,))
    topic = "/%s/%s" % (arm, name)
    if not topic.startswith("/%s/" % arm) or ".." in topic or "//" in topic:
        raise LocalizeError("topic %s is not under /%s/" % (topic, arm))
    return topic


#: JointStateValidator rejection reasons -> abort kinds.
REJECT_KINDS = {"non_finite": "bad_js", "wrong_length": "bad_js", "bad_names": "bad_js",
                "time_backwards": "time_backwards"}


class JointStateValidator(object):
    """Checks each ``measured_js`` sample; keeps the counts the node reports.

    ``check(names, positions, stamp_s)`` returns ``(q, None)`` with ``q`` (6,) in the dVRK
    order for a good sample, or ``(None, (reason, text))`` for a rejected one, where ``reason``
    is a key of ``REJECT_KINDS``. A rejected sample never becomes the latest: stamps are
    compared with the last accepted one (a stamp equal to it is accepted, an older one is not).
    """

    def __init__(self):
        self.counts = {k: 0 for k in REJECT_KINDS}
        self.accepted = 0
        self.consecutive = 0          # rejections since the last accepted sample
        self.last_rejection = None    # (reason, text)
        self.last_stamp = None
        self._names = None
        self._order = None

    def _reject(self, reason, text):
        self.counts[reason] += 1
        self.consecutive += 1
        self.last_rejection = (reason, text)
        return None, self.last_rejection

    def check(self, names, positions, stamp_s):
        names = tuple(names)
        try:
            q = np.asarray(positions, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return self._reject("non_finite", "measured_js positions are not numbers")
        if q.shape != (psm_model.N_JOINTS,) or len(names) != psm_model.N_JOINTS:
            return self._reject("wrong_length", "measured_js has %d positions and %d names, expected 6 of each"
                                % (q.size, len(names)))
        if names != self._names:
            try:
                order = psm_model.joint_order(names)
            except ValueError as exc:
                return self._reject("bad_names", "measured_js joint names are not the PSM's: %s" % exc)
            self._names, self._order = names, order
        if not np.all(np.isfinite(q)):
            return self._reject("non_finite", "measured_js holds non-finite positions %s" % q.tolist())
        stamp_s = float(stamp_s)
        if self.last_stamp is not None and stamp_s < self.last_stamp:
            return self._reject("time_backwards", "measured_js stamp %.6f s is %.6f s older than the previous "
                                "sample's" % (stamp_s, self.last_stamp - stamp_s))
        self.last_stamp = stamp_s
        self.accepted += 1
        self.consecutive = 0
        return q[self._order], None


#: Warning texts of the dVRK that mean the arm will not move (dvrk_interface.md): abort.
NOT_READY_RE = re.compile(r"not ready", re.IGNORECASE)


def watchdog(now, state, js_received, cp_received, max_js_age, max_cp_age, js_consecutive=0,
             js_rejection=None, max_rejected=3, new_errors=(), new_warnings=(), require_homed=True,
             require_cp=True):
    """The checks made before every command; None when the arm may be commanded, else
    ``(abort_kind, reason)``.

    now: ROS time (s); state: (state, is_homed, is_busy) or None; js_received / cp_received:
    ROS arrival time (s) of the last accepted measured_js / measured_cp (None: none yet);
    js_consecutive, js_rejection: ``JointStateValidator.consecutive`` and ``.last_rejection``;
    new_errors / new_warnings: texts arrived since the node started watching.
    """
    if state is None:
        return "arm_state", "no operating_state from the arm"
    name, homed, _ = state
    if name != "ENABLED":
        text = ("; error: %s" % new_errors[-1]) if new_errors else ""
        return "arm_state", "the arm is %s, not ENABLED%s" % (name, text)
    if require_homed and not homed:
        return "not_homed", "the arm is no longer homed (is_homed false)"
    if new_errors:
        return "arm_error", "the arm reported an error: %s" % new_errors[-1]
    for text in new_warnings:
        if NOT_READY_RE.search(text):
            return "arm_error", "the arm says it is not ready: %s" % text
    if js_consecutive >= max_rejected and js_rejection is not None:
        return REJECT_KINDS[js_rejection[0]], "%d measured_js samples in a row rejected: %s" % (
            js_consecutive, js_rejection[1])
    age = None if js_received is None else now - js_received
    if age is None or age > max_js_age:
        what = "no measured_js yet" if age is None else "measured_js is %.3f s old (accepting %.3f s)" % (
            age, max_js_age)
        if js_consecutive > 0 and js_rejection is not None:
            return REJECT_KINDS[js_rejection[0]], "%s: the %d samples since were rejected: %s" % (
                what, js_consecutive, js_rejection[1])
        return "stale_js", what
    if require_cp:
        age = None if cp_received is None else now - cp_received
        if age is None or age > max_cp_age:
            return "stale_cp", "no measured_cp yet" if age is None else \
                "measured_cp is %.3f s old (accepting %.3f s)" % (age, max_cp_age)
    return None
