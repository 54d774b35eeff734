"""The dVRK operating state machine of one arm, pure and driven by an explicit clock.

It follows the crtk/dVRK 2.2 behaviour described in the project's dVRK interface notes:

* states ``UNDEFINED`` (before ``start``), ``DISABLED``, ``ENABLED``, ``PAUSED``, ``FAULT``;
  homing is not a state but the ``is_homed`` flag; ``is_busy`` is true while homing and while
  a ``move_*`` trajectory runs.
* accepted ``state_command`` strings per state (``ACCEPTED``)::

      DISABLED  enable, disable, unhome
      ENABLED   enable, disable, pause, home, unhome
      PAUSED    disable, pause, resume, unhome
      FAULT     disable, unhome

  anything else gives the warning ``PSM1: command "X" is not supported in state "Y"``.
  ``Y`` is written as the dVRK console writes it, ``"<state> (<sub-state>)"``, where the
  sub-state is the arm's internal state: ``DISABLED (DISABLED)``, ``ENABLED (ENABLED)`` (not
  homed), ``ENABLED (HOMING)``, ``ENABLED (HOMED)``, ``PAUSED (PAUSED)``, ``FAULT (FAULT)``.
  (The console showed the ENABLED and FAULT forms; the others follow the same rule.) A string
  that is no command at all gives ``PSM1: X doesn't seem to be a valid state_command``.
* ``disable`` clears ``is_homed``; ``unhome`` clears it and stops any motion; ``home`` in
  ENABLED, not yet homed, starts homing: ``is_homed`` turns true at once (as on the real
  console) and ``is_busy`` stays true until the node reports the homing move done with
  ``set_busy(False)``. ``home`` when already homed is accepted and changes nothing.
  ``pause``, ``disable`` and ``fault`` end any motion (``is_busy`` false); ``resume`` returns
  to ENABLED with ``is_homed`` kept. Recovery from FAULT: ``disable``, ``enable``, ``home``.

The machine moves nothing: the node runs the trajectories (``joint_model.MoveJpTrajectory``)
and tells the machine when motion starts and ends. Every call returns a list of ``Event``
``(kind, payload, stamp)`` for the node to publish, in order:

* ``operating_state``: payload ``OperatingState(state, is_homed, is_busy)``, only on change;
* ``status``: ``PSM1: current state <sub-state>`` when the sub-state changes;
* ``warning`` / ``error``: the text, ready for the ``warning``/``error`` topics.

How a mock node uses it::

    sm = PsmStateMachine("PSM1"); publish(sm.start(now))
    publish(sm.command(msg.string, now))            # state_command
    if sm.is_homing and homing is None: homing = MoveJpTrajectory(q, HOME_JP); t0 = now
    if not sm.can_move(): publish(sm.motion_rejected("move_jp", now))   # throttled warning
    else: traj = MoveJpTrajectory(...); publish(sm.set_busy(True, now))
    each tick: drop the trajectory if not sm.is_busy (it was stopped); when traj.done(now - t0):
        publish(sm.set_busy(False, now))            # ends homing too
    on joint_model.fault: publish(sm.fault(tracking_error_text("PSM1", mask), now))
"""
import collections
import math

UNDEFINED, DISABLED, ENABLED, PAUSED, FAULT = "UNDEFINED", "DISABLED", "ENABLED", "PAUSED", "FAULT"
COMMANDS = ("enable", "disable", "pause", "resume", "home", "unhome")
ACCEPTED = {
    UNDEFINED: (),
    DISABLED: ("enable", "disable", "unhome"),
    ENABLED: ("enable", "disable", "pause", "home", "unhome"),
    PAUSED: ("disable", "pause", "resume", "unhome"),
    FAULT: ("disable", "unhome"),
}
#: The dVRK repeats "arm not ready" at most once per this many seconds.
NOT_READY_THROTTLE_S = 2.0

OPERATING_STATE, WARNING, ERROR, STATUS = "operating_state", "warning", "error", "status"
Event = collections.namedtuple("Event", "kind payload stamp")
OperatingState = collections.namedtuple("OperatingState", "state is_homed is_busy")


def tracking_error_text(arm_name, joint_mask):
    """The error text of a PID tracking fault, for ``PsmStateMachine.fault``.

    ``joint_mask`` lists, per PID joint, whether it was over tolerance. The real PSM's PID has
    seven joints (the six arm joints then the jaw), so pass e.g. ``list(fault_joints) + [False]``.
    """
    mask = " ".join("1" if flag else "0" for flag in joint_mask)
    return "received [%s-PID: tracking error, mask (1 for error): %s]" % (arm_name, mask)


def _clock(now):
    if isinstance(now, bool) or not isinstance(now, (int, float)) or not math.isfinite(now):
        raise ValueError("now must be a finite time in seconds, got %r" % (now,))
    return float(now)


