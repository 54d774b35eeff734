"""The localisation node: ``rosrun dvrk_radioguide hybrid_localize.py`` (docs/localize_node.md).

It runs the very controller the batched evaluation measures (``modes.make_controller(mode, 1,
...)``) on a dVRK PSM (or the mock) over CRTK: each decision is made from an ``Observation``
built by ``ObservationBuilder`` from ``measured_js`` and the latest probe reading, and its
setpoint is streamed on ``servo_jp`` at ``~servo_rate``, linearly interpolated from the previous
one, so the arm never sees a jump. Decisions are paced by the probe: each one waits for a
reading stamped after its setpoints went out (the pose it describes is the pose just
commanded, as in the simulator), and the stream is timed to end just before that reading.

Flow: connections (with a timeout and the names of what is missing), the arm's state, enable and
home (asked), the start pose by ``move_jp`` (asked), optional touch registration of the target,
the start (asked), Phase I / Phase II until the controller's stop rule or the step limit, hold,
summary, retract along the probe axis (asked). Every run leaves a record folder under
``~record_dir`` (rosbag, summary.json, steps.csv, report.png), aborted runs too.

Fail-closed (docs/localize_node.md, "Faults and aborts"): before every command (each servo_jp
setpoint, each move_jp, and while a move runs) a watchdog checks that the arm is ENABLED and
homed, that no new error text (or "not ready" warning) came, and that measured_js and
measured_cp are fresh and valid; the numpy ``SafetyEnvelope`` is the last gate of every
decision (clip or refuse) and of every setpoint (ArmClient's guard). Any doubt: no more
commands, the arm holds, the abort's reason and kind go to ``~status`` and summary.json.
``~dry_run`` computes and publishes everything but never commands the arm.

Exit codes: 0 localised; 1 not localised (step limit, controller done without declaring);
2 bad parameters or set-up (nothing moved); 3 aborted by the operator (no, Ctrl+C, Ctrl+D,
shutdown); 4 aborted by the robot, a sensor or the safety envelope.
"""
import json
import math
import os
import sys
import threading
import time

import numpy as np
import rospy
import torch
from geometry_msgs.msg import Point, PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64, String
from visualization_msgs.msg import Marker, MarkerArray

from .. import config as cfg_mod
from .. import paths
from ..control import protocol
from ..robot import psm_model
from ..control.controller import PHASE_DONE, PHASE_NAMES, PHASE_POLICY, PHASE_SCAN
from ..probe.counting_noise import NoiseModel
from ..probe.cps_filter import BatchedCpsKalman
from ..robot.kinematics import IKError, PsmKinematics
from ..run.params import ParamError, read_params
from ..run.geometry import estimate_geometry, retract_pose
from ..run.markers import cone_half_angle, cone_segments, heat_colour
from ..run.outcomes import LocalizeError
from ..run.servo_stream import check_servo_jump, next_reading_time, servo_schedule, servo_setpoints, ticks_per_decision
from ..run.watchdog import REJECT_KINDS, watchdog
from ..control.observation import ObservationBuilder
from ..run.operator_console import OperatorAbort, Prompter, format_arm_state, format_step_line, format_summary
from ..probe.probe_model import ProbeParams
from ..run.run_record import StepLog, file_sha256, make_summary, new_record_dir, period_stats, write_summary
from .arm_client import ArmClient, CommandRefused, CommandsDisabled, StaleData
from .crtk import OperatingState
from dvrk_radioguide.msg import ProbeReading


EXIT_LOCALIZED, EXIT_NOT_LOCALIZED, EXIT_BAD_PARAMS, EXIT_OPERATOR, EXIT_ROBOT = 0, 1, 2, 3, 4

#: Latched error/warning texts from before this run arrive within this long after the
#: subscriptions connect; only texts after it count as new.
TEXT_SETTLE_S = 0.3
#: A FAULT's error text may arrive a few ms before its operating_state: wait this long for it.
FAULT_STATE_GRACE_S = 0.05


def _ros_now():
    try:
        return rospy.get_rostime().to_sec()
    except Exception:  # noqa: BLE001 - before init or after shutdown
        return time.time()


class RunAborted(Exception):
    """The run cannot go on; ``code`` is the exit code, ``kind`` a ``run_record.ABORT_KINDS`` code,
    ``t`` the ROS time at which the abort was decided."""

    def __init__(self, reason, code=EXIT_ROBOT, kind="internal"):
        super(RunAborted, self).__init__(reason)
        self.reason = reason
        self.code = code
        self.kind = kind
        self.t = _ros_now()


class StartupError(Exception):
    """Bad input at start-up: one message naming the problem and its fix; exit 2."""


class BagWriter(object):
    """A rosbag written from several threads (subscriber callbacks and the control loop)."""

    def __init__(self, path):
        import rosbag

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


def _default_mode():
    """hybrid when it is registered and its policy file is there; else scan, with a warning."""
    from ..control.modes import MODES, controller_config

    if "hybrid" in MODES:
        try:
            path = controller_config(None)["hybrid"]["policy_path"]
            path = paths.resolve(path)
        except (KeyError, ValueError):
            path = None
        if path and os.path.isfile(path):
            return "hybrid"
        rospy.logwarn("hybrid_localize: no ~mode given and the hybrid policy %s is not there: running scan mode"
                      % path)
    return "scan"


def _existing(path, what, fix):
    if not os.path.isfile(path):
        raise StartupError("%s %s does not exist. Fix: %s" % (what, path, fix))
    return path


