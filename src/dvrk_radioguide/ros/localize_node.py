"""The localisation node: ``rosrun dvrk_radioguide hybrid_localize.py`` (docs/localize_node.md).

The run itself (the operator flow, the control cycle, the watchdogs, the record) is
``run.localize_run``, which never imports rospy. This module is its ROS edge: the private
parameters and ``/use_sim_time``, and ``RosTransport``, the run's ``run.transport.Transport``
over ROS: ROS time, the arm through ``ArmClient`` (``/<arm>/`` topics only), the probe readings
(``~reading_topic``), ``~confirm``, the node's own publishers (private ``~`` topics only, made by
``node_publishers``) and the record's rosbag. On a lockstep bench (``lockstep.py``, the ROS
end-to-end tests) every wait of the run is a lockstep wait and its wall clock is ROS time, so
the run does the same whatever the machine's load; elsewhere they are the wall-clock waits.

Exit codes: 0 localised; 1 not localised; 2 bad parameters or set-up (nothing moved); 3 aborted
by the operator; 4 aborted by the robot, a sensor or the safety envelope (``run.outcomes``).
"""
import json
import threading
import time

import rospy
from geometry_msgs.msg import Point, PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64, String
from visualization_msgs.msg import Marker, MarkerArray

from ..robot import psm_model
from ..run import markers as marker_specs
from ..run.localize_run import run_localization
from ..run.transport import Arm, Reading, ReadingInbox, Transport
from .arm_client import ArmClient
from . import lockstep
from .stack_dump import dump_stacks_on_sigusr1
from .crtk import OperatingState
from dvrk_radioguide.msg import ProbeReading

# ArmClient is the run's arm: it has every method of the interface (test_run_flow checks it).
Arm.register(ArmClient)

#: The node's own topics: name (private, under ``~``) -> (type, queue size, latched).
NODE_TOPICS = {
    "status": (String, 10, True),
    "cps_raw": (Float64, 10, False),
    "cps_filtered": (Float64, 10, False),
    "estimated_source": (PointStamped, 10, True),
    "markers": (MarkerArray, 2, True),
    "dry_run/servo_jp": (JointState, 20, False),
}
#: Wall time (s) the node waits at most after its run for its queued messages to leave, and the
#: time it gives the last write after the queues are empty.
FINAL_FLUSH_S = 5.0
FINAL_WRITE_S = 0.2
#: How a marker kind of ``run.markers`` is drawn.
MARKER_TYPES = {marker_specs.ARROW: Marker.ARROW, marker_specs.LINE_LIST: Marker.LINE_LIST,
                marker_specs.LINE_STRIP: Marker.LINE_STRIP, marker_specs.SPHERE_LIST: Marker.SPHERE_LIST,
                marker_specs.SPHERE: Marker.SPHERE}


def node_publishers(make, dry_run, names=None):
    """The node's publishers, name -> ``make("~" + name, type, queue_size=, latch=)`` (``make`` is
    ``rospy.Publisher``): every one private; ``dry_run/servo_jp`` only in a dry run. ``names``:
    only these (all when None)."""
    out = {}
    for name, (kind, queue_size, latch) in NODE_TOPICS.items():
        if (name == "dry_run/servo_jp" and not dry_run) or (names is not None and name not in names):
            continue
        out[name] = make("~" + name, kind, queue_size=queue_size, latch=latch)
    return out


class BagWriter:
    """A rosbag written from several threads (subscriber callbacks and the control loop)."""

    def __init__(self, path):
        import rosbag  # only a node that records needs it (~bag false: no rosbag)

        self.path = path
        self._lock = threading.Lock()
        self._bag = rosbag.Bag(path, "w")
        self.count = 0

    def write(self, topic, msg, t=None):
        with self._lock:
            if self._bag is None:
                return
            try:
                self._bag.write(topic, msg, t if t is not None else rospy.get_rostime())
                self.count += 1
            except (ValueError, OSError) as exc:  # a closed or broken bag must not stop the arm loop
                rospy.logwarn_throttle(5.0, "hybrid_localize: rosbag write failed: %s" % exc)

    def close(self):
        with self._lock:
            if self._bag is not None:
                self._bag.close()
                self._bag = None


def _ros_now():
    try:
        return rospy.get_rostime().to_sec()
    except Exception:  # noqa: BLE001 - before init or after shutdown
        return time.time()


