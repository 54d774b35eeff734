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

Exit codes: 0 localised; 1 not localised (step limit, controller done without declaring);
2 bad parameters; 3 aborted by the operator (no, Ctrl+C, Ctrl+D, shutdown); 4 aborted by the
robot or a sensor (missing connection, FAULT, stale data, no readings, a servo jump).
"""
import json
import math
import os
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
from .. import episodes as episodes_mod
from .. import psm_model
from ..controller import PHASE_DONE, PHASE_NAMES, PHASE_POLICY, PHASE_SCAN
from ..counting_noise import NoiseModel
from ..cps_filter import BatchedCpsKalman
from ..kinematics import IKError, PsmKinematics
from ..localize_tools import (LocalizeError, check_servo_jump, cone_half_angle, cone_segments, estimate_geometry,
                              heat_colour, retract_pose, servo_schedule, servo_setpoints, ticks_per_decision)
from ..observation import ObservationBuilder
from ..operator_console import OperatorAbort, Prompter, format_arm_state, format_step_line, format_summary
from ..probe_model import ProbeParams
from ..run_record import StepLog, file_sha256, make_summary, new_record_dir, period_stats, write_summary
from ..sim import default_kinematics
from .arm_client import ArmClient, StaleData
from .crtk import OperatingState
from dvrk_radioguide.msg import ProbeReading

READING_TOPIC = "/gamma_probe/reading"
DEFAULT_RECORD_DIR = os.path.join("~", ".ros", "dvrk_radioguide", "runs")
DEFAULT_REGISTER_PARAM = "/gamma_probe_sim/target"

EXIT_LOCALIZED, EXIT_NOT_LOCALIZED, EXIT_BAD_PARAMS, EXIT_OPERATOR, EXIT_ROBOT = 0, 1, 2, 3, 4


class RunAborted(Exception):
    """The run cannot go on; ``code`` is the exit code (EXIT_OPERATOR or EXIT_ROBOT)."""

    def __init__(self, reason, code=EXIT_ROBOT):
        super(RunAborted, self).__init__(reason)
        self.reason = reason
        self.code = code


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


def _param(name, default):
    return rospy.get_param("~" + name, default)


def _as_float(name, value, low=None, high=None):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError("~%s must be a number, got %r" % (name, value))
    if not math.isfinite(value) or (low is not None and value < low) or (high is not None and value > high):
        raise ValueError("~%s must be within [%s, %s], got %r" % (name, low, high, value))
    return value


def _as_bool(name, value):
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
        return value.strip().lower() in ("true", "1", "yes")
    if isinstance(value, int):
        return bool(value)
    raise ValueError("~%s must be true or false, got %r" % (name, value))


def _default_mode():
    """hybrid when it is registered and its policy file is there; else scan, with a warning."""
    from ..modes import MODES, controller_config

    if "hybrid" in MODES:
        try:
            path = controller_config(None)["hybrid"]["policy_path"]
            path = path if os.path.isabs(path) else cfg_mod.package_file(path)
        except (KeyError, ValueError):
            path = None
        if path and os.path.isfile(path):
            return "hybrid"
        rospy.logwarn("hybrid_localize: no ~mode given and the hybrid policy %s is not there: running scan mode"
                      % path)
    return "scan"


class LocalizeNode(object):
    """One run of the localisation on one arm; ``run()`` returns the exit code."""

    def __init__(self):
        from ..modes import MODES, controller_config

        torch.set_num_threads(1)  # 2 threads were 5x slower on a shared 2-core machine
        self.wall_start = time.time()
        self.started_at = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.arm_name = str(_param("arm", "PSM1")).strip("/")
        self.frame = "%s_base" % self.arm_name
        self.mode = str(_param("mode", _default_mode()))
        if self.mode not in MODES:
            raise ValueError("~mode %r is not available; available modes: %s" % (self.mode, ", ".join(sorted(MODES))))
        self.rate = _as_float("rate", _param("rate", 10.0), 0.1, 1000.0)
        self.servo_rate = _as_float("servo_rate", _param("servo_rate", 100.0), 1.0, 5000.0)
        self.ticks = ticks_per_decision(self.rate, self.servo_rate)
        self.auto_confirm = _as_bool("auto_confirm", _param("auto_confirm", False))
        self.register_target = _as_bool("register_target", _param("register_target", False))
        self.register_param = str(_param("register_param", DEFAULT_REGISTER_PARAM))
        self.record_base = os.path.expanduser(str(_param("record_dir", DEFAULT_RECORD_DIR)) or DEFAULT_RECORD_DIR)
        self.connect_timeout = _as_float("connect_timeout", _param("connect_timeout", 10.0), 0.1, 600.0)
        self.use_sim_time = bool(rospy.get_param("/use_sim_time", False))
        # On a simulated clock a busy machine stretches every wall-clock delay by the clock's
        # speed, so the age limits are looser there by default.
        slack = 4.0 if self.use_sim_time else 1.0
        self.reading_timeout = _as_float("reading_timeout", _param("reading_timeout", 1.0 * slack), 0.05, 60.0)
        self.move_timeout = _as_float("move_timeout", _param("move_timeout", 30.0), 1.0, 600.0)
        self.max_js_age = _as_float("max_js_age", _param("max_js_age", 0.25 * slack), 0.005, 10.0)
        self.retract_m = _as_float("retract_mm", _param("retract_mm", 20.0), 0.0, 100.0) / 1000.0
        self.print_every = int(_as_float("print_every", _param("print_every", 1), 1, 1e6))
        self.reading_topic = str(_param("reading_topic", READING_TOPIC))
        self.use_sim_time = bool(rospy.get_param("/use_sim_time", False))
        # The last setpoint goes out this long before the next reading is due. A simulated clock
        # ticks in steps (sim_clock.py's ~step): a sleep then ends up to one step late, so the
        # margin covers two of them.
        clock_step = float(rospy.get_param("/sim_clock/step", 0.005)) if self.use_sim_time else 0.0
        self.stream_margin = _as_float("stream_margin", _param("stream_margin", 0.002 + 2.0 * clock_step), 0.0, 1.0)

        # Start pose and step caps (config/episodes.yaml, as the evaluation).
        ep_path = _param("episodes_config", "") or cfg_mod.package_file(*episodes_mod.CONFIG_FILE)
        setup = episodes_mod.EpisodeSetup.from_config(ep_path)
        start = _param("start_joints", None)
        self.start_q = np.asarray(setup.start_q if start in (None, "") else start, dtype=float).reshape(-1)
        if self.start_q.shape != (6,) or not np.all(np.isfinite(self.start_q)) \
                or not psm_model.within_limits(self.start_q):
            raise ValueError("~start_joints must be 6 finite joint values within the limits, got %r" % (start,))
        max_steps = int(_as_float("max_steps", _param("max_steps", 0), 0, 1e7))
        self.max_phase1 = setup.max_phase1_steps
        self.max_phase2 = setup.max_phase2_steps
        self.max_steps = max_steps if max_steps > 0 else self.max_phase1 + self.max_phase2

        # The controller's belief about the probe: the evaluation's noise settings by name.
        noise_name = str(_param("noise", NoiseModel.from_config().kind))
        act, bg = _param("activity_scale", None), _param("background_scale", None)
        if noise_name in episodes_mod.NOISE_NAMES:
            setting = setup.noise_setting(noise_name, act, bg, None)
            self.params, self.noise = setting.params, setting.noise
        elif noise_name == "none":
            self.noise = NoiseModel("none")
            self.params = ProbeParams.from_config()
            if act is not None or bg is not None:
                self.params = self.params.replace(
                    activity_scale=float(act if act is not None else self.params.activity_scale),
                    background_scale=float(bg if bg is not None else self.params.background_scale))
        else:
            raise ValueError("~noise must be paper, poisson or none, got %r" % noise_name)

        # Controller config (+ the policy file of a policy mode).
        self.config_path = os.path.abspath(_param("config", "") or cfg_mod.package_file("config", "controller.yaml"))
        if not os.path.isfile(self.config_path):
            raise ValueError("~config: no such file %s" % self.config_path)
        config = controller_config(self.config_path)
        policy = str(_param("policy", "") or "")
        self.policy_path = None
        section = config.get(self.mode, {})
        if "policy_path" in section:
            if policy:
                config[self.mode] = dict(section, policy_path=os.path.abspath(policy))
            path = config[self.mode]["policy_path"]
            self.policy_path = path if os.path.isabs(path) else cfg_mod.package_file(path)
            if not os.path.isfile(self.policy_path):
                raise ValueError("policy file %s of mode %s does not exist (~policy)" % (self.policy_path, self.mode))
        elif policy:
            raise ValueError("~policy given, but mode %r uses no policy" % self.mode)
        self.config = config

        from ..modes import make_controller

        self.kin = default_kinematics(torch.float64, "cpu")
        self.kdl = PsmKinematics.from_config()
        self.kalman = BatchedCpsKalman.from_config(1, noise=self.noise, like=torch.zeros(1, dtype=torch.float64))
        self.builder = ObservationBuilder(self.kin, self.kalman, dt=1.0 / self.rate)
        self.controller = make_controller(self.mode, 1, self.kin, self.params, self.noise, config=config, device="cpu")
        self.cone = cone_half_angle(self.params)

        # Record folder first: everything after this leaves a record.
        self.record_dir = new_record_dir(self.record_base, self.mode)
        self.bag = None
        if _as_bool("bag", _param("bag", True)):
            self.bag = BagWriter(os.path.join(self.record_dir, "run.bag"))
        self.steps = StepLog()
        self._path_points, self._heat_points, self._heat_values = [], [], []
        self.registered = None
        self.phase1 = self.phase2 = self.moved = 0
        self.t_loc_start = self.t_loc_end = None
        self.final_tip = None
        self.decision_ms = []
        self.decision_times = []

        self._lock = threading.Condition()
        self._reading = None          # (msg, arrival ROS time, index)
        self._reading_count = 0
        self._reading_stamps = []
        self._remote_answer = None
        self.arm = ArmClient(self.arm_name, on_command=self._record_command, cartesian=False)
        ns = "/%s/" % self.arm_name
        self._subs = [rospy.Subscriber(self.reading_topic, ProbeReading, self._on_reading, queue_size=20),
                      rospy.Subscriber("~confirm", String, self._on_confirm, queue_size=5)]
        if self.bag is not None:
            for topic, kind in ((ns + "measured_js", JointState),
                                (ns + "operating_state", OperatingState), (ns + "error", String),
                                (ns + "warning", String)):
                self._subs.append(rospy.Subscriber(topic, kind, self._bag_callback(topic), queue_size=50))
        self.pub_status = rospy.Publisher("~status", String, queue_size=10, latch=True)
        self.pub_raw = rospy.Publisher("~cps_raw", Float64, queue_size=10)
        self.pub_filtered = rospy.Publisher("~cps_filtered", Float64, queue_size=10)
        self.pub_estimate = rospy.Publisher("~estimated_source", PointStamped, queue_size=10, latch=True)
        self.pub_markers = rospy.Publisher("~markers", MarkerArray, queue_size=2, latch=True)
        self.prompter = Prompter(
            auto_confirm=self.auto_confirm, print_fn=self.say, is_shutdown=rospy.is_shutdown,
            remote=self._take_remote, sleep=time.sleep,
            waiting_note="no console on stdin (roslaunch gives none): publish 'yes' or 'no' on %s, run "
                         "the node with rosrun in a terminal, or stop with Ctrl+C" % rospy.resolve_name("~confirm"))
        self.status = {"mode": self.mode, "state": "starting", "phase": None, "step": 0, "of": 0}

    # -- callbacks ------------------------------------------------------------------------------
    def _on_reading(self, msg):
        with self._lock:
            self._reading_count += 1
            self._reading = (msg, rospy.get_rostime(), self._reading_count)
            self._reading_stamps.append(msg.header.stamp.to_sec())
            del self._reading_stamps[:-20]
            self._lock.notify_all()
        if self.bag is not None:
            self.bag.write(self.reading_topic, msg)

    def _on_confirm(self, msg):
        value = {"yes": True, "y": True, "no": False, "n": False}.get(msg.data.strip().lower())
        if value is not None:
            with self._lock:
                self._remote_answer = value

    def _take_remote(self):
        with self._lock:
            value, self._remote_answer = self._remote_answer, None
        return value

    def _bag_callback(self, topic):
        def callback(msg):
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
            raise RunAborted("shutdown (Ctrl+C) during %s" % where, EXIT_OPERATOR)

    def _check_arm(self, where):
        state = self.arm.operating_state()
        if state is None or state[0] != "ENABLED":
            error = self.arm.errors[-1] if self.arm.errors else "no error text"
            raise RunAborted("arm %s during %s (%s)" % (format_arm_state(self.arm_name, state), where, error))

    def confirm(self, question):
        try:
            answer = self.prompter.confirm(question)
        except OperatorAbort as exc:
            raise RunAborted(str(exc), EXIT_OPERATOR)
        self._check_shutdown("a prompt")
        if not answer:
            raise RunAborted("operator answered no: %s" % question, EXIT_OPERATOR)

    def _sleep_until(self, t):
        """Sleep until ROS time ``t`` (s); wall or simulated clock."""
        remaining = t - rospy.get_rostime().to_sec()
        if remaining > 0:
            try:
                rospy.sleep(remaining)
            except rospy.ROSInterruptException:
                raise RunAborted("shutdown (Ctrl+C) while streaming", EXIT_OPERATOR)

    def measured_q(self):
        try:
            q = self.arm.measured_jp(max_age=self.max_js_age)
        except StaleData as exc:
            raise RunAborted("stale joint state: %s" % exc)
        if not np.all(np.isfinite(q)):
            raise RunAborted("measured_js holds non-finite positions %s" % q.tolist())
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
        """The first reading stamped at or after ROS time ``after`` and newer than any used."""
        deadline = rospy.get_rostime().to_sec() + self.reading_timeout + max(after - rospy.get_rostime().to_sec(), 0)
        wall_deadline = time.time() + max(10.0, 20.0 * self.reading_timeout)
        with self._lock:
            while True:
                r = self._reading
                if r is not None and r[2] > getattr(self, "_used_reading", 0) and r[0].header.stamp.to_sec() >= after:
                    self._used_reading = r[2]
                    return r[0]
                if rospy.is_shutdown():
                    raise RunAborted("shutdown (Ctrl+C) while waiting for a probe reading (%s)" % what, EXIT_OPERATOR)
                if rospy.get_rostime().to_sec() > deadline or time.time() > wall_deadline:
                    raise RunAborted("no probe reading on %s for %.2f s (%s): is the probe driver (or "
                                     "gamma_probe_sim.py) running and the arm publishing measured_cp?"
                                     % (self.reading_topic, self.reading_timeout, what))
                self._lock.wait(0.005)

    # -- the phases of a run ----------------------------------------------------------------------
    def check_connections(self):
        self.set_status(state="connecting")
        self.say("[localize] %s mode %s, decisions at %g Hz, servo_jp at %g Hz (%d setpoints per decision), %s time"
                 % (self.arm_name, self.mode, self.rate, self.servo_rate, self.ticks,
                    "simulated" if self.use_sim_time else "wall"))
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
        if not probe_ok:
            missing.append("%s (dvrk_radioguide/ProbeReading) has no publisher: start the probe driver or "
                           "gamma_probe_sim.py" % self.reading_topic)
        if missing:
            raise RunAborted("missing after %.0f s: %s. Is the dVRK console (or mock_psm.py) running for %s?"
                             % (self.connect_timeout, "; ".join(missing), self.arm_name))
        self.say("[localize] connected: %s; probe readings on %s" % (
            format_arm_state(self.arm_name, self.arm.operating_state()), self.reading_topic))

    def enable_and_home(self):
        state = self.arm.operating_state()
        if state[0] == "FAULT":
            raise RunAborted("%s is in FAULT (%s): recover on the console (disable, enable, home), then rerun"
                             % (self.arm_name, self.arm.errors[-1] if self.arm.errors else "no error text"))
        if state[0] != "ENABLED":
            self.set_status(state="confirm_enable")
            self.confirm("Enable %s? Its motors power on where it stands (it does not move)." % self.arm_name)
            if not self.arm.enable(timeout=10.0):
                raise RunAborted("%s did not become ENABLED: %s" % (
                    self.arm_name, format_arm_state(self.arm_name, self.arm.operating_state())))
        if not self.arm.is_homed():
            self.set_status(state="confirm_home")
            self.confirm("Home %s? THE ARM MOVES to the home pose %s (insertion %.0f mm)."
                         % (self.arm_name, psm_model.HOME_JP.tolist(), 1e3 * psm_model.HOME_JP[2]))
            self.set_status(state="homing")
            if not self.arm.home(timeout=self.move_timeout):
                raise RunAborted("%s did not finish homing: %s" % (
                    self.arm_name, format_arm_state(self.arm_name, self.arm.operating_state())))
        missing = self.arm.wait_for_connections(timeout=self.connect_timeout, topics=("measured_js",))
        if missing:
            raise RunAborted("%s is ENABLED but publishes no measured_js (%s)" % (self.arm_name, missing))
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
        q = self.measured_q()
        tip, _ = self.kdl.probe_tip_axis(q)
        start_tip, _ = self.kdl.probe_tip_axis(self.start_q)
        self.set_status(state="confirm_start_pose")
        self.confirm("Move %s to the start pose %s with move_jp? THE ARM MOVES: the probe tip goes from %s to %s "
                     "(%.0f mm)." % (self.arm_name, np.round(self.start_q, 3).tolist(),
                                     np.round(1e3 * tip, 1).tolist(), np.round(1e3 * start_tip, 1).tolist(),
                                     1e3 * np.linalg.norm(start_tip - tip)))
        self._check_arm("the move to the start pose")
        self.set_status(state="moving_to_start")
        if not self.arm.move_jp(self.start_q).wait(timeout=self.move_timeout):
            self._check_shutdown("the move to the start pose")
            raise RunAborted("move_jp to the start pose did not finish within %.0f s (%s)" % (
                self.move_timeout, format_arm_state(self.arm_name, self.arm.operating_state())))
        self._check_arm("the move to the start pose")
        error = np.abs(self.measured_q() - self.start_q)
        tolerance = np.where(np.array(psm_model.JOINT_TYPES) == psm_model.REVOLUTE,
                             psm_model.MOVE_JP_GOAL_TOLERANCE, 0.002)
        if np.any(error > tolerance):
            raise RunAborted("the arm stopped %s away from the start pose" % np.round(error, 4).tolist())

    def localize(self):
        self.set_status(state="confirm_run")
        self.confirm("Start the localisation (mode %s)? THE ARM MOVES ON ITS OWN for up to %d steps (%.0f s); "
                     "Ctrl+C stops it and holds." % (self.mode, self.max_steps, self.max_steps / self.rate))
        self._check_arm("the start")
        now = rospy.get_rostime().to_sec()
        reading = self.wait_reading(now, "first reading at the start pose")
        q = self.measured_q()
        obs = self.builder.reset(q[None], [reading.cps])
        self.controller.reset(obs)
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
            self._check_shutdown("the localisation")
            self._check_arm("the localisation")
            t_dec = rospy.get_rostime().to_sec()
            wall0 = time.perf_counter()
            decision = self.controller.act(obs)
            self.decision_ms.append(1e3 * (time.perf_counter() - wall0))
            self.decision_times.append(t_dec)
            phase = int(decision.phase[0])
            localized = bool(decision.localized[0])
            done = bool(decision.done[0]) or localized
            q_next = decision.q_setpoint[0].detach().cpu().numpy().astype(float)
            # Stream this decision's setpoints, timed to end just before the reading that follows.
            probe_t = self.probe_period()
            wanted = last_stamp + period - 0.25 * min(period, probe_t)
            next_reading = last_stamp + probe_t * max(math.ceil((wanted - last_stamp) / probe_t - 1e-9), 1)
            try:
                setpoints = servo_setpoints(last_cmd, q_next, self.ticks)
                check_servo_jump(self.measured_q(), setpoints[0], last_cmd)
            except LocalizeError as exc:
                raise RunAborted(str(exc))
            times = servo_schedule(rospy.get_rostime().to_sec(), next_reading, self.ticks, servo_period,
                                   margin=self.stream_margin)
            shift = 0.0
            for i, (t, sp) in enumerate(zip(times, setpoints)):
                t = t + shift
                late = rospy.get_rostime().to_sec() - t
                if late > 0.5 * servo_period:
                    # This process stalled: delay the rest of the ramp rather than send it in a
                    # burst (the arm would see a jump).
                    shift += late
                    t += late
                self._sleep_until(t)
                self.arm.servo_jp(sp)
                times[i] = t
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
        if self.retract_m <= 0:
            return
        q = self.measured_q()
        goal = retract_pose(self.kdl.probe_pose(q), self.retract_m)
        try:
            q_goal = self.kdl.ik_probe(goal, q)
        except IKError as exc:
            self.say("[localize] no retract: the pose %.0f mm back along the probe axis is not reachable (%s)"
                     % (1e3 * self.retract_m, exc))
            return
        self.set_status(state="confirm_retract")
        self.confirm("Retract the probe %.0f mm along its axis with move_jp? THE ARM MOVES." % (1e3 * self.retract_m))
        self._check_arm("the retract")
        self.set_status(state="retracting")
        if not self.arm.move_jp(q_goal).wait(timeout=self.move_timeout):
            self._check_shutdown("the retract")
            raise RunAborted("the retract move did not finish within %.0f s" % self.move_timeout)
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
        code, outcome, reason = EXIT_ROBOT, "aborted", "the run did not start"
        try:
            self.check_connections()
            self.enable_and_home()
            if self.register_target:
                self.register()
            self.move_to_start()
            outcome, reason = self.localize()
            code = EXIT_LOCALIZED if outcome == "localized" else EXIT_NOT_LOCALIZED
        except RunAborted as exc:
            outcome, reason, code = "aborted", exc.reason, exc.code
        except KeyboardInterrupt:
            outcome, reason, code = "aborted", "Ctrl+C", EXIT_OPERATOR
        except Exception as exc:  # never leave a run without its record
            outcome, reason, code = "aborted", "internal error: %s: %s" % (type(exc).__name__, exc), EXIT_ROBOT
            rospy.logerr("hybrid_localize: %s" % reason)
        if outcome == "aborted":
            self.say("[localize] ABORTED: %s; the arm holds its last setpoint" % reason)
        summary = self.finish(outcome, reason)
        self.say(format_summary(summary, self.record_dir))
        if outcome != "aborted" and not rospy.is_shutdown():
            try:
                self.retract()
            except RunAborted as exc:
                self.say("[localize] retract not done: %s" % exc.reason)
            except KeyboardInterrupt:
                self.say("[localize] retract not done: Ctrl+C")
        self.close_bag()
        return code

    def close_bag(self):
        if self.bag is not None:
            self.bag.close()

    def finish(self, outcome, reason):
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
        summary = make_summary(
            mode=self.mode, outcome=outcome, abort_reason=reason, phase1_steps=self.phase1, phase2_steps=self.phase2,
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
            files=files)
        self.steps.write_csv(os.path.join(self.record_dir, "steps.csv"))
        write_summary(self.record_dir, summary)
        try:
            from ..run_report import write_report

            rounds = self.controller.scanner.rounds(0) if hasattr(self.controller, "scanner") else []
            write_report(os.path.join(self.record_dir, "report.png"), self.steps.arrays(), rounds, summary)
        except Exception as exc:  # a plot must never hide the summary
            rospy.logwarn("hybrid_localize: report.png not written: %s" % exc)
        self.set_status(state=outcome, phase=PHASE_NAMES[PHASE_DONE], total=self.moved, record=self.record_dir)
        return summary


def main():
    rospy.init_node("hybrid_localize")
    try:
        node = LocalizeNode()
    except (ValueError, cfg_mod.ConfigError, OSError) as exc:
        rospy.logfatal("hybrid_localize: %s" % exc)
        print("hybrid_localize: %s" % exc, flush=True)
        raise SystemExit(EXIT_BAD_PARAMS)
    try:
        code = node.run()
    finally:
        node.close_bag()
    rospy.signal_shutdown("hybrid_localize finished")
    raise SystemExit(code)