class LocalizeNode(object):
    """One run of the localisation on one arm; ``run()`` returns the exit code.

    ``params``: the checked private parameters (``localize_params.read_params``). Bad files raise
    ``StartupError`` (or a ``ValueError`` naming the problem) before anything is commanded.
    """

    def __init__(self, params):
        from ..control.modes import MODES, controller_config, make_controller
        from ..control.safety import SafetyEnvelope, load_safety_config

        torch.set_num_threads(1)  # 2 threads were 5x slower on a shared 2-core machine
        self.wall_start = time.time()
        self.started_at = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.params = p = params
        self.arm_name = p["arm"]
        self.frame = "%s_base" % self.arm_name
        self.mode = p["mode"] or _default_mode()
        if self.mode not in MODES:
            raise StartupError("parameter ~mode: %r is not available. Fix: one of %s"
                               % (self.mode, ", ".join(sorted(MODES))))
        self.rate, self.servo_rate = p["rate"], p["servo_rate"]
        self.ticks = ticks_per_decision(self.rate, self.servo_rate)
        self.auto_confirm, self.dry_run = p["auto_confirm"], p["dry_run"]
        self.register_target, self.register_param = p["register_target"], p["register_param"]
        self.record_base = paths.record_base(p["record_dir"])
        self.connect_timeout, self.move_timeout = p["connect_timeout"], p["move_timeout"]
        self.use_sim_time = bool(rospy.get_param("/use_sim_time", False))
        self.reading_timeout = p["reading_timeout"]
        self.max_js_age, self.max_cp_age = p["max_js_age"], p["max_cp_age"]
        self.max_rejected_js = p["max_rejected_js"]
        self.retract_m = p["retract_mm"] / 1000.0
        self.print_every = p["print_every"]
        self.reading_topic = p["reading_topic"]
        self.stream_margin = p["stream_margin"]
        self.stream_min_spacing = p["stream_min_spacing"]

        # Start pose and step caps (config/episodes.yaml, as the evaluation).
        ep_path = p["episodes_config"] or paths.config_file(protocol.CONFIG_NAME)
        setup = protocol.RunProtocol.from_config(ep_path)
        self.start_q = np.asarray(setup.start_q if p["start_joints"] is None else p["start_joints"],
                                  dtype=float).reshape(-1)
        if self.start_q.shape != (6,) or not psm_model.within_limits(self.start_q):
            raise StartupError("parameter ~start_joints: %s is outside the PSM's joint limits. Fix: 6 values within "
                               "%s .. %s" % (self.start_q.tolist(), psm_model.JOINT_LOWER.tolist(),
                                             psm_model.JOINT_UPPER.tolist()))
        self.max_phase1 = setup.max_phase1_steps
        self.max_phase2 = setup.max_phase2_steps
        self.max_steps = p["max_steps"] if p["max_steps"] > 0 else self.max_phase1 + self.max_phase2

        # The controller's belief about the probe: the evaluation's noise settings by name.
        noise_name = p["noise"] or NoiseModel.from_config().kind
        act, bg = p["activity_scale"], p["background_scale"]
        if noise_name in protocol.NOISE_NAMES:
            setting = setup.noise_setting(noise_name, act, bg, None)
            self.params_probe, self.noise = setting.params, setting.noise
        else:
            self.noise = NoiseModel("none")
            self.params_probe = ProbeParams.from_config()
            if act is not None or bg is not None:
                self.params_probe = self.params_probe.replace(
                    activity_scale=float(act if act is not None else self.params_probe.activity_scale),
                    background_scale=float(bg if bg is not None else self.params_probe.background_scale))

        # Controller config (+ the policy file of a policy mode).
        self.config_path = os.path.abspath(p["config"] or paths.config_file("controller.yaml"))
        _existing(self.config_path, "the controller config (~config)", "give an existing file in ~config or "
                  "leave it empty for config/controller.yaml")
        config = controller_config(self.config_path)
        self.policy_path = None
        section = config.get(self.mode, {})
        if "policy_path" in section:
            if p["policy"]:
                config[self.mode] = dict(section, policy_path=os.path.abspath(p["policy"]))
            path = config[self.mode]["policy_path"]
            self.policy_path = paths.resolve(path)
            _existing(self.policy_path, "the policy file of mode %s" % self.mode,
                      "give the policy in ~policy, train one (scripts/train_policy.py, docs/policy.md), or run "
                      "_mode:=scan")
        elif p["policy"]:
            raise StartupError("parameter ~policy given, but mode %r uses no policy. Fix: drop ~policy or choose "
                               "_mode:=hybrid or drl" % self.mode)
        self.config = config

        # The safety envelope: the same config for the controller's envelope and the node's last gate.
        self.safety_path = p["safety_config"] or paths.config_file("safety.yaml")
        _existing(self.safety_path, "the safety config (~safety_config)", "give an existing file or leave it "
                  "empty for config/safety.yaml")
        safety_section = load_safety_config(self.safety_path)

        # Kinematics: the URDF for KDL, the probe transform of config/kinematics.yaml for both.
        from ..robot import kinematics as kin_mod
        from ..robot.batched_kinematics import BatchedPsmKinematics

        kin_path = p["kinematics_config"] or paths.config_file(kin_mod.CONFIG_NAME)
        _existing(kin_path, "the kinematics config (~kinematics_config)", "give an existing file or leave it "
                  "empty for config/kinematics.yaml")
        probe = cfg_mod.load_config(kin_path, {"probe": kin_mod.PROBE_SCHEMA})["probe"]
        self.urdf_path = p["urdf"] or paths.package_file(*kin_mod.URDF_FILE)
        _existing(self.urdf_path, "the PSM URDF (~urdf)", "regenerate the shipped one with `rosrun dvrk_radioguide "
                  "generate_psm_urdf.py`, or give your URDF's path in ~urdf")
        try:
            self.kdl = PsmKinematics(self.urdf_path, probe["xyz"], probe["rpy"])
        except ValueError as exc:
            raise StartupError("the PSM URDF %s cannot be used: %s. Fix: regenerate it with `rosrun dvrk_radioguide "
                               "generate_psm_urdf.py`, or give a PSM URDF in ~urdf" % (self.urdf_path, exc))
        self.kin = BatchedPsmKinematics.from_kinematics(self.kdl, dtype=torch.float64, device="cpu")
        self.kalman = BatchedCpsKalman.from_config(1, noise=self.noise, like=torch.zeros(1, dtype=torch.float64))
        self.builder = ObservationBuilder(self.kin, self.kalman, dt=1.0 / self.rate)
        self.controller = make_controller(self.mode, 1, self.kin, self.params_probe, self.noise, config=config,
                                          device="cpu", safety=safety_section, control_period_s=1.0 / self.rate)
        self.envelope = SafetyEnvelope(self.kdl, safety_section, control_period_s=1.0 / self.rate)
        reason = self.envelope.check_setpoint(None, self.start_q)
        if reason is not None:
            raise StartupError("the start pose %s breaks the safety envelope (%s). Fix: a start pose inside the "
                               "joint limits less the margins of %s" % (np.round(self.start_q, 4).tolist(), reason,
                                                                        self.safety_path))
        self.cone = cone_half_angle(self.params_probe)

        # Record folder first: everything after this leaves a record.
        self.record_dir = new_record_dir(self.record_base, self.mode)
        self.bag = None
        if p["bag"]:
            self.bag = BagWriter(os.path.join(self.record_dir, "run.bag"))
        self.steps = StepLog()
        self._path_points, self._heat_points, self._heat_values = [], [], []
        self.registered = None
        self.phase1 = self.phase2 = self.moved = 0
        self.t_loc_start = self.t_loc_end = None
        self.final_tip = None
        self.decision_ms = []
        self.decision_times = []
        self.node_counts = {"node_checked": 0, "node_clipped": 0, "node_refused": 0, "setpoints_checked": 0,
                            "stream_retimed": 0}
        self.dry_setpoints = 0
        self._dry_prev = None
        self._moving = False       # a move_jp (or homing) may be running on the arm
        self._hold_sent = False
        self.text_mark = {"error": 0, "warning": 0}

        self._lock = threading.Condition()
        self._reading = None          # (msg, arrival ROS time, index)
        self._reading_count = 0
        self._readings_rejected = 0
        self._reading_stamps = []
        self._remote_answer = None
        ns = "/%s/" % self.arm_name
        record_js = None if self.bag is None else self._bag_callback(ns + "measured_js", 0.95 / p["bag_joint_rate"])
        self.arm = ArmClient(self.arm_name, on_command=self._record_command, cartesian=False, measured_cp=True,
                             commands=not self.dry_run, on_measured_js=record_js,
                             guard=lambda prev, q: self.envelope.check_setpoint(prev, q), setpoint_js=False)
        # Ctrl+C or a shutdown while a move_jp runs: hold, while the connections are still up
        # (rospy runs on_shutdown hooks before it closes the topics).
        rospy.on_shutdown(self._on_shutdown_hold)
        ns = "/%s/" % self.arm_name
        self._subs = [rospy.Subscriber(self.reading_topic, ProbeReading, self._on_reading, queue_size=20),
                      rospy.Subscriber("~confirm", String, self._on_confirm, queue_size=5)]
        if self.bag is not None:  # measured_js is recorded through the arm client's own subscription
            for topic, kind in ((ns + "operating_state", OperatingState), (ns + "error", String),
                                (ns + "warning", String)):
                self._subs.append(rospy.Subscriber(topic, kind, self._bag_callback(topic), queue_size=50))
        self.pub_status = rospy.Publisher("~status", String, queue_size=10, latch=True)
        self.pub_raw = rospy.Publisher("~cps_raw", Float64, queue_size=10)
        self.pub_filtered = rospy.Publisher("~cps_filtered", Float64, queue_size=10)
        self.pub_estimate = rospy.Publisher("~estimated_source", PointStamped, queue_size=10, latch=True)
        self.pub_markers = rospy.Publisher("~markers", MarkerArray, queue_size=2, latch=True)
        self.pub_dry = rospy.Publisher("~dry_run/servo_jp", JointState, queue_size=20) if self.dry_run else None
        self.prompter = Prompter(
            auto_confirm=self.auto_confirm, print_fn=self.say, is_shutdown=rospy.is_shutdown,
            remote=self._take_remote, sleep=time.sleep,
            waiting_note="no console on stdin (roslaunch gives none): publish 'yes' or 'no' on %s, run "
                         "the node with rosrun in a terminal, or stop with Ctrl+C" % rospy.resolve_name("~confirm"))
        self.status = {"mode": self.mode, "state": "starting", "phase": None, "step": 0, "of": 0,
                       "dry_run": self.dry_run}

    # -- callbacks ------------------------------------------------------------------------------
    def _on_reading(self, msg):
        if self.bag is not None:
            self.bag.write(self.reading_topic, msg)
        if not (math.isfinite(msg.cps) and msg.cps >= 0.0):  # never fed to the filter: the stream goes stale
            with self._lock:
                self._readings_rejected += 1
            return
        with self._lock:
            self._reading_count += 1
            self._reading = (msg, rospy.get_rostime(), self._reading_count)
            self._reading_stamps.append(msg.header.stamp.to_sec())
            del self._reading_stamps[:-20]
            self._lock.notify_all()

    def _on_confirm(self, msg):
        value = {"yes": True, "y": True, "no": False, "n": False}.get(msg.data.strip().lower())
        if value is not None:
            with self._lock:
                self._remote_answer = value

    def _take_remote(self):
        with self._lock:
            value, self._remote_answer = self._remote_answer, None
        return value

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
            self.bag.write(topic, msg)
        return callback

    def _record_command(self, topic, msg):
        if self.bag is not None:
            self.bag.write(topic, msg)

    # -- small helpers ----------------------------------------------------------------------------
    def say(self, text):
        print(text, flush=True)

    def _publish(self, pub, topic, msg):
        try:
            pub.publish(msg)
        except rospy.ROSException:  # after shutdown: the record still gets it
            pass
        if self.bag is not None:
            self.bag.write(topic, msg)

    def set_status(self, **fields):
        self.status.update(fields)
        self._publish(self.pub_status, rospy.resolve_name("~status"), String(json.dumps(self.status)))

    def _check_shutdown(self, where):
        if rospy.is_shutdown():
            raise RunAborted("shutdown (Ctrl+C) during %s" % where, EXIT_OPERATOR, "operator")

    def _watchdog(self, where, homed=True, data=True):
        """Raise RunAborted unless the arm may be commanded now (docs: "Faults and aborts").

        ENABLED, homed (``homed``), no new error text or "not ready" warning since the start, and
        (``data``) measured_js and measured_cp fresh and valid.
        """
        self._check_shutdown(where)
        h = self.arm.health()
        errors, warnings = self.arm.texts_since(self.text_mark)
        verdict = watchdog(_ros_now(), h["state"], h["js_received"], h["cp_received"], self.max_js_age,
                           self.max_cp_age, h["js_consecutive"], h["js_rejection"], self.max_rejected_js,
                           errors, warnings, require_homed=homed, require_cp=data)
        if verdict is None or (not data and verdict[0] in ("stale_js", "stale_cp", "bad_js", "time_backwards")):
            return
        kind, reason = verdict
        if kind == "arm_error" and errors:
            # A FAULT's error text can come just before its operating_state: name the state.
            deadline = time.time() + FAULT_STATE_GRACE_S
            while time.time() < deadline:
                state = self.arm.operating_state()
                if state is None or state[0] != "ENABLED":
                    kind = "arm_state"
                    reason = "the arm is %s, not ENABLED; error: %s" % (
                        format_arm_state(self.arm_name, state), errors[-1])
                    break
                time.sleep(0.005)
        raise RunAborted("%s (during %s)" % (reason, where), EXIT_ROBOT, kind)

    def confirm(self, question):
        try:
            answer = self.prompter.confirm(question)
        except OperatorAbort as exc:
            raise RunAborted(str(exc), EXIT_OPERATOR, "operator")
        self._check_shutdown("a prompt")
        if not answer:
            raise RunAborted("operator answered no: %s" % question, EXIT_OPERATOR, "operator")

    def _sleep_until(self, t):
        """Sleep until ROS time ``t`` (s); wall or simulated clock."""
        remaining = t - rospy.get_rostime().to_sec()
        if remaining > 0:
            try:
                rospy.sleep(remaining)
            except rospy.ROSInterruptException:
                raise RunAborted("shutdown (Ctrl+C) while streaming", EXIT_OPERATOR, "operator")

    def measured_q(self):
        try:
            q = self.arm.measured_jp(max_age=self.max_js_age)
        except StaleData as exc:
            h = self.arm.health()
            kind = "stale_js"
            if h["js_consecutive"] > 0 and h["js_rejection"] is not None:
                kind = REJECT_KINDS[h["js_rejection"][0]]
            raise RunAborted("no valid joint state: %s" % exc, EXIT_ROBOT, kind)
        return q

    def probe_period(self):
        with self._lock:
            stamps = list(self._reading_stamps)
        if len(stamps) >= 3:
            d = np.diff(stamps)
            d = d[d > 0]
            if d.size:
                return float(np.median(d))
        return 1.0 / self.rate

    def wait_reading(self, after, what):
        """The first reading stamped at or after ROS time ``after`` and newer than any used.

        No decision (hence no motion) without it; the arm's watchdog keeps running meanwhile.
        """
        deadline = rospy.get_rostime().to_sec() + self.reading_timeout + max(after - rospy.get_rostime().to_sec(), 0)
        wall_deadline = time.time() + max(10.0, 20.0 * self.reading_timeout)
        next_check = 0.0
        while True:
            with self._lock:
                r = self._reading
                if r is not None and r[2] > getattr(self, "_used_reading", 0) and r[0].header.stamp.to_sec() >= after:
                    self._used_reading = r[2]
                    return r[0]
                if rospy.is_shutdown():
                    raise RunAborted("shutdown (Ctrl+C) while waiting for a probe reading (%s)" % what,
                                     EXIT_OPERATOR, "operator")
                if rospy.get_rostime().to_sec() > deadline or time.time() > wall_deadline:
                    raise RunAborted("no probe reading on %s for %.2f s (%s): is the probe driver (or "
                                     "gamma_probe_sim.py) running and the arm publishing measured_cp?%s"
                                     % (self.reading_topic, self.reading_timeout, what,
                                        " (%d non-finite readings ignored)" % self._readings_rejected
                                        if self._readings_rejected else ""), EXIT_ROBOT, "stale_cps")
                self._lock.wait(0.005)
            if time.time() >= next_check:
                self._watchdog("the wait for a probe reading (%s)" % what)
                next_check = time.time() + 0.01

    def _send_setpoint(self, q):
        """One servo_jp setpoint through the last gate (ArmClient's envelope guard), or in a dry
        run the same check and ``~dry_run/servo_jp`` instead of the arm."""
        self.node_counts["setpoints_checked"] += 1
        if self.dry_run:
            reason = self.envelope.check_setpoint(self._dry_prev, q)
            if reason is not None:
                raise RunAborted("the safety envelope refused a (dry-run) setpoint: %s" % reason, EXIT_ROBOT,
                                 "envelope")
            msg = JointState()
            msg.header.stamp = rospy.get_rostime()
            msg.name = list(psm_model.JOINT_NAMES)
            msg.position = [float(v) for v in q]
            self._publish(self.pub_dry, rospy.resolve_name("~dry_run/servo_jp"), msg)
            self._dry_prev = np.asarray(q, dtype=float)
            self.dry_setpoints += 1
            return
        try:
            self.arm.servo_jp(q)
        except CommandRefused as exc:
            raise RunAborted("the safety envelope refused a servo_jp setpoint: %s" % exc.reason, EXIT_ROBOT,
                             "envelope")

    def _move(self, q_goal, what):
        """move_jp to ``q_goal`` and wait for it with the watchdog running; RunAborted on any doubt."""
        reason = self.envelope.check_setpoint(None, q_goal)
        if reason is not None:
            raise RunAborted("the safety envelope refused the move_jp of %s: %s" % (what, reason), EXIT_ROBOT,
                             "envelope")
        self._watchdog(what)
        self._moving = True
        handle = self.arm.move_jp(q_goal)
        deadline = time.time() + self.move_timeout
        while not handle.wait(timeout=0.02):
            self._watchdog(what)
            if time.time() > deadline:
                raise RunAborted("move_jp of %s did not finish within %.0f s (%s)" % (
                    what, self.move_timeout, format_arm_state(self.arm_name, self.arm.operating_state())),
                    EXIT_ROBOT, "move_failed")
        self._moving = False
        self._watchdog(what)

    # -- the phases of a run ----------------------------------------------------------------------
    def check_connections(self):
        self.set_status(state="connecting")
        self.say("[localize] %s mode %s, decisions at %g Hz, servo_jp at %g Hz (%d setpoints per decision), %s time%s"
                 % (self.arm_name, self.mode, self.rate, self.servo_rate, self.ticks,
                    "simulated" if self.use_sim_time else "wall",
                    "; DRY RUN: nothing is commanded to the arm" if self.dry_run else ""))
        missing = self.arm.wait_for_connections(timeout=self.connect_timeout)
        deadline = time.time() + self.connect_timeout
        probe_ok = False
        while not probe_ok and time.time() < deadline and not rospy.is_shutdown():
            try:
                probe_ok = any(t == self.reading_topic for t, _ in rospy.get_published_topics())
            except Exception:  # the master is busy or gone: retry until the deadline
                probe_ok = False
            if not probe_ok:
                time.sleep(0.1)
        self._check_shutdown("the connection check")
        if missing:
            raise RunAborted("%s does not answer after %.0f s (missing: %s). Fix: is the dVRK console (or "
                             "mock_psm.py) running, and is ~arm right (PSM1/PSM2/PSM3; now %s)?"
                             % (self.arm_name, self.connect_timeout, "; ".join(missing), self.arm_name),
                             EXIT_BAD_PARAMS, "no_arm")
        if not probe_ok:
            raise RunAborted("%s (dvrk_radioguide/ProbeReading) has no publisher after %.0f s. Fix: start the probe "
                             "driver or gamma_probe_sim.py, or set ~reading_topic"
                             % (self.reading_topic, self.connect_timeout), EXIT_BAD_PARAMS, "no_probe")
        # Latched error/warning texts from before this run (an old FAULT...) are not news: let
        # them arrive, then count only what comes after.
        deadline = time.time() + min(self.connect_timeout, 2.0)
        while not self.arm.text_subscribers_connected() and time.time() < deadline and not rospy.is_shutdown():
            time.sleep(0.02)
        if not self.arm.text_subscribers_connected():
            rospy.logwarn("hybrid_localize: /%s/error or /%s/warning has no publisher: their texts are not watched"
                          % (self.arm_name, self.arm_name))
        time.sleep(TEXT_SETTLE_S)
        self.text_mark = self.arm.text_mark()
        self.say("[localize] connected: %s; probe readings on %s" % (
            format_arm_state(self.arm_name, self.arm.operating_state()), self.reading_topic))

    def enable_and_home(self):
        state = self.arm.operating_state()
        if state[0] == "FAULT":
            raise RunAborted("%s is in FAULT (%s): recover on the console (disable, enable, home), then rerun"
                             % (self.arm_name, self.arm.errors[-1] if self.arm.errors else "no error text"),
                             EXIT_ROBOT, "arm_state")
        if self.dry_run:
            if state[0] != "ENABLED" or not state[1]:
                raise RunAborted("dry run: %s. Fix: enable and home the arm on the dVRK console first (a dry run "
                                 "never commands it), then rerun" % format_arm_state(self.arm_name, state),
                                 EXIT_BAD_PARAMS, "dry_run_not_ready")
        if state[0] != "ENABLED":
            self.set_status(state="confirm_enable")
            self.confirm("Enable %s? Its motors power on where it stands (it does not move)." % self.arm_name)
            if not self.arm.enable(timeout=10.0):
                self._check_shutdown("the enable")
                raise RunAborted("%s did not become ENABLED: %s" % (
                    self.arm_name, format_arm_state(self.arm_name, self.arm.operating_state())),
                    EXIT_ROBOT, "arm_state")
        self._watchdog("the enable", homed=False, data=False)
        if not self.arm.is_homed():
            self.set_status(state="confirm_home")
            self.confirm("Home %s? THE ARM MOVES to the home pose %s (insertion %.0f mm)."
                         % (self.arm_name, psm_model.HOME_JP.tolist(), 1e3 * psm_model.HOME_JP[2]))
            self._watchdog("the homing", homed=False, data=False)
            self.set_status(state="homing")
            self._moving = True
            if not self.arm.home(timeout=self.move_timeout):
                self._check_shutdown("the homing")
                self._watchdog("the homing", homed=False, data=False)
                raise RunAborted("%s did not finish homing: %s" % (
                    self.arm_name, format_arm_state(self.arm_name, self.arm.operating_state())),
                    EXIT_ROBOT, "move_failed")
            self._moving = False
        missing = self.arm.wait_for_connections(timeout=self.connect_timeout, topics=("measured_js", "measured_cp"))
        if missing:
            raise RunAborted("%s is ENABLED but publishes no valid %s" % (self.arm_name, " or ".join(missing)),
                             EXIT_ROBOT, "stale_cp" if missing == ["/%s/measured_cp" % self.arm_name] else "stale_js")
        self._watchdog("the start-up checks")
        self.say("[localize] %s" % format_arm_state(self.arm_name, self.arm.operating_state()))

    def tip_now(self):
        tip, axis = self.kdl.probe_tip_axis(self.measured_q())
        return tip, axis

    def register(self):
        self.set_status(state="confirm_register")
        self.confirm("Touch registration: put the probe tip on the target now (move the arm with its clutch "
                     "button), then answer y; nothing moves. The tip position is then recorded.")
        tip, _ = self.tip_now()
        self.registered = tip
        rospy.set_param(self.register_param, [float(v) for v in tip])
        self.say("[localize] target registered at %s m (PSM base frame), set %s" % (
            np.round(tip, 4).tolist(), self.register_param))

    def move_to_start(self):
        if self.dry_run:
            self.say("[localize] dry run: no move to the start pose; the controller starts where the arm stands")
            return
        q = self.measured_q()
        tip, _ = self.kdl.probe_tip_axis(q)
        start_tip, _ = self.kdl.probe_tip_axis(self.start_q)
        self.set_status(state="confirm_start_pose")
        self.confirm("Move %s to the start pose %s with move_jp? THE ARM MOVES: the probe tip goes from %s to %s "
                     "(%.0f mm)." % (self.arm_name, np.round(self.start_q, 3).tolist(),
                                     np.round(1e3 * tip, 1).tolist(), np.round(1e3 * start_tip, 1).tolist(),
                                     1e3 * np.linalg.norm(start_tip - tip)))
        self.set_status(state="moving_to_start")
        self._move(self.start_q, "the move to the start pose")
        error = np.abs(self.measured_q() - self.start_q)
        tolerance = np.where(np.array(psm_model.JOINT_TYPES) == psm_model.REVOLUTE,
                             psm_model.MOVE_JP_GOAL_TOLERANCE, 0.002)
        if np.any(error > tolerance):
            raise RunAborted("the arm stopped %s away from the start pose" % np.round(error, 4).tolist(),
                             EXIT_ROBOT, "move_failed")

    def localize(self):
        self.set_status(state="confirm_run")
        if self.dry_run:
            self.confirm("Start the DRY RUN (mode %s)? NOTHING MOVES: up to %d steps (%.0f s) are computed and their "
                         "setpoints published on %s only." % (self.mode, self.max_steps, self.max_steps / self.rate,
                                                              rospy.resolve_name("~dry_run/servo_jp")))
        else:
            self.confirm("Start the localisation (mode %s)? THE ARM MOVES ON ITS OWN for up to %d steps (%.0f s); "
                         "Ctrl+C stops it and holds." % (self.mode, self.max_steps, self.max_steps / self.rate))
        self._watchdog("the start")
        now = rospy.get_rostime().to_sec()
        reading = self.wait_reading(now, "first reading at the start pose")
        q = self.measured_q()
        obs = self.builder.reset(q[None], [reading.cps])
        self.controller.reset(obs)
        # The node's envelope gets the very box the controller's got at reset.
        self.envelope.set_box(obs.tip[0].numpy().astype(float), obs.axis[0].numpy().astype(float))
        last_cmd = q.copy()
        last_stamp = reading.header.stamp.to_sec()
        period = 1.0 / self.rate
        servo_period = 1.0 / self.servo_rate
        self.t_loc_start = rospy.get_rostime().to_sec()
        self.say("[localize] started at the probe tip %s mm, first reading %.2f cps" % (
            np.round(1e3 * obs.tip[0].numpy(), 1).tolist(), reading.cps))
        self._publish_observation(obs, None)
        outcome, reason = "not_localized", None
        pending = None  # the last observation's log, done while the next decision streams
        while True:
            self._watchdog("the localisation")
            t_dec = rospy.get_rostime().to_sec()
            wall0 = time.perf_counter()
            decision = self.controller.act(obs)
            self.decision_ms.append(1e3 * (time.perf_counter() - wall0))
            self.decision_times.append(t_dec)
            if bool(self.controller.refused[0]):
                raise RunAborted("the controller's safety envelope refused its command at step %d (the arm holds "
                                 "its last setpoint)" % (self.moved + 1), EXIT_ROBOT, "envelope")
            phase = int(decision.phase[0])
            localized = bool(decision.localized[0])
            done = bool(decision.done[0]) or localized
            q_next = decision.q_setpoint[0].detach().cpu().numpy().astype(float)
            # The node's last gate: the decision against the joints measured now.
            q_now = self.measured_q()
            q_safe, verdict = self.envelope.filter(q_now, q_next)
            self.node_counts["node_checked"] += 1
            if q_safe is None:
                self.node_counts["node_refused"] += 1
                raise RunAborted("the safety envelope refused the command of step %d: %s" % (
                    self.moved + 1, verdict.reason), EXIT_ROBOT, "envelope")
            if verdict.status == "clipped":
                self.node_counts["node_clipped"] += 1
                q_next = q_safe
            # Stream this decision's setpoints, timed to end just before the reading that follows.
            probe_t = self.probe_period()
            wanted = last_stamp + period - 0.25 * min(period, probe_t)
            with self._lock:
                recent = self._reading_stamps[-10:] or [last_stamp]
            next_reading = next_reading_time(recent, wanted, probe_t)
            try:
                setpoints = servo_setpoints(last_cmd, q_next, self.ticks)
                # A dry run's arm stands still: its stream is checked against the pose it would have.
                check_servo_jump(last_cmd if self.dry_run else q_now, setpoints[0], last_cmd)
            except LocalizeError as exc:
                raise RunAborted(str(exc), EXIT_ROBOT, "servo_jump")
            fraction = self.envelope.step_fraction(last_cmd, setpoints)
            times = servo_schedule(rospy.get_rostime().to_sec(), next_reading, self.ticks, servo_period,
                                   margin=self.stream_margin, min_spacing=self.stream_min_spacing,
                                   rate_fraction=fraction)
            for i, sp in enumerate(setpoints):
                now = rospy.get_rostime().to_sec()
                if now - times[i] > 0.5 * servo_period:
                    # This process stalled: the rest of the ramp is re-timed from now as a late
                    # decision's would be (squeezed to end before the reading if the envelope's
                    # speeds allow, else at the nominal spacing), never sent in a burst.
                    times[i:] = servo_schedule(now, next_reading, self.ticks - i, servo_period,
                                               margin=self.stream_margin, min_spacing=self.stream_min_spacing,
                                               rate_fraction=fraction)
                    self.node_counts["stream_retimed"] += 1
                self._sleep_until(times[i])
                self._watchdog("the localisation (servo stream)")
                self._send_setpoint(sp)
                if i == 0 and pending is not None:
                    self._log_step(*pending)
                    pending = None
            last_cmd = q_next
            if done:
                outcome = "localized" if localized else "not_localized"
                reason = None if localized else "the %s controller finished without declaring the source found" \
                    % self.mode
                break
            if phase == PHASE_SCAN:
                self.phase1 += 1
            elif phase == PHASE_POLICY:
                self.phase2 += 1
            self.moved += 1
            reading = self.wait_reading(max(times[-1], wanted), "step %d" % self.moved)
            last_stamp = reading.header.stamp.to_sec()
            obs = self.builder.build(self.measured_q()[None], [reading.cps])
            pending = (obs, phase, t_dec, wall0, self.decision_ms[-1], self.phase1, self.phase2, self.moved, last_stamp)
            if self.phase2 >= self.max_phase2 or self.phase1 >= self.max_phase1 or self.moved >= self.max_steps:
                reason = "step limit reached (phase I %d/%d, phase II %d/%d, total %d/%d)" % (
                    self.phase1, self.max_phase1, self.phase2, self.max_phase2, self.moved, self.max_steps)
                break
        if pending is not None:
            self._log_step(*pending)
        # Hold: no more setpoints; the arm keeps the last one.
        self.t_loc_end = rospy.get_rostime().to_sec()
        self.final_tip = self.tip_now()[0]
        self.set_status(state="holding", phase=PHASE_NAMES[PHASE_DONE])
        return outcome, reason

    def retract(self):
        if self.retract_m <= 0 or self.dry_run:
            return
        q = self.measured_q()
        goal = retract_pose(self.kdl.probe_pose(q), self.retract_m)
        try:
            q_goal = self.kdl.ik_probe(goal, q)
        except IKError as exc:
            self.say("[localize] no retract: the pose %.0f mm back along the probe axis is not reachable (%s)"
                     % (1e3 * self.retract_m, exc))
            return
        reason = self.envelope.check_setpoint(None, q_goal)
        if reason is not None:
            self.say("[localize] no retract: the safety envelope refuses it (%s)" % reason)
            return
        self.set_status(state="confirm_retract")
        self.confirm("Retract the probe %.0f mm along its axis with move_jp? THE ARM MOVES." % (1e3 * self.retract_m))
        self.set_status(state="retracting")
        self._move(q_goal, "the retract")
        self.say("[localize] retracted %.0f mm; holding" % (1e3 * self.retract_m))


    # -- per step: log, console, topics -----------------------------------------------------------
    def _estimate(self, tip, axis):
        c = self.controller
        if not hasattr(c, "has_estimate") or not bool(c.has_estimate[0]):
            return None, None, None, None
        est = c.estimate
        source = est.source[0].detach().cpu().numpy().astype(float)
        angle, distance = estimate_geometry(tip, axis, source)
        return source, angle, distance, float(est.sigma_mm[0])

    def _log_step(self, obs, phase, t_dec, wall0, decision_ms, phase1, phase2, moved, t_obs):
        tip = obs.tip[0].numpy().astype(float)
        axis = obs.axis[0].numpy().astype(float)
        source, angle, distance, _ = self._estimate(tip, axis)
        raw, filt = float(obs.cps_raw[0]), float(obs.cps_filtered[0])
        q = obs.q[0].numpy().astype(float)
        nan3 = [float("nan")] * 3
        est = source.tolist() if source is not None else nan3
        row = dict(step=moved, phase=phase, t_decision=t_dec, t_obs=t_obs,
                   wall_decision=wall0, decision_ms=decision_ms,
                   tip_x=tip[0], tip_y=tip[1], tip_z=tip[2], axis_x=axis[0], axis_y=axis[1], axis_z=axis[2],
                   cps_raw=raw, cps_filtered=filt, est_x=est[0], est_y=est[1], est_z=est[2],
                   est_angle_deg=float("nan") if angle is None else angle,
                   est_distance_mm=float("nan") if distance is None else distance,
                   localized=int(bool(getattr(self.controller, "localized", torch.zeros(1))[0])))
        row.update({"q%d" % i: q[i] for i in range(6)})
        self.steps.append(**row)
        self._path_points.append(Point(*tip.tolist()))
        if phase == PHASE_SCAN:  # the Phase I heat map: each reading 15 mm out along the axis it was read on
            self._heat_points.append(Point(*(tip + 0.015 * axis).tolist()))
            self._heat_values.append(raw)
        own = getattr(self.controller, "max_steps" if phase == PHASE_SCAN else "max_phase2_steps", None)
        if phase == PHASE_SCAN:
            k, of = phase1, min(self.max_phase1, self.max_steps, own or self.max_steps)
        else:
            k, of = phase2, min(self.max_phase2, self.max_steps, own or self.max_steps)
        if moved % self.print_every == 0:
            self.say(format_step_line(PHASE_NAMES.get(phase, str(phase)), k, of, raw, filt, angle, distance))
        self.set_status(state="running", phase=PHASE_NAMES.get(phase, str(phase)), step=k, of=of, total=moved)
        self._publish_observation(obs, source)

    def _publish_observation(self, obs, source):
        raw, filt = float(obs.cps_raw[0]), float(obs.cps_filtered[0])
        self._publish(self.pub_raw, rospy.resolve_name("~cps_raw"), Float64(raw))
        self._publish(self.pub_filtered, rospy.resolve_name("~cps_filtered"), Float64(filt))
        stamp = rospy.get_rostime()
        if source is not None:
            msg = PointStamped()
            msg.header.stamp, msg.header.frame_id = stamp, self.frame
            msg.point.x, msg.point.y, msg.point.z = (float(v) for v in source)
            self._publish(self.pub_estimate, rospy.resolve_name("~estimated_source"), msg)
        try:
            self.pub_markers.publish(self._markers(obs, source, stamp))
        except rospy.ROSException:
            pass

    def _marker(self, mid, ns, kind, stamp, rgba, scale):
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp, self.frame
        m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = scale
        m.color.r, m.color.g, m.color.b, m.color.a = rgba
        return m

    def _markers(self, obs, source, stamp):
        tip = obs.tip[0].numpy().astype(float)
        axis = obs.axis[0].numpy().astype(float)
        out = MarkerArray()
        arrow = self._marker(0, "probe_axis", Marker.ARROW, stamp, (0.2, 0.6, 1.0, 1.0), (0.001, 0.002, 0.003))
        arrow.points = [Point(*tip.tolist()), Point(*(tip + 0.03 * axis).tolist())]
        out.markers.append(arrow)
        cone = self._marker(1, "detection_cone", Marker.LINE_LIST, stamp, (1.0, 0.8, 0.2, 0.6), (0.0005, 0, 0))
        cone.points = [Point(*p.tolist()) for p in cone_segments(tip, axis, self.cone, 0.04)]
        out.markers.append(cone)
        if self._path_points:
            path = self._marker(2, "tip_path", Marker.LINE_STRIP, stamp, (0.9, 0.9, 0.9, 0.9), (0.0005, 0, 0))
            path.points = self._path_points
            out.markers.append(path)
        if self._heat_points:
            heat = self._marker(3, "phase1_heat_map", Marker.SPHERE_LIST, stamp, (1, 1, 1, 1), (0.002,) * 3)
            low, high = min(self._heat_values), max(self._heat_values)
            heat.points = self._heat_points
            heat.colors = [ColorRGBA(*(heat_colour(v, low, high) + (1.0,))) for v in self._heat_values]
            out.markers.append(heat)
        if source is not None:
            est = self._marker(4, "estimated_source", Marker.SPHERE, stamp, (1.0, 0.1, 0.1, 0.9), (0.004,) * 3)
            est.pose.position.x, est.pose.position.y, est.pose.position.z = (float(v) for v in source)
            out.markers.append(est)
        return out

    # -- the whole run ----------------------------------------------------------------------------
    def run(self):
        self.t_start = rospy.get_rostime().to_sec()
        code, outcome, reason, kind, t_abort = EXIT_ROBOT, "aborted", "the run did not start", "internal", None
        try:
            self.check_connections()
            self.enable_and_home()
            if self.register_target:
                self.register()
            self.move_to_start()
            outcome, reason = self.localize()
            code = EXIT_LOCALIZED if outcome == "localized" else EXIT_NOT_LOCALIZED
            kind = None
        except RunAborted as exc:
            outcome, reason, code, kind, t_abort = "aborted", exc.reason, exc.code, exc.kind, exc.t
        except KeyboardInterrupt:
            outcome, reason, code, kind, t_abort = "aborted", "Ctrl+C", EXIT_OPERATOR, "operator", _ros_now()
        except CommandsDisabled as exc:  # a dry run tried to command the arm: a bug, refused by ArmClient
            outcome, reason, code, kind, t_abort = "aborted", str(exc), EXIT_ROBOT, "internal", _ros_now()
            rospy.logerr("hybrid_localize: %s" % reason)
        except Exception as exc:  # never leave a run without its record
            outcome, reason, code, kind, t_abort = ("aborted", "internal error: %s: %s" % (type(exc).__name__, exc),
                                                    EXIT_ROBOT, "internal", _ros_now())
            rospy.logerr("hybrid_localize: %s" % reason)
        if outcome == "aborted":
            self._hold_after_abort(kind)
            if self.dry_run:
                what = "nothing was commanded (dry run)"
            elif self.arm.t_last_motion is None and self.arm.t_last_state_command is None:
                what = "nothing was commanded to the arm"
            else:
                what = "no further commands: the arm holds its last setpoint"
            self.say("[localize] ABORTED (%s): %s; %s" % (kind, reason, what))
            # "aborting" now; "aborted" (with "record") once the record is written.
            self.set_status(state="aborting", reason=reason, abort_kind=kind, t_abort=t_abort)
        summary = self.finish(outcome, reason, kind, t_abort)
        if code == EXIT_BAD_PARAMS:  # a set-up problem: its one message is above
            self.say("[localize] record: %s" % self.record_dir)
        else:
            self.say(format_summary(summary, self.record_dir))
        if outcome != "aborted" and not rospy.is_shutdown():
            try:
                self.retract()
            except RunAborted as exc:
                self.say("[localize] retract not done (%s): %s" % (exc.kind, exc.reason))
                if exc.kind != "operator":
                    code = max(code, EXIT_ROBOT)
                else:
                    self._hold_after_abort(exc.kind)
            except KeyboardInterrupt:
                self._hold_after_abort("operator")
                self.say("[localize] retract not done: Ctrl+C")
        self.close_bag()
        return code

    def _on_shutdown_hold(self):
        if self._moving and not self.dry_run and not self._hold_sent:
            state = self.arm.operating_state()
            if state is not None and state[0] == "ENABLED":
                try:
                    self.arm.hold()
                    self._hold_sent = True
                except Exception as exc:  # noqa: BLE001 - shutting down: the abort says what happened
                    sys.stderr.write("hybrid_localize: hold not sent at the shutdown: %r\n" % (exc,))

    def _hold_after_abort(self, kind):
        """After an operator's stop during a move_jp, ask the arm to stop where it is (CRTK hold).

        Robot or sensor faults send nothing more (the arm's own state machine holds it)."""
        if self._hold_sent:
            self.say("[localize] sent hold at the shutdown: the move_jp in progress stops where it is")
            self._moving = False
            return
        if not self._moving or self.dry_run or kind != "operator":
            return
        state = self.arm.operating_state()
        if state is None or state[0] != "ENABLED":
            return
        try:
            self.arm.hold()
            self.say("[localize] sent hold: the move_jp in progress stops where it is")
        except Exception as exc:  # noqa: BLE001 - after shutdown the publisher may be gone
            self.say("[localize] could not send hold (%s): the move_jp in progress ends at its goal" % exc)
        self._moving = False

    def close_bag(self):
        if self.bag is not None:
            self.bag.close()

    def finish(self, outcome, reason, kind=None, t_abort=None):
        """Write the record (steps.csv, summary.json, report.png); returns the summary."""
        if self.final_tip is None and len(self.steps):
            d = self.steps.arrays()
            self.final_tip = np.array([d["tip_x"][-1], d["tip_y"][-1], d["tip_z"][-1]])
        source, sigma = None, None
        if hasattr(self.controller, "has_estimate") and bool(self.controller.has_estimate[0]):
            source = self.controller.estimate.source[0].detach().cpu().numpy().astype(float).tolist()
            sigma = float(self.controller.estimate.sigma_mm[0])
            sigma = sigma if math.isfinite(sigma) else None
        files = {"steps": "steps.csv", "report": "report.png", "bag": "run.bag" if self.bag is not None else None}
        now = rospy.get_rostime().to_sec()
        dms = np.asarray(self.decision_ms, dtype=float)
        safety = dict(self.node_counts)
        safety.update({"controller_%s" % k: int(v) for k, v in self.controller.envelope.counts.items()})
        if self.dry_run:
            safety["dry_run_setpoints"] = self.dry_setpoints
        rejected = self.arm.rejection_counts()
        rejected["rejected_readings"] = self._readings_rejected
        summary = make_summary(
            mode=self.mode, outcome=outcome, abort_reason=reason,
            abort_kind=kind if outcome == "aborted" else None, t_abort=t_abort if outcome == "aborted" else None,
            t_last_command=self.arm.t_last_motion, dry_run=self.dry_run,
            phase1_steps=self.phase1, phase2_steps=self.phase2,
            steps=self.moved, final_tip_position=None if self.final_tip is None else list(self.final_tip),
            estimated_target=source, estimate_sigma_mm=sigma, duration_s=max(now - self.t_start, 0.0),
            localization_duration_s=None if self.t_loc_start is None else
            max((self.t_loc_end if self.t_loc_end is not None else now) - self.t_loc_start, 0.0),
            wall_duration_s=time.time() - self.wall_start, started_at=self.started_at, arm=self.arm_name,
            frame_id=self.frame, rate_hz=self.rate, servo_rate_hz=self.servo_rate, use_sim_time=self.use_sim_time,
            config_path=self.config_path, config_sha256=file_sha256(self.config_path),
            policy_path=self.policy_path, policy_sha256=file_sha256(self.policy_path) if self.policy_path else None,
            start_joints=self.start_q.tolist(),
            registered_target=None if self.registered is None else list(self.registered),
            cycle_period=period_stats(self.decision_times),
            decision_time=None if dms.size == 0 else {"mean": float(dms.mean()), "p99": float(np.percentile(dms, 99)),
                                                       "max": float(dms.max())},
            safety=safety, rejected_js=rejected, files=files)
        self.steps.write_csv(os.path.join(self.record_dir, "steps.csv"))
        write_summary(self.record_dir, summary)
        try:
            from ..run.run_report import write_report

            rounds = self.controller.scanner.rounds(0) if hasattr(self.controller, "scanner") else []
            write_report(os.path.join(self.record_dir, "report.png"), self.steps.arrays(), rounds, summary)
        except Exception as exc:  # a plot must never hide the summary
            rospy.logwarn("hybrid_localize: report.png not written: %s" % exc)
        fields = dict(state=outcome, phase=PHASE_NAMES[PHASE_DONE], total=self.moved, record=self.record_dir)
        if outcome != "localized":
            fields.update(reason=reason)
        if outcome == "aborted":
            fields.update(abort_kind=kind, t_abort=t_abort)
        self.set_status(**fields)
        return summary


