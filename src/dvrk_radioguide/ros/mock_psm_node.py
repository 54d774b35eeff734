"""ROS node of the mock dVRK 2.2 PSM (``rosrun dvrk_radioguide mock_psm.py _arm:=PSM1``).

Speaks the topics of a real dVRK 2.2 arm under ``/<arm>/`` (see README, "The mock PSM"), with
its operating states, warning texts, homing, ``servo_jp``/``move_jp`` behaviour and tracking
faults. Kinematics through KDL, of the instrument ``~instrument`` (the dVRK's tool name, as the
localisation node's ``~instrument``: ``psm_model.INSTRUMENTS``, default the ProGrasp 420093; an
unknown name is a start-up error, exit 2): ``measured_cp`` is the instrument's jaw-tip frame
(``<arm>_base`` = base transform * chain) and ``local/measured_cp`` the chain alone, as on the real
arm; the probe tip is never computed here.

Parameters (private): ``arm`` (PSM1), ``rate`` (100 Hz), ``aux_rate`` (default ``rate``: the
rate of jaw/*, setpoint_cp, local/* and measured_cv; lower it for a 1 kHz load test), ``config`` (config/mock_psm.yaml),
``initial_jp`` (6 values, default all 0: insertion retracted), ``base_xyz``/``base_rpy`` (the
``<arm>_base`` to RCM transform, default identity), ``joint_names`` (``2.2`` or ``2.3``),
``catch_up`` (default: the value of ``/use_sim_time``: step the joint model once per 1/rate
of ROS time even when the loop woke late, so that on a fast simulated clock the arm still
moves at its simulated speed; a stamped ``servo_jp`` then takes effect at the tick of its stamp,
so a stall of this process does not turn a stream of setpoints into one jump), ``duplicate_state_messages`` (true: each operating_state change is sent twice, as the real
console does), ``homing_busy_toggle`` (true: busy goes true/false/true as homing starts, as
observed on the real console). Fault injection (all disabled by default, times in seconds after
start on the node's clock, start being the stamp of the latched start-up operating_state):
``fault/stop_publishing_at`` (the periodic topics go silent, the state stays as it is),
``fault/fault_at`` (FAULT with an error text), ``fault/joint_noise_std`` (rad or m added to
measured_js; measured_cp is the FK of the noisy joints, as on the real arm), ``fault/nan_at``
(one measured_js sample whose positions are NaN; that tick's measured_cp stays finite),
``fault/repeat_stamps`` (true: every measured_js sample is sent twice, the repeat 0.4 us earlier
or later, as the dVRK's cisst-ros bridge, which publishes the latest state at its own rate,
sends the same state twice with a stamp equal up to rounding).

Faults can also be injected while running, to hit a chosen phase of a client's run: publish one
of ``FAULT_COMMANDS`` on ``~fault/inject`` (std_msgs/String, e.g. ``rostopic pub -1
/mock_psm/fault/inject std_msgs/String "fault"``); each injection is announced on the latched
``~fault/onset`` (String, JSON ``{"kind", "t"}`` with ``t`` the ROS time it took effect), so a
test can measure a client's reaction from it. ``resume`` clears every injected fault except
FAULT, which is left for the operator to recover as on the console (disable, enable, home).
"""
import json
import threading

import numpy as np
import rospy
from geometry_msgs.msg import PoseStamped, TwistStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Empty, String

from .. import config as cfg
from .. import paths
from ..robot import psm_model
from ..robot.joint_model import JOINT_MODEL_SCHEMA, ServoJointModel
from ..robot.kinematics import IKError, PsmKinematics, rotation_log
from ..robot.mock_psm import GOAL_REACHED, MockPsm
from ..robot.operating_state import ERROR, OPERATING_STATE, STATUS, WARNING
from ..robot.urdf_kdl import pose_matrix
from . import lockstep
from .arm_client import pose_to_matrix
from .crtk import OperatingState, StringStamped
from .stack_dump import dump_stacks_on_sigusr1