class RosTransport(Transport):
    """The run's transport over ROS (``run.transport.Transport``; one node, one arm).

    ``guard(previous, q)`` is ArmClient's last gate before each servo_jp (the safety envelope);
    ``dry_run`` makes ArmClient with no command publisher at all; ``bag_joint_rate`` (Hz) thins
    the measured_js samples recorded in the bag.
    """

    def __init__(self, arm_name, reading_topic, dry_run, guard, bag_joint_rate):
        self.arm_name = arm_name
        self.reading_topic = reading_topic
        self.dry_run = dry_run
        self.guard = guard
        self.bag_joint_rate = bag_joint_rate
        self.use_sim_time = bool(rospy.get_param("/use_sim_time", False))
        self.confirm_topic = rospy.resolve_name("~confirm")
        self.dry_run_topic = rospy.resolve_name("~dry_run/servo_jp")
        self.arm = None
        self.bag = None
        self.inbox = ReadingInbox(wait=lockstep.wait)
        self._lock = threading.Lock()
        self._answer = None
        self._subs = []
        self._pubs = {}
        self._names = {}
        self._point_cache = {}

    @classmethod
    def for_setup(cls, setup):
        p = setup.params
        return cls(setup.arm_name, p["reading_topic"], setup.dry_run, setup.envelope.check_setpoint,
                   p["bag_joint_rate"])

    def connect(self):
        ns = "/%s/" % self.arm_name
        record_js = None if self.bag is None else self._bag_callback(ns + "measured_js", 0.95 / self.bag_joint_rate)
        self.arm = ArmClient(self.arm_name, on_command=self._record, cartesian=False, measured_cp=True,
                             commands=not self.dry_run, on_measured_js=record_js, guard=self.guard,
                             setpoint_js=False, local_cp=True)
        self._subs = [rospy.Subscriber(self.reading_topic, ProbeReading, self._on_reading, queue_size=20),
                      rospy.Subscriber("~confirm", String, self._on_confirm, queue_size=5)]
        if self.bag is not None:  # measured_js is recorded through the arm client's own subscription
            for topic, kind in ((ns + "operating_state", OperatingState), (ns + "error", String),
                                (ns + "warning", String)):
                self._subs.append(rospy.Subscriber(topic, kind, self._bag_callback(topic), queue_size=50))
        self._pubs = node_publishers(rospy.Publisher, self.dry_run)
        self._names = {name: rospy.resolve_name("~" + name) for name in self._pubs}

    # -- callbacks ------------------------------------------------------------------------------
    def _on_reading(self, msg):
        self._record(self.reading_topic, msg)
        self.inbox.put(Reading(msg.header.stamp.to_sec(), msg.cps, msg.counts, msg.dwell_s))

    def _on_confirm(self, msg):
        value = {"yes": True, "y": True, "no": False, "n": False}.get(msg.data.strip().lower())
        if value is not None:
            with self._lock:
                self._answer = value

    def _bag_callback(self, topic, min_interval=0.0):
        """Record ``topic``; with ``min_interval`` (s), a sample only that long after the last kept
        (a 1 kHz measured_js would otherwise cost the control loop its CPU; ~bag_joint_rate)."""
        last = [None]

        def callback(msg):
            if min_interval > 0.0:
                now = time.monotonic()
                if last[0] is not None and now - last[0] < min_interval:
                    return
                last[0] = now
            self._record(topic, msg)
        return callback

    def _record(self, topic, msg):
        if self.bag is not None:
            self.bag.write(topic, msg)

    # -- time -----------------------------------------------------------------------------------
    def now(self):
        return _ros_now()

    def wall_time(self):
        # In lockstep, ROS time: a deadline on the wall clock would depend on the machine's load.
        return lockstep.now()

    def sleep(self, seconds):
        lockstep.wait(None, seconds)

    def sleep_until(self, t):
        try:
            lockstep.sleep_until(t)
        except rospy.ROSInterruptException:
            return False
        return True

    def is_shutdown(self):
        return rospy.is_shutdown()

    def on_shutdown(self, callback):
        # rospy runs on_shutdown hooks before it closes the topics: the arm can still be held.
        rospy.on_shutdown(callback)

    # -- the probe ------------------------------------------------------------------------------
    def probe_has_publisher(self):
        try:
            return any(t == self.reading_topic for t, _ in rospy.get_published_topics())
        except Exception:  # noqa: BLE001 - the master is busy or gone: the caller retries until its deadline
            return False

    def latest_reading(self):
        return self.inbox.latest()

    def wait_reading(self, index, timeout):
        self.inbox.wait_newer(index, timeout)

    def reading_stamps(self):
        return self.inbox.stamps()

    def rejected_readings(self):
        return self.inbox.rejected

    # -- the operator ---------------------------------------------------------------------------
    def take_answer(self):
        with self._lock:
            value, self._answer = self._answer, None
        return value

    # -- outputs --------------------------------------------------------------------------------
    def _publish(self, name, msg, record=True):
        try:
            self._pubs[name].publish(msg)
        except rospy.ROSException:  # after shutdown: the record still gets it
            pass
        if record:
            self._record(self._names[name], msg)

    def publish_status(self, status):
        self._publish("status", String(json.dumps(status)))

    def publish_cps(self, raw, filtered):
        self._publish("cps_raw", Float64(raw))
        self._publish("cps_filtered", Float64(filtered))

    def publish_estimate(self, source):
        msg = PointStamped()
        msg.header.stamp, msg.header.frame_id = rospy.get_rostime(), "%s_base" % self.arm_name
        msg.point.x, msg.point.y, msg.point.z = source
        self._publish("estimated_source", msg)

    def publish_markers(self, markers):
        stamp = rospy.get_rostime()
        self._publish("markers", MarkerArray([self._marker(spec, stamp) for spec in markers]), record=False)

    def _points(self, spec):
        if spec.ns not in marker_specs.GROWING:
            return [Point(*p) for p in spec.points]
        # Points only appended (a latched message shares the list): each converted once.
        cache = self._point_cache.setdefault(spec.ns, [])
        cache.extend(Point(*p) for p in spec.points[len(cache):])
        return cache

    def _marker(self, spec, stamp):
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp, "%s_base" % self.arm_name
        m.ns, m.id, m.type, m.action = spec.ns, spec.id, MARKER_TYPES[spec.kind], Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = spec.scale
        m.color.r, m.color.g, m.color.b, m.color.a = spec.rgba
        if spec.points:
            m.points = self._points(spec)
        if spec.colors is not None:
            m.colors = [ColorRGBA(*c) for c in spec.colors]
        if spec.position is not None:
            m.pose.position.x, m.pose.position.y, m.pose.position.z = spec.position
        return m

    def publish_dry_setpoint(self, q):
        msg = JointState()
        msg.header.stamp = rospy.get_rostime()
        msg.name = list(psm_model.JOINT_NAMES)
        msg.position = [float(v) for v in q]
        self._publish("dry_run/servo_jp", msg)

    def set_param(self, name, value):
        rospy.set_param(name, value)

    # -- the record's bag -----------------------------------------------------------------------
    def open_bag(self, path):
        self.bag = BagWriter(path)

    def close_bag(self):
        if self.bag is not None:
            self.bag.close()

    # -- logs -----------------------------------------------------------------------------------
    def log_warning(self, text):
        rospy.logwarn("hybrid_localize: %s" % text)

    def log_error(self, text):
        rospy.logerr("hybrid_localize: %s" % text)