def _one_line(message, limit=700):
    """A message on one line, its middle elided when very long (a torch error inside a policy one)."""
    text = " ".join(str(message).split())
    if len(text) > limit:
        text = text[:limit // 2] + " [...] " + text[-(limit // 2 - 10):]
    if "fix" not in text.lower() and "use " not in text.lower():
        text += ". Fix: correct the file, key or parameter named here (config files are strict: docs/localize_node.md)"
    return text


def _startup_failed(message):
    """One message on stderr, and the latched ~status (kind startup) for whoever watches; exit 2."""
    message = _one_line(message)
    sys.stderr.write("hybrid_localize: cannot start: %s\n" % message)
    sys.stderr.flush()
    try:
        pub = rospy.Publisher("~status", String, queue_size=1, latch=True)
        pub.publish(String(json.dumps({"state": "aborted", "abort_kind": "startup", "reason": message,
                                       "t_abort": _ros_now()})))
        deadline = time.time() + 1.0  # let a subscriber connect and get the latched message
        while time.time() < deadline and not rospy.is_shutdown():
            time.sleep(0.05)
    except Exception:  # noqa: BLE001 - the message on stderr is what counts
        pass
    rospy.signal_shutdown("hybrid_localize: cannot start")
    raise SystemExit(EXIT_BAD_PARAMS)


def main():
    rospy.init_node("hybrid_localize")
    try:
        clock_step = float(rospy.get_param("/sim_clock/step", 0.005))
        params = read_params(rospy.get_param("~", {}), bool(rospy.get_param("/use_sim_time", False)), clock_step)
        node = LocalizeNode(params)
    except (StartupError, ParamError) as exc:
        _startup_failed(str(exc))
    except (ValueError, OSError) as exc:  # ConfigError, PolicyError, ControllerError... name the file and key
        _startup_failed(str(exc))
    except KeyboardInterrupt:
        sys.stderr.write("hybrid_localize: Ctrl+C during start-up; nothing was commanded\n")
        raise SystemExit(EXIT_OPERATOR)
    try:
        code = node.run()
    finally:
        node.close_bag()
    rospy.signal_shutdown("hybrid_localize finished")
    raise SystemExit(code)