#: What ``~fault/inject`` accepts: name -> what it does.
FAULT_COMMANDS = {
    "stop_publishing": "the periodic topics go silent (measured_js, measured_cp, ...)",
    "stop_measured_cp": "measured_cp (and local/measured_cp) go silent, measured_js goes on",
    "fault": "the arm goes to FAULT with an error text",
    "nan": "one measured_js sample with NaN positions",
    "nan_persist": "every measured_js sample has NaN positions",
    "wrong_names": "measured_js carries joint names that are not the PSM's",
    "short": "measured_js carries 5 positions",
    "time_backwards": "measured_js stamps run backwards",
    "repeat_stamps": "every measured_js sample is sent twice, the repeat restamped 0.4 us earlier or later",
    "noise": "'noise <std>': add Gaussian noise of <std> (rad or m) to measured_js",
    "resume": "clear every injected fault except FAULT",
}


def matrix_to_pose(m, pose):
    """Fill a geometry_msgs/Pose from a 4x4 matrix.

    Shepperd's method: the largest of w, x, y, z comes from the diagonal and the others from
    sums and differences of the off-diagonal terms, so the result stays exact near 180 deg
    rotations (the PSM's home orientation is one), where taking each sign from a difference
    that is only rounding noise gives a wrong rotation.
    """
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in m[:3, 3])
    r = np.asarray(m, dtype=float)[:3, :3]
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    k = int(np.argmax([trace, r[0, 0], r[1, 1], r[2, 2]]))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0:  # one of the two equivalent quaternions, w >= 0
        w, x, y, z = -w, -x, -y, -z
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(x), float(y), float(z), float(w))
    return pose