class PsmStateMachine:
    """Operating state, ``is_homed`` and ``is_busy`` of one arm; see the module docstring."""

    def __init__(self, arm_name="PSM1"):
        if not isinstance(arm_name, str) or not arm_name:
            raise ValueError("arm_name must be a non-empty string, got %r" % (arm_name,))
        self.arm_name = arm_name
        self._state = UNDEFINED
        self._homed = False
        self._busy = False
        self._homing = False
        self._published = OperatingState(UNDEFINED, False, False)
        self._published_sub = UNDEFINED
        self._not_ready_count = 0
        self._not_ready_last = None

    # -- read-only view -----------------------------------------------------------------------
    @property
    def state(self):
        return self._state

    @property
    def is_homed(self):
        return self._homed

    @property
    def is_busy(self):
        return self._busy

    @property
    def is_homing(self):
        """True from an accepted ``home`` until ``set_busy(False)`` (or anything that stops it)."""
        return self._homing

    @property
    def sub_state(self):
        if self._state != ENABLED:
            return self._state
        if self._homing:
            return "HOMING"
        return "HOMED" if self._homed else ENABLED

    @property
    def state_text(self):
        """The state as the dVRK writes it in warnings, e.g. ``ENABLED (HOMED)``."""
        return "%s (%s)" % (self._state, self.sub_state)

    def can_move(self):
        """True when ``servo_*``/``move_*`` are accepted: ENABLED, homed and not homing."""
        return self._state == ENABLED and self._homed and not self._homing

    def not_ready_warning(self, kind):
        """The dVRK's text for a rejected motion command ``kind`` (e.g. ``servo_jp``)."""
        return "%s: %s, arm not ready" % (self.arm_name, kind)

    # -- inputs -------------------------------------------------------------------------------
    def start(self, now):
        """Leave UNDEFINED for DISABLED (the arm's start-up); call once."""
        now = _clock(now)
        if self._state != UNDEFINED:
            raise ValueError("%s: start() called twice (state is %s)" % (self.arm_name, self._state))
        self._state = DISABLED
        return self._changes(now, [])

    def command(self, name, now):
        """Apply a ``state_command`` string; returns the events it causes."""
        now = _clock(now)
        if name not in COMMANDS:
            return [Event(WARNING, "%s: %s doesn't seem to be a valid state_command" % (self.arm_name, name), now)]
        if name not in ACCEPTED[self._state]:
            text = '%s: command "%s" is not supported in state "%s"' % (self.arm_name, name, self.state_text)
            return [Event(WARNING, text, now)]
        if name == "enable":
            self._state = ENABLED
        elif name == "disable":
            self._state, self._homed = DISABLED, False
            self._stop()
        elif name == "pause":
            self._state = PAUSED
            self._stop()
        elif name == "resume":
            self._state = ENABLED
        elif name == "home":
            if not self._homed:
                self._homed = self._busy = self._homing = True
        elif name == "unhome":
            self._homed = False
            self._stop()
        return self._changes(now, [])

    def fault(self, error_text, now):
        """Go to FAULT (from any started state) and report ``<arm>: <error_text>`` on ``error``."""
        now = _clock(now)
        if not isinstance(error_text, str) or not error_text:
            raise ValueError("error_text must be a non-empty string, got %r" % (error_text,))
        if self._state == UNDEFINED:
            raise ValueError("%s: fault() before start()" % self.arm_name)
        self._state = FAULT
        self._stop()
        return self._changes(now, [Event(ERROR, "%s: %s" % (self.arm_name, error_text), now)])

    def set_busy(self, busy, now):
        """The node starts (True) or ends (False) a trajectory; False also ends homing.

        Starting needs ``can_move()``: a ValueError says the node forgot to check it. Ending
        when nothing runs (e.g. after a pause stopped it) changes nothing.
        """
        now = _clock(now)
        if busy:
            if not self.can_move():
                raise ValueError("%s: set_busy(True) in state %s; check can_move() first"
                                 % (self.arm_name, self.state_text))
            self._busy = True
        else:
            self._stop()
        return self._changes(now, [])

    def begin_busy(self, now):
        """Same as ``set_busy(True, now)``."""
        return self.set_busy(True, now)

    def end_busy(self, now):
        """Same as ``set_busy(False, now)``."""
        return self.set_busy(False, now)

    def motion_rejected(self, kind, now):
        """A ``kind`` command (servo_jp, move_jp...) arrived while not ``can_move()``.

        Returns the dVRK's throttled warning: at most one per ``NOT_READY_THROTTLE_S``, with
        ``" (N errors)"`` appended once more than one rejection was counted.
        """
        now = _clock(now)
        events = []
        last = self._not_ready_last
        if last is None or not (0.0 <= now - last <= NOT_READY_THROTTLE_S):
            text = self.not_ready_warning(kind)
            if self._not_ready_count > 1:
                text += " (%d errors)" % self._not_ready_count
            events.append(Event(WARNING, text, now))
            self._not_ready_last = now
        self._not_ready_count += 1
        return events

    # -- internals ----------------------------------------------------------------------------
    def _stop(self):
        self._busy = self._homing = False

    def _changes(self, now, events):
        snapshot = OperatingState(self._state, self._homed, self._busy)
        if snapshot != self._published:
            events.append(Event(OPERATING_STATE, snapshot, now))
            self._published = snapshot
        sub = self.sub_state
        if sub != self._published_sub:
            events.append(Event(STATUS, "%s: current state %s" % (self.arm_name, sub), now))
            self._published_sub = sub
        if self.can_move():
            self._not_ready_count, self._not_ready_last = 0, None
        return events
