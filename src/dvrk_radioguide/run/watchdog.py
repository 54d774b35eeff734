"""The run's fail-closed checks (no ROS): every ``measured_js`` sample, and the arm before every
command.

- ``JointStateValidator``: each sample finite, six positions, the PSM's joint names (2.2 or 2.3),
  stamps never going backwards; a rejected sample is counted with its reason and never used;
- ``watchdog``: the checks made before every command (operating state, homing, new error
  texts, "not ready" warnings, data ages, persistent rejections), as an abort kind and reason.
"""
import re

import numpy as np

from ..robot import psm_model


#: JointStateValidator rejection reasons -> abort kinds.
REJECT_KINDS = {"non_finite": "bad_js", "wrong_length": "bad_js", "bad_names": "bad_js",
                "time_backwards": "time_backwards"}


class JointStateValidator:
    """Checks each ``measured_js`` sample; keeps the counts the node reports.

    ``check(names, positions, stamp_s)`` returns ``(q, None)`` with ``q`` (6,) in the dVRK
    order for a good sample, ``(None, (reason, text))`` for a rejected one, where ``reason``
    is a key of ``REJECT_KINDS``, and ``(None, None)`` for a repeat. A rejected sample never
    becomes the latest: stamps are compared with the last accepted one.

    A repeat is a sample stamped within ``REPEAT_TOLERANCE_S`` of the last accepted one, either
    way. The dVRK's ROS bridge publishes the arm's latest state at its own rate and stamps each
    message "now minus the state's age", read from two clocks (cisst-ros ``mtsCISSTToROSHeader``):
    a state published twice gets the same stamp to within the rounding of those two reads, a
    little earlier or later. That is no new sample and no clock going backwards; it is counted
    (``repeats``) and otherwise ignored, so it neither refreshes the sample's age nor counts as a
    rejection. Only a stamp older than that is ``time_backwards``; a stream of repeats alone goes
    stale by the age limit.
    """

    #: Stamps this close to the last accepted one (s, either way) mark a repeated sample.
    REPEAT_TOLERANCE_S = 1e-6

    def __init__(self):
        self.counts = {k: 0 for k in REJECT_KINDS}
        self.repeats = 0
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
        if self.last_stamp is not None and abs(stamp_s - self.last_stamp) < self.REPEAT_TOLERANCE_S:
            self.repeats += 1
            return None, None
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