class MockPsmNode(object):
    def __init__(self):
        self.arm = rospy.get_param("~arm", "PSM1").strip("/")
        self.rate = float(rospy.get_param("~rate", psm_model.PUBLISH_RATE_HZ))
        if not 1.0 <= self.rate <= 5000.0:
            raise ValueError("~rate must be within 1..5000 Hz, got %r" % self.rate)
        # The topics a client seldom needs (jaw, setpoint_cp, local/*, measured_cv) go out every
        # ``aux_every``-th tick: at ~aux_rate (default ~rate). A 1 kHz load test keeps measured_js,
        # setpoint_js and measured_cp at the full rate without the mock starving on the rest.
        aux_rate = float(rospy.get_param("~aux_rate", self.rate))
        if not 1.0 <= aux_rate <= self.rate:
            raise ValueError("~aux_rate must be within 1..~rate Hz, got %r" % aux_rate)
        self.aux_every = max(int(round(self.rate / aux_rate)), 1)
        self._tick_count = 0
        config_path = rospy.get_param("~config", paths.config_file("mock_psm.yaml"))
        section = cfg.load_config(config_path, {"joint_model": JOINT_MODEL_SCHEMA})["joint_model"]
        section = dict(section, dt=1.0 / self.rate)  # one model tick per published sample
        names = str(rospy.get_param("~joint_names", "2.2"))
        if names not in ("2.2", "2.3"):
            raise ValueError("~joint_names must be 2.2 or 2.3, got %r" % names)
        self.joint_names = list(psm_model.JOINT_NAMES if names == "2.2" else psm_model.JOINT_NAMES_23)
        instrument = rospy.get_param("~instrument", psm_model.DEFAULT_INSTRUMENT)
        try:
            self.instrument = psm_model.check_instrument(instrument)
        except ValueError as exc:
            raise ValueError("~instrument: %s" % exc)
        self.kinematics = PsmKinematics(instrument=self.instrument)
        self.base = pose_matrix(np.asarray(rospy.get_param("~base_xyz", [0.0, 0.0, 0.0]), float),
                                np.asarray(rospy.get_param("~base_rpy", [0.0, 0.0, 0.0]), float))
        self.duplicate = bool(rospy.get_param("~duplicate_state_messages", True))
        self.busy_toggle = bool(rospy.get_param("~homing_busy_toggle", True))
        fault = rospy.get_param("~fault", {})
        self.stop_publishing_at = float(fault.get("stop_publishing_at", -1.0))
        self.fault_at = float(fault.get("fault_at", -1.0))
        self.noise_std = float(fault.get("joint_noise_std", 0.0))
        self.nan_at = float(fault.get("nan_at", -1.0))
        self._repeats = 0
        self.rng = np.random.default_rng(int(rospy.get_param("~seed", 0)))
        self.catch_up = bool(rospy.get_param("~catch_up", rospy.get_param("/use_sim_time", False)))
        self._pending_servo = []   # (stamp, q) of servo_jp not yet due (catch_up only)
        self._model_time = -1.0

        self.lock = threading.Lock()
        self.mock = MockPsm(self.arm, ServoJointModel.from_config(section),
                            rospy.get_param("~initial_jp", [0.0] * 6), 0.0)
        ns = "/%s/" % self.arm
        self.pub = {
            "measured_js": rospy.Publisher(ns + "measured_js", JointState, queue_size=10),
            "setpoint_js": rospy.Publisher(ns + "setpoint_js", JointState, queue_size=10),
            "jaw/measured_js": rospy.Publisher(ns + "jaw/measured_js", JointState, queue_size=10),
            "jaw/setpoint_js": rospy.Publisher(ns + "jaw/setpoint_js", JointState, queue_size=10),
            "measured_cp": rospy.Publisher(ns + "measured_cp", PoseStamped, queue_size=10),
            "setpoint_cp": rospy.Publisher(ns + "setpoint_cp", PoseStamped, queue_size=10),
            "local/measured_cp": rospy.Publisher(ns + "local/measured_cp", PoseStamped, queue_size=10),
            "local/setpoint_cp": rospy.Publisher(ns + "local/setpoint_cp", PoseStamped, queue_size=10),
            "measured_cv": rospy.Publisher(ns + "measured_cv", TwistStamped, queue_size=10),
            OPERATING_STATE: rospy.Publisher(ns + "operating_state", OperatingState, queue_size=20, latch=True),
            ERROR: rospy.Publisher(ns + "error", String, queue_size=20, latch=True),
            WARNING: rospy.Publisher(ns + "warning", String, queue_size=20, latch=True),
            STATUS: rospy.Publisher(ns + "status", String, queue_size=20, latch=True),
            GOAL_REACHED: rospy.Publisher(ns + "goal_reached", Bool, queue_size=10, latch=True),
        }
        # Time 0 of the mock (and of the ~fault/* times) is the stamp of the start-up
        # operating_state (DISABLED, latched), so a client can tell when the node started.
        self.start = rospy.get_rostime()
        self._loop_time = self.start  # the ROS time of the loop's current step (see _ros_now)
        self._publish_events(self.mock.startup_events)
        self.prev_pose = None
        self.subs = [
            rospy.Subscriber(ns + "state_command", StringStamped, self._on_command, queue_size=20),
            rospy.Subscriber(ns + "servo_jp", JointState, self._on_joints("servo_jp"), queue_size=20),
            rospy.Subscriber(ns + "move_jp", JointState, self._on_joints("move_jp"), queue_size=20),
            rospy.Subscriber(ns + "servo_cp", PoseStamped, self._on_pose("servo_cp"), queue_size=20),
            rospy.Subscriber(ns + "move_cp", PoseStamped, self._on_pose("move_cp"), queue_size=20),
            rospy.Subscriber(ns + "jaw/servo_jp", JointState, self._on_jaw, queue_size=20),
            rospy.Subscriber(ns + "jaw/move_jp", JointState, self._on_jaw, queue_size=20),
            rospy.Subscriber(ns + "hold", Empty, self._on_hold, queue_size=5),
            rospy.Subscriber(ns + "free", Empty, self._on_free, queue_size=5),
        ]
        self.servo_count = 0
        self.injected = set()        # faults from ~fault/inject (and ~fault/repeat_stamps) that are on
        if bool(fault.get("repeat_stamps", False)):
            self.injected.add("repeat_stamps")
        self._backwards_stamp = None
        self.pub_onset = rospy.Publisher("~fault/onset", String, queue_size=5, latch=True)
        self.subs.append(rospy.Subscriber("~fault/inject", String, self._on_inject, queue_size=10))

    def _on_inject(self, msg):
        words = msg.data.strip().split()
        kind = words[0] if words else ""
        if kind not in FAULT_COMMANDS:
            rospy.logwarn("mock_psm: ~fault/inject: unknown fault %r; known: %s" % (msg.data, ", ".join(FAULT_COMMANDS)))
            return
        with self.lock:
            now = self._now()
            if kind == "resume":
                self.injected.clear()
                self.noise_std = 0.0
                self._backwards_stamp = None
            elif kind == "fault":
                self._publish_events(self.mock.inject_fault("fault injected on ~fault/inject", now))
            elif kind == "nan":
                self.nan_at = now
            elif kind == "noise":
                try:
                    self.noise_std = float(words[1])
                except (IndexError, ValueError):
                    rospy.logwarn("mock_psm: ~fault/inject: 'noise' needs a standard deviation, e.g. 'noise 0.001'")
                    return
            else:
                self.injected.add(kind)
            onset = self._ros_now().to_sec()
        rospy.logwarn("mock_psm: fault injection: %s (%s)" % (msg.data.strip(), FAULT_COMMANDS[kind]))
        self.pub_onset.publish(String(json.dumps({"kind": msg.data.strip(), "t": onset})))

    # -- helpers ------------------------------------------------------------------------------
    def _ros_now(self):
        """ROS time. In lockstep, the time of the loop's last step: a subscriber callback's thread
        may not yet have the /clock message of the tick its message came in (they come over
        different connections), and a command then takes effect at the model's last tick, the same
        however fast the machine is."""
        return self._loop_time if lockstep.active() else rospy.get_rostime()

    def _now(self):
        return (self._ros_now() - self.start).to_sec()

    def _publish_operating_state(self, state, is_homed, is_busy):
        msg = OperatingState()
        msg.header.stamp = self._ros_now()
        msg.state, msg.is_homed, msg.is_busy = state, is_homed, is_busy
        for _ in range(2 if self.duplicate else 1):
            self.pub[OPERATING_STATE].publish(msg)

    def _publish_events(self, events):
        for kind, payload, _ in events:
            if kind == OPERATING_STATE:
                self._publish_operating_state(payload.state, payload.is_homed, payload.is_busy)
            elif kind == GOAL_REACHED:
                self.pub[GOAL_REACHED].publish(Bool(bool(payload)))
            else:
                if kind == WARNING:
                    rospy.logwarn(payload)
                elif kind == ERROR:
                    rospy.logerr(payload)
                self.pub[kind].publish(String(payload))

    def _joint_positions(self, msg):
        """Positions in the dVRK order, or None when the message's names or length are wrong."""
        if len(msg.position) != psm_model.N_JOINTS:
            return None
        if msg.name:
            try:
                order = psm_model.joint_order(msg.name)
            except ValueError:
                return None
            return np.asarray(msg.position, dtype=float)[order]
        return np.asarray(msg.position, dtype=float)

    # -- callbacks ----------------------------------------------------------------------------
    def _on_command(self, msg):
        with self.lock:
            now = self._now()
            was_homing = self.mock.sm.is_homing
            events = self.mock.command(msg.string, now)
            homing_started = self.mock.sm.is_homing and not was_homing
            self._publish_events(events)
            if homing_started and self.busy_toggle:
                # The real console toggles is_busy true/false/true as homing starts: a client
                # that waits for the first busy -> idle transition returns too early.
                self._publish_operating_state(self.mock.sm.state, True, False)
                self._publish_operating_state(self.mock.sm.state, True, True)

    def _on_joints(self, kind):
        def callback(msg):
            q = self._joint_positions(msg)
            if q is None:
                return  # the dVRK ignores a servo_jp with the wrong number of joints
            with self.lock:
                now = self._now()
                if kind == "servo_jp":
                    self.servo_count += 1
                    stamp = (msg.header.stamp - self.start).to_sec() if not msg.header.stamp.is_zero() else None
                    if self.catch_up and stamp is not None and stamp > self._model_time:
                        # Applied at the model tick of its stamp (see spin), not all at once
                        # after a stall of this process.
                        self._pending_servo.append((stamp, q))
                        return
                    events = self.mock.servo_jp(q, now)
                else:
                    events = self.mock.move_jp(q, now)
                self._publish_events(events)
        return callback

    def _on_pose(self, kind):
        def callback(msg):
            target_local = np.linalg.solve(self.base, pose_to_matrix(msg.pose))
            with self.lock:
                seed = self.mock.setpoint
            try:
                q = self.kinematics.ik_jaw(target_local, seed)
            except IKError as exc:
                with self.lock:
                    self._publish_events([(WARNING, "%s: %s, inverse kinematics failed (%s)" % (self.arm, kind, exc),
                                           self._now())])
                return
            with self.lock:
                now = self._now()
                events = self.mock.servo_jp(q, now) if kind == "servo_cp" else self.mock.move_jp(q, now)
                self._publish_events(events)
        return callback

    def _on_jaw(self, msg):
        with self.lock:
            self._publish_events(self.mock.jaw_servo(msg.position, self._now()))

    def _on_hold(self, _msg):
        with self.lock:
            self._publish_events(self.mock.hold(self._now()))

    def _on_free(self, _msg):
        with self.lock:
            self._publish_events([(WARNING, '%s: command "free" is not supported for this arm' % self.arm,
                                   self._now())])

    # -- the loop -----------------------------------------------------------------------------
    def _publish_state(self, now):
        stamp = self._ros_now()
        self._tick_count += 1
        aux = self._tick_count % self.aux_every == 0
        q, v, sp = self.mock.position, self.mock.velocity, self.mock.setpoint
        measured = q.copy()
        if self.noise_std > 0:
            measured = measured + self.rng.normal(0.0, self.noise_std, 6)
        if self.nan_at >= 0 and now >= self.nan_at:
            measured[:] = np.nan
            self.nan_at = -1.0
            rospy.logwarn("mock_psm: fault injection: one NaN measured_js sample")
        if "nan_persist" in self.injected:
            measured[:] = np.nan
        # A message nobody listens to is never sent: it is not built either (a topic's subscriber
        # gets the messages from the tick it connects on, as from the real console).
        listened = self._listened
        for topic, pos, vel in (("measured_js", measured, v), ("setpoint_js", sp, None)):
            if topic == "setpoint_js" and not listened(topic):
                continue
            msg = JointState()
            msg.header.stamp = stamp
            msg.name = self.joint_names
            msg.position = pos.tolist()
            if vel is not None:
                msg.velocity = vel.tolist()
                msg.effort = [0.0] * 6
            if topic == "measured_js":
                self._corrupt_measured_js(msg)
            self.pub[topic].publish(msg)
            if topic == "measured_js" and "repeat_stamps" in self.injected:
                # The bridge's second send of the same state: a stamp equal up to rounding.
                self._repeats += 1
                again = JointState(name=msg.name, position=msg.position, velocity=msg.velocity, effort=msg.effort)
                again.header.frame_id = msg.header.frame_id
                again.header.stamp = msg.header.stamp + rospy.Duration(0, 400 if self._repeats % 2 else -400)
                self.pub[topic].publish(again)
        for topic in ("jaw/measured_js", "jaw/setpoint_js") if aux else ():
            if not listened(topic):
                continue
            msg = JointState()
            msg.header.stamp = stamp
            msg.name = [psm_model.JAW_JOINT_NAME]
            msg.position = [self.mock.jaw]
            self.pub[topic].publish(msg)
        # As on the dVRK, measured_cp is the FK of the measured joints (noise included); the
        # injected NaN sample is measured_js only, its Cartesian pose comes from the true joints.
        local_true = self.kinematics.fk_jaw(q)
        noisy = self.noise_std > 0 and np.all(np.isfinite(measured))
        local_measured = self.kinematics.fk_jaw(measured) if noisy else local_true
        cartesian = [("measured_cp", local_measured)]
        if aux and (listened("setpoint_cp") or listened("local/setpoint_cp")):
            cartesian.append(("setpoint_cp", self.kinematics.fk_jaw(sp)))
        for topic, local in cartesian:
            if topic == "measured_cp" and "stop_measured_cp" in self.injected:
                continue
            frames = [("", self.base @ local, "%s_base" % self.arm)]
            if aux:
                frames.append(("local/", local, "%s_RCM" % self.arm))
            for prefix, m, frame in frames:
                if not listened(prefix + topic):
                    continue
                msg = PoseStamped()
                msg.header.stamp = stamp
                msg.header.frame_id = frame
                matrix_to_pose(m, msg.pose)
                self.pub[prefix + topic].publish(msg)
        pose = self.base @ local_true  # measured_cv from the joint model's motion, not differenced noise
        if not aux:
            return
        twist = TwistStamped()
        twist.header.stamp = stamp
        twist.header.frame_id = "%s_base" % self.arm
        if self.prev_pose is not None:
            dt = self.aux_every / self.rate
            lin = (pose[:3, 3] - self.prev_pose[:3, 3]) / dt
            ang = self.prev_pose[:3, :3] @ rotation_log(self.prev_pose[:3, :3].T @ pose[:3, :3]) / dt
            twist.twist.linear.x, twist.twist.linear.y, twist.twist.linear.z = lin.tolist()
            twist.twist.angular.x, twist.twist.angular.y, twist.twist.angular.z = ang.tolist()
        self.prev_pose = pose
        self.pub["measured_cv"].publish(twist)

    def _listened(self, topic):
        return self.pub[topic].get_num_connections() > 0

    def _corrupt_measured_js(self, msg):
        """The injected measured_js faults (names, length, stamps)."""
        if "wrong_names" in self.injected:
            msg.name = ["joint_%d" % i for i in range(len(msg.name))]
        if "short" in self.injected:
            msg.name, msg.position = msg.name[:5], msg.position[:5]
            msg.velocity, msg.effort = msg.velocity[:5], msg.effort[:5]
        if "time_backwards" in self.injected:
            if self._backwards_stamp is None:
                self._backwards_stamp = msg.header.stamp
            self._backwards_stamp = self._backwards_stamp - rospy.Duration(1.0 / self.rate)
            msg.header.stamp = self._backwards_stamp

    def spin(self):
        rate = rospy.Rate(self.rate)
        # In lockstep the loop wakes on a grid of absolute simulated time (every 1/rate), so its
        # phase to the probe's and the node's loops is the same however the bench started.
        period_ns = int(round(1e9 / self.rate))
        rospy.loginfo("mock_psm: %s ready at %g Hz with %s (state DISABLED, like a dVRK console at start)%s",
                      self.arm, self.rate, self.instrument, " (catching up missed ticks)" if self.catch_up else "")
        model_time = None
        while not rospy.is_shutdown():
            with self.lock:
                self._loop_time = rospy.get_rostime()
                now = self._now()
                if self.fault_at >= 0 and now >= self.fault_at:
                    self.fault_at = -1.0
                    self._publish_events(self.mock.inject_fault("fault injected by ~fault/fault_at", now))
                ticks = 1
                if self.catch_up:
                    # One joint-model tick per 1/rate of ROS time, even when this loop woke late
                    # (simulated time faster than the machine keeps up with): the arm then moves
                    # at its simulated speed and only the publishing is coarser.
                    period = 1.0 / self.rate
                    if model_time is None or now - model_time > 100 * period or now < model_time:
                        model_time = now - period  # start, too far behind, or the clock went back
                    ticks = int((now - model_time) / period + 1e-6)
                    model_time += ticks * period
                for k in range(ticks):
                    t_tick = now - (ticks - 1 - k) / self.rate
                    while self._pending_servo and self._pending_servo[0][0] <= t_tick + 1e-9:
                        _, q = self._pending_servo.pop(0)
                        self._publish_events(self.mock.servo_jp(q, t_tick))
                    self._publish_events(self.mock.tick(t_tick))
                if self.catch_up:
                    self._model_time = model_time
                stopped = (self.stop_publishing_at >= 0 and now >= self.stop_publishing_at) \
                    or "stop_publishing" in self.injected
                if self.mock.publishing and not stopped and ticks > 0:  # woke early: nothing new
                    self._publish_state(now)
            try:
                if lockstep.active():
                    lockstep.sleep_until_ns(lockstep.grid_after(rospy.get_rostime().to_nsec(), period_ns))
                else:
                    rate.sleep()
            except rospy.ROSInterruptException:
                break


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node("mock_psm")
    lockstep.join(lockstep.PHYSICS)  # before any topic: in lockstep its steps come first in a tick
    try:
        node = MockPsmNode()
    except (ValueError, cfg.ConfigError) as exc:
        rospy.logfatal("mock_psm: %s" % exc)
        raise SystemExit(2)
    node.spin()
