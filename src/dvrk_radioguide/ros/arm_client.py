"""A small client for one dVRK arm over its CRTK topics, in the spirit of crtk_python_client.

    arm = ArmClient("PSM1")
    missing = arm.wait_for_connections(timeout=5.0)   # names of topics that do not answer
    arm.enable(timeout=5.0) and arm.home(timeout=10.0)
    arm.move_jp(q).wait(timeout=10.0)
    arm.servo_jp(q)
    q = arm.measured_jp(max_age=0.05)                   # raises StaleData when older

Waits use the order in which operating_state messages arrive, not their stamps, so that a
robot whose clock is offset from ours (the dVRK often runs on another workstation) still
works. Timeouts are wall-clock seconds. Every wait also returns early (False) on shutdown.
"""
import threading
import time

import numpy as np
import rospy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from .. import psm_model
from .crtk import OperatingState, StringStamped


class StaleData(RuntimeError):
    """A measurement is missing or older than the caller accepts."""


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

    def __init__(self, arm="PSM1", expected_interval=0.01, on_command=None, cartesian=True):
        self.arm = arm.strip("/")
        self.expected_interval = expected_interval
        #: Called as ``on_command(topic, msg)`` after each command is published (e.g. to record it).
        self.on_command = on_command
        self._lock = threading.Condition()
        self._latest = {}
        # (arrival index, state, is_homed, is_busy) of every operating_state message
        self._states = []
        self._state_count = 0
        self.warnings = []
        self.errors = []
        ns = "/" + self.arm + "/"
        self._pub_state = rospy.Publisher(ns + "state_command", StringStamped, queue_size=10, latch=True)
        self._pub_servo = rospy.Publisher(ns + "servo_jp", JointState, queue_size=10)
        self._pub_move = rospy.Publisher(ns + "move_jp", JointState, queue_size=10)
        self._subs = [
            rospy.Subscriber(ns + "operating_state", OperatingState, self._on_state, queue_size=50),
            rospy.Subscriber(ns + "measured_js", JointState, self._keep("measured_js"), queue_size=5),
            rospy.Subscriber(ns + "setpoint_js", JointState, self._keep("setpoint_js"), queue_size=5),
            rospy.Subscriber(ns + "warning", String, self._on_text(self.warnings), queue_size=50),
            rospy.Subscriber(ns + "error", String, self._on_text(self.errors), queue_size=50),
        ]
        if cartesian:  # ``cartesian=False`` saves two 100 Hz subscriptions for a joint-space client
            self._subs += [
                rospy.Subscriber(ns + "measured_cp", PoseStamped, self._keep("measured_cp"), queue_size=5),
                rospy.Subscriber(ns + "local/measured_cp", PoseStamped, self._keep("local/measured_cp"),
                                 queue_size=5),
            ]

    # -- callbacks -------------------------------------------------------------------------
    def _keep(self, name):
        def callback(msg):
            with self._lock:
                latest = self._latest.setdefault(name, _Latest())
                latest.msg, latest.received = msg, rospy.get_rostime()
                latest.count += 1
                self._lock.notify_all()
        return callback

    def _on_text(self, store):
        def callback(msg):
            with self._lock:
                store.append(msg.data)
                del store[:-100]
                self._lock.notify_all()
        return callback

    def _on_state(self, msg):
        with self._lock:
            self._states.append((self._state_count, msg.state, msg.is_homed, msg.is_busy, time.time()))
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
                self._lock.wait(0.05)
            result = missing()
        if not result:
            # The arm answers, but our command topics may not be connected yet: a servo_jp or
            # move_jp published before the connection is made is lost without a word.
            publishers = (("state_command", self._pub_state), ("servo_jp", self._pub_servo),
                          ("move_jp", self._pub_move))
            while any(p.get_num_connections() == 0 for _, p in publishers) and time.time() < deadline \
                    and not rospy.is_shutdown():
                time.sleep(0.01)
            result += ["/%s/%s (no subscriber)" % (self.arm, name)
                       for name, p in publishers if p.get_num_connections() == 0]
        return result

    # -- commands --------------------------------------------------------------------------
    def _command(self, name):
        with self._lock:
            generation = self._state_count
        msg = StringStamped()
        msg.header.stamp = rospy.get_rostime()
        msg.string = name
        self._pub_state.publish(msg)
        self._sent("state_command", msg)
        return generation

    def state_command(self, name):
        """Send any ``state_command`` string (enable, pause, resume...) without waiting."""
        self._command(name)

    def _wait(self, predicate, timeout):
        deadline = time.time() + timeout
        with self._lock:
            while not predicate():
                remaining = deadline - time.time()
                if remaining <= 0 or rospy.is_shutdown():
                    return False
                self._lock.wait(min(remaining, 0.05))
            return True

    def enable(self, timeout=5.0):
        """Ask for ENABLED and wait for it; False on timeout."""
        self._command("enable")
        return self._wait(lambda: bool(self._states) and self._states[-1][1] == "ENABLED", timeout)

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
            return last[1] == "ENABLED" and last[2] and not last[3] and time.time() - last[4] >= settle

        while time.time() < deadline and not rospy.is_shutdown():
            if self._wait(settled, min(0.05, max(deadline - time.time(), 0.0))):
                return True
        return False

    def move_jp(self, q):
        """Start an interpolated joint move; returns a handle whose ``wait()`` blocks."""
        q = self._check_q(q)
        with self._lock:
            generation = self._state_count
        msg = self._joint_state(q)
        self._pub_move.publish(msg)
        self._sent("move_jp", msg)
        return MoveHandle(self, generation)

    def servo_jp(self, q):
        """Send a direct joint setpoint (it must be reachable within one servo tick)."""
        msg = self._joint_state(self._check_q(q))
        self._pub_servo.publish(msg)
        self._sent("servo_jp", msg)

    def _sent(self, name, msg):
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

        return self._wait(arrived, timeout)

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
        """(position, velocity, stamp) in the dVRK joint order; 2.3 names accepted."""
        msg = self._fresh("measured_js", self._age(max_age))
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
