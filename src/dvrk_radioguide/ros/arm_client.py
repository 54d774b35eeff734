"""A small client for one dVRK arm over its CRTK topics, in the spirit of crtk_python_client.

    arm = ArmClient("PSM1")
    missing = arm.wait_for_connections(timeout=5.0)   # names of topics that do not answer
    arm.enable(timeout=5.0) and arm.home(timeout=10.0)
    arm.move_jp(q).wait(timeout=10.0)
    arm.servo_jp(q)
    q = arm.measured_jp(max_age=0.05)                   # raises StaleData when older

Waits use the order in which operating_state messages arrive, not their stamps, so that a
robot whose clock is offset from ours (the dVRK often runs on another workstation) still
works. Timeouts are wall-clock seconds. Every wait also returns early (False) on shutdown, and
on FAULT (or DISABLED during a move). On a lockstep bench (``lockstep.py``) the waits poll at this
process's turns and ``home``'s settling time counts simulated seconds.

Fail-closed pieces the localisation node relies on:

- every ``measured_js`` sample is checked (``run.watchdog.JointStateValidator``: finite, six
  positions, the PSM's names, stamps not going backwards); a rejected one is counted with its
  reason and never becomes the latest; ``measured_cp`` samples must be finite;
- ``commands=False`` (the node's ``~dry_run``) creates no command publisher at all: every
  command method raises ``CommandsDisabled``;
- ``guard(previous_setpoint, q)`` is asked before every ``servo_jp``; a reason (not None) raises
  ``CommandRefused`` and nothing is published;
- every publisher is under ``/<arm>/`` (checked when it is made), so the client commands only
  its own arm.
"""
import threading
import time
import warnings

import numpy as np
import rospy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from std_msgs.msg import Empty

from ..robot import psm_model
from ..robot.arm_namespace import arm_topic, check_arm_name
from ..run.transport import CommandRefused, CommandsDisabled, StaleData  # noqa: F401 - this client raises them
from ..run.watchdog import JointStateValidator
from . import lockstep
from .crtk import OperatingState, StringStamped


def pose_to_matrix(pose):
    """4x4 homogeneous matrix of a geometry_msgs/Pose."""
    p, o = pose.position, pose.orientation
    x, y, z, w = o.x, o.y, o.z, o.w
    n = x * x + y * y + z * z + w * w
    s = 2.0 / n if n > 0 else 0.0
    m = np.eye(4)
    m[:3, :3] = [
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ]
    m[:3, 3] = [p.x, p.y, p.z]
    return m


class _Latest(object):
    """The last message of a topic with its arrival time (ROS time) and a count."""

    def __init__(self):
        self.msg = None
        self.received = None
        self.count = 0


class MoveHandle(object):
    """Returned by ``move_jp``: ``wait()`` blocks until the arm reported busy, then idle."""

    def __init__(self, client, generation):
        self._client = client
        self._generation = generation

    def wait(self, timeout=10.0):
        return self._client._wait_busy_then_idle(self._generation, timeout)