def startup_failed(message):
    """The latched ~status (kind startup) for whoever watches (the node then exits 2)."""
    try:
        pub = node_publishers(rospy.Publisher, False, names=("status",))["status"]
        pub.publish(String(json.dumps({"state": "aborted", "abort_kind": "startup", "reason": message,
                                       "t_abort": _ros_now()})))
        deadline = time.time() + 1.0  # let a subscriber connect and get the latched message
        while time.time() < deadline and not rospy.is_shutdown():
            time.sleep(0.05)
    except Exception:  # noqa: BLE001 - the message on stderr is what counts
        pass


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node("hybrid_localize")
    lockstep.join()  # before any topic; does nothing unless the bench runs a lockstep clock
    code = run_localization(rospy.get_param("~", {}), bool(rospy.get_param("/use_sim_time", False)),
                            rospy.get_param("/sim_clock/step", 0.005), RosTransport.for_setup,
                            startup_failed=startup_failed)
    exit_after_run(code, "hybrid_localize finished")


def queued_messages():
    """How many messages this process's publishers still hold in their connections' queues
    (rospy's ``QueuedConnection``; a publisher without a queue holds none)."""
    held = 0
    for impl in list(rospy.topics.get_topic_manager().pubs.values()):
        for conn in list(impl.connections or ()):
            held += len(getattr(conn, "_queue", None) or ())
    return held


def wait_queues_sent(timeout_s, poll_s=0.01):
    """Wait (wall clock) until no publisher of this process holds a queued message, at most
    ``timeout_s``; True once none does."""
    deadline = time.time() + timeout_s
    while queued_messages():
        if time.time() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def exit_after_run(code, reason):
    """Shut the node down and exit with ``code`` once its last messages have left.

    The last ~status (the outcome and the record's folder) goes out on a queued publisher's
    thread: a process that exits at once can take it along unsent, and whoever watches the topic
    (a supervisor, a test) then never learns where the record is. The lockstep is left first
    (the clock need not wait for this); then the node waits until every queued connection has
    handed its messages to the socket (a fixed pause is too short on a loaded machine), at most
    ``FINAL_FLUSH_S``."""
    lockstep.leave()
    wait_queues_sent(FINAL_FLUSH_S)
    time.sleep(FINAL_WRITE_S)  # the queue thread's last write, taken off the queue, may be under way
    rospy.signal_shutdown(reason)
    raise SystemExit(code)