class ArmClient(object):
    """One arm (``PSM1``...) of a dVRK 2.2 console, or of the mock PSM."""

    def __init__(self, arm="PSM1", expected_interval=0.01, on_command=None, cartesian=True, commands=True,
                 guard=None, measured_cp=None, on_measured_js=None, setpoint_js=True, local_cp=None):
        self.arm = check_arm_name(arm)
        #: Called as ``on_measured_js(msg)`` with every measured_js message, good or rejected (e.g.
        #: to record it), so a client needs no second subscription to a 1 kHz topic.
        self.on_measured_js = on_measured_js
        self.expected_interval = expected_interval
        #: Called as ``on_command(topic, msg)`` after each command is published (e.g. to record it).
        self.on_command = on_command
        #: ``guard(previous_servo_setpoint or None, q) -> reason or None``, asked before each servo_jp.
        self.guard = guard
        self.commands_enabled = bool(commands)
        self._lock = threading.Condition()
        self._latest = {}
        # (arrival index, state, is_homed, is_busy) of every operating_state message
        self._states = []
        self._state_count = 0
        self.warnings = []
        self.errors = []
        self.text_counts = {"warning": 0, "error": 0}  # monotonic: texts ever received
        self.js_validator = JointStateValidator()
        self.rejected_cp = 0
        self.last_servo_setpoint = None
        #: ROS time (s) of the last servo_jp / move_jp published, and of the last state_command.
        self.t_last_motion = None
        self.t_last_state_command = None
        self.sent = {"servo_jp": 0, "move_jp": 0, "state_command": 0, "hold": 0}
        self._pubs = {}
        if self.commands_enabled:
            self._pubs = {
                "state_command": rospy.Publisher(arm_topic(self.arm, "state_command"), StringStamped, queue_size=10,
                                                 latch=True),
                "servo_jp": rospy.Publisher(arm_topic(self.arm, "servo_jp"), JointState, queue_size=10),
                "move_jp": rospy.Publisher(arm_topic(self.arm, "move_jp"), JointState, queue_size=10),
            }
            # Synchronous (no queue): hold is sent from a shutdown hook, before the connections close.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SyntaxWarning)  # rospy's note on queue_size=None
                self._pubs["hold"] = rospy.Publisher(arm_topic(self.arm, "hold"), Empty, queue_size=None)
            for name in self.command_topics():
                if not name.startswith("/%s/" % self.arm):  # never command another arm's namespace
                    raise RuntimeError("ArmClient(%s) would publish on %s" % (self.arm, name))
        ns = "/" + self.arm + "/"
        self._subs = [
            rospy.Subscriber(ns + "operating_state", OperatingState, self._on_state, queue_size=50),
            rospy.Subscriber(ns + "measured_js", JointState, self._on_measured_js, queue_size=5),
            rospy.Subscriber(ns + "warning", String, self._on_text(self.warnings, "warning"), queue_size=50),
            rospy.Subscriber(ns + "error", String, self._on_text(self.errors, "error"), queue_size=50),
        ]
        if setpoint_js:  # ``setpoint_js=False`` saves a 1 kHz subscription for a client that never reads it
            self._subs.append(rospy.Subscriber(ns + "setpoint_js", JointState, self._keep("setpoint_js"), queue_size=5))
        if cartesian or measured_cp:  # measured_cp only: ``cartesian=False, measured_cp=True``
            self._subs.append(rospy.Subscriber(ns + "measured_cp", PoseStamped, self._on_measured_cp, queue_size=5))
        # ``cartesian=False`` saves the 100 Hz local/measured_cp for a joint-space client;
        # ``local_cp=True`` keeps it (the start-up check of the kinematics compares with it).
        if cartesian or local_cp:
            self._subs.append(rospy.Subscriber(ns + "local/measured_cp", PoseStamped, self._keep("local/measured_cp"),
                                               queue_size=5))

    def command_topics(self):
        """The resolved names of every topic this client publishes on (empty with commands=False)."""
        return sorted(p.resolved_name for p in self._pubs.values())

    def text_subscribers_connected(self):
        """Whether the error and warning subscriptions have a publisher (latched texts then arrive)."""
        return all(sub.get_num_connections() > 0 for sub in self._subs
                   if sub.resolved_name.endswith(("/error", "/warning")))

    # -- callbacks -------------------------------------------------------------------------
    def _keep(self, name):
        def callback(msg):
            with self._lock:
                latest = self._latest.setdefault(name, _Latest())
                latest.msg, latest.received = msg, rospy.get_rostime()
                latest.count += 1
                self._lock.notify_all()
        return callback

    def _on_measured_js(self, msg):
        with self._lock:
            q, _ = self.js_validator.check(msg.name, msg.position, msg.header.stamp.to_sec())
            if q is not None:  # rejected samples and repeats never become the latest
                latest = self._latest.setdefault("measured_js", _Latest())
                latest.msg, latest.received, latest.q = msg, rospy.get_rostime(), q
                latest.count += 1
            self._lock.notify_all()
        if self.on_measured_js is not None:
            self.on_measured_js(msg)

    def _on_measured_cp(self, msg):
        p, o = msg.pose.position, msg.pose.orientation
        values = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w], dtype=float)
        with self._lock:
            if not np.all(np.isfinite(values)) or not np.linalg.norm(values[3:]) > 0.5:
                self.rejected_cp += 1
                return
            latest = self._latest.setdefault("measured_cp", _Latest())
            latest.msg, latest.received = msg, rospy.get_rostime()
            latest.count += 1
            self._lock.notify_all()

    def _on_text(self, store, kind):
        def callback(msg):
            with self._lock:
                store.append(msg.data)
                del store[:-100]
                self.text_counts[kind] += 1
                self._lock.notify_all()
        return callback

    def text_mark(self):
        """A mark for ``texts_since``: how many error and warning texts arrived so far."""
        with self._lock:
            return dict(self.text_counts)

    def texts_since(self, mark):
        """(errors, warnings) that arrived after ``mark`` (at most the last 100 of each)."""
        with self._lock:
            out = []
            for kind, store in (("error", self.errors), ("warning", self.warnings)):
                n = min(self.text_counts[kind] - mark.get(kind, 0), len(store))
                out.append(list(store[len(store) - n:]) if n > 0 else [])
            return tuple(out)

    def received_at(self, name):
        """ROS arrival time (s) of the last accepted ``name`` message (measured_js...), or None."""
        with self._lock:
            latest = self._latest.get(name)
            return None if latest is None or latest.received is None else latest.received.to_sec()

    def health(self):
        """What the node's watchdog needs, read under one lock: a dict."""
        with self._lock:
            js, cp = self._latest.get("measured_js"), self._latest.get("measured_cp")
            v = self.js_validator
            return {"state": None if not self._states else tuple(self._states[-1][1:4]),
                    "js_received": None if js is None else js.received.to_sec(),
                    "cp_received": None if cp is None else cp.received.to_sec(),
                    "js_consecutive": v.consecutive, "js_rejection": v.last_rejection}

    def rejection_counts(self):
        with self._lock:
            out = dict(self.js_validator.counts)
            out["rejected_cp"] = self.rejected_cp
            out["accepted_js"] = self.js_validator.accepted
            out["repeated_js"] = self.js_validator.repeats
            return out

    def _on_state(self, msg):
        with self._lock:
            self._states.append((self._state_count, msg.state, msg.is_homed, msg.is_busy,
                                 lockstep.arrival(msg.header.stamp)))
            self._state_count += 1
            del self._states[:-1000]
            self._lock.notify_all()

    # -- state ----------------------------------------------------------------------------------
    def operating_state(self):
        """(state, is_homed, is_busy) of the last operating_state message, or None."""
        with self._lock:
            if not self._states:
                return None
            _, state, homed, busy, _ = self._states[-1]
            return state, homed, busy

    def is_enabled(self):
        s = self.operating_state()
        return s is not None and s[0] == "ENABLED"

    def is_homed(self):
        s = self.operating_state()
        return s is not None and s[1]

    def is_busy(self):
        s = self.operating_state()
        return s is not None and s[2]

    def wait_for_connections(self, timeout=5.0, topics=("operating_state",)):
        """Wait until the arm answers; returns the list of topics still missing (empty = ok).

        The dVRK publishes no joint states while DISABLED, so only ``operating_state`` (latched)
        is required by default; ask for ``measured_js`` once the arm is enabled.
        """
        deadline = time.time() + timeout

        def missing():
            out = []
            for topic in topics:
                if topic == "operating_state":
                    if not self._states:
                        out.append("/%s/operating_state" % self.arm)
                elif topic not in self._latest:
                    out.append("/%s/%s" % (self.arm, topic))
            return out

        with self._lock:
            while missing() and time.time() < deadline and not rospy.is_shutdown():
                lockstep.wait(self._lock, 0.05)
            result = missing()
        if not result:
            # The arm answers, but our command topics may not be connected yet: a servo_jp or
            # move_jp published before the connection is made is lost without a word.
            publishers = [(name, self._pubs[name]) for name in ("state_command", "servo_jp", "move_jp")
                          if name in self._pubs]
            while any(p.get_num_connections() == 0 for _, p in publishers) and time.time() < deadline \
                    and not rospy.is_shutdown():
                time.sleep(0.01)
            result += ["/%s/%s (no subscriber)" % (self.arm, name)
                       for name, p in publishers if p.get_num_connections() == 0]
        return result

    # -- commands --------------------------------------------------------------------------
    def _publisher(self, name):
        if not self.commands_enabled:
            raise CommandsDisabled("%s: %s refused: this client was made with commands disabled (dry run)"
                                   % (self.arm, name))
        return self._pubs[name]

    def _command(self, name):
        pub = self._publisher("state_command")
        with self._lock:
            generation = self._state_count
        msg = StringStamped()
        msg.header.stamp = rospy.get_rostime()
        msg.string = name
        pub.publish(msg)
        self.t_last_state_command = msg.header.stamp.to_sec()
        self._sent("state_command", msg)
        return generation

    def hold(self):
        """Ask the arm to stop where it is (CRTK ``hold``: ends a running move_jp)."""
        pub = self._publisher("hold")
        pub.publish(Empty())
        self.sent["hold"] += 1

    def state_command(self, name):
        """Send any ``state_command`` string (enable, pause, resume...) without waiting."""
        self._command(name)

    def _wait(self, predicate, timeout, fail=None):
        deadline = time.time() + timeout
        with self._lock:
            while not predicate():
                remaining = deadline - time.time()
                if remaining <= 0 or rospy.is_shutdown() or (fail is not None and fail()):
                    return False
                lockstep.wait(self._lock, min(remaining, 0.05))
            return True

    def _failed_since(self, generation, states=("FAULT",)):
        """A predicate: an operating_state in ``states`` arrived at or after ``generation``."""
        return lambda: any(s[1] in states for s in self._states if s[0] >= generation)

    def enable(self, timeout=5.0):
        """Ask for ENABLED and wait for it; False on timeout or FAULT."""
        generation = self._command("enable")
        return self._wait(lambda: bool(self._states) and self._states[-1][1] == "ENABLED", timeout,
                          fail=self._failed_since(generation))

    def disable(self, timeout=5.0):
        self._command("disable")
        return self._wait(lambda: bool(self._states) and self._states[-1][1] == "DISABLED", timeout)

    def home(self, timeout=10.0, settle=0.15):
        """Home and wait until homed and idle for ``settle`` seconds after the last busy phase.

        The real console reports ``is_homed`` about 1 ms after the command and toggles
        ``is_busy`` before the homing move starts, so neither flag alone means "arrived".
        """
        state = self.operating_state()
        if state is not None and state[0] == "ENABLED" and state[1] and not state[2]:
            # Already homed and idle: the arm changes nothing, so no operating_state would come
            # (crtk_python_client returns at once too).
            self._command("home")
            return True
        generation = self._command("home")
        deadline = time.time() + timeout

        def settled():
            after = [s for s in self._states if s[0] >= generation]
            if not after or not any(s[3] for s in after):
                return False
            last = self._states[-1]
            return last[1] == "ENABLED" and last[2] and not last[3] and lockstep.now() - last[4] >= settle

        failed = self._failed_since(generation, ("FAULT", "DISABLED", "PAUSED"))
        while time.time() < deadline and not rospy.is_shutdown():
            if self._wait(settled, min(0.05, max(deadline - time.time(), 0.0)), fail=failed):
                return True
            with self._lock:
                if failed():
                    return False
        return False

    def move_jp(self, q):
        """Start an interpolated joint move; returns a handle whose ``wait()`` blocks."""
        pub = self._publisher("move_jp")
        q = self._check_q(q)
        with self._lock:
            generation = self._state_count
        msg = self._joint_state(q)
        pub.publish(msg)
        self.t_last_motion = msg.header.stamp.to_sec()
        self.last_servo_setpoint = None  # the next servo stream starts from wherever the move ends
        self._sent("move_jp", msg)
        return MoveHandle(self, generation)

    def servo_jp(self, q):
        """Send a direct joint setpoint (it must be reachable within one servo tick).

        ``guard`` is asked first: a reason raises ``CommandRefused`` and nothing is sent.
        """
        pub = self._publisher("servo_jp")
        q = self._check_q(q)
        if self.guard is not None:
            reason = self.guard(self.last_servo_setpoint, q)
            if reason is not None:
                raise CommandRefused(reason)
        msg = self._joint_state(q)
        pub.publish(msg)
        self.t_last_motion = msg.header.stamp.to_sec()
        self.last_servo_setpoint = q
        self._sent("servo_jp", msg)

    def _sent(self, name, msg):
        self.sent[name] += 1
        if self.on_command is not None:
            self.on_command("/%s/%s" % (self.arm, name), msg)

    def _wait_busy_then_idle(self, generation, timeout):
        def arrived():
            after = [s for s in self._states if s[0] >= generation]
            seen_busy = False
            for s in after:
                if s[3]:
                    seen_busy = True
                elif seen_busy:
                    return True
            return False

        return self._wait(arrived, timeout, fail=self._failed_since(generation, ("FAULT", "DISABLED", "PAUSED")))

    # -- measurements ------------------------------------------------------------------
    def _fresh(self, name, max_age):
        with self._lock:
            latest = self._latest.get(name)
        if latest is None or latest.msg is None:
            raise StaleData("no %s received from /%s yet" % (name, self.arm))
        if max_age is not None:
            age = (rospy.get_rostime() - latest.received).to_sec()
            if age > max_age:
                raise StaleData("/%s/%s is %.3f s old (accepting %.3f s)" % (self.arm, name, age, max_age))
        return latest.msg

    def measured_js(self, max_age=None):
        """(position, velocity, stamp) of the last accepted sample, in the dVRK joint order (2.3
        names accepted). Rejected samples never count: with none accepted, or the last accepted
        one too old, ``StaleData`` says why (with the last rejection's reason)."""
        try:
            msg = self._fresh("measured_js", self._age(max_age))
        except StaleData as exc:
            rejection = self.js_validator.last_rejection
            if rejection is not None and self.js_validator.consecutive > 0:
                raise StaleData("%s; the %d samples since were rejected: %s" % (
                    exc, self.js_validator.consecutive, rejection[1]))
            raise
        order = psm_model.joint_order(msg.name)
        position = np.asarray(msg.position, dtype=float)[order]
        velocity = np.asarray(msg.velocity, dtype=float)[order] if len(msg.velocity) == len(msg.name) else np.zeros(6)
        return position, velocity, msg.header.stamp

    def measured_jp(self, max_age=None):
        return self.measured_js(max_age)[0]

    def setpoint_jp(self, max_age=None):
        msg = self._fresh("setpoint_js", self._age(max_age))
        return np.asarray(msg.position, dtype=float)[psm_model.joint_order(msg.name)]

    def measured_cp(self, max_age=None, local=False):
        """Jaw-tip pose as a 4x4 matrix (``local``: kinematic chain only, frame 0 at the RCM)."""
        msg = self._fresh("local/measured_cp" if local else "measured_cp", self._age(max_age))
        return pose_to_matrix(msg.pose)

    def _age(self, max_age):
        return 10.0 * self.expected_interval if max_age == "default" else max_age

    # -- helpers ---------------------------------------------------------------------------
    @staticmethod
    def _check_q(q):
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (psm_model.N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError("a PSM joint command needs 6 finite values, got %r" % (q,))
        return q

    @staticmethod
    def _joint_state(q):
        msg = JointState()
        msg.header.stamp = rospy.get_rostime()
        msg.name = list(psm_model.JOINT_NAMES)
        msg.position = [float(v) for v in q]
        return msg
