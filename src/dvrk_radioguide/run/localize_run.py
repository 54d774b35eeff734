"""One localisation run on one arm, without ROS: the operator flow, the control cycle, the record.

``LocalizeRun(setup, transport).run()`` returns the exit code (``outcomes``). ``setup`` is a
``startup.RunSetup`` (the controller ``modes.make_controller`` built, the kinematics, the
envelope...), ``transport`` a ``transport.Transport`` (the arm, the probe, time, the outputs):
``ros/localize_node.py`` gives the ROS one, tests a fake one. ``run_localization`` is the whole
node from its private parameters to the exit code (bad parameters: exit 2 before anything moves).

Flow: connections (with a timeout and the names of what is missing), the arm's state, enable and
home (asked), optional touch registration of the target, the start pose by ``move_jp`` (asked),
the start (asked), Phase I / Phase II until the controller's stop rule or the step limit, hold,
summary, retract along the probe axis (asked). Every run leaves a record folder under
``~record_dir`` (run.bag, summary.json, steps.csv, report.png), aborted runs too.

Each decision is made from an ``Observation`` built by ``ObservationBuilder`` from
``measured_js`` and the latest probe reading, and its setpoint is streamed on ``servo_jp`` at
``~servo_rate``, linearly interpolated from the previous one, so the arm never sees a jump.
Decisions are paced by the probe: each one waits for a reading stamped after its setpoints went
out (the pose it describes is the pose just commanded, as in the simulator), and the stream is
timed to end just before that reading.

Fail-closed (docs/localize_node.md, "Faults and aborts"): before every command (each servo_jp
setpoint, each move_jp, and while a move runs) the watchdog checks that the arm is ENABLED and
homed, that no new error text (or "not ready" warning) came, and that measured_js and
measured_cp are fresh and valid; the numpy ``SafetyEnvelope`` is the last gate of every
decision (clip or refuse) and of every setpoint (the arm client's guard). Any doubt: no more
commands, the arm holds, the abort's reason and kind go to the status and summary.json.
A dry run computes and publishes everything but never commands the arm.
"""
import collections
import math
import os
import sys
import time

import numpy as np
import torch

from ..control.controller import PHASE_DONE, PHASE_NAMES, PHASE_POLICY, PHASE_SCAN
from ..robot import psm_model
from ..robot.kinematics import IKError
from ..robot.kinematics_check import compare_with_console
from .geometry import estimate_geometry, retract_pose
from .markers import RunMarkers
from .operator_console import (OperatorAbort, Prompter, format_arm_state, format_joints, format_step_line,
                               format_summary, format_vector_mm)
from .outcomes import (EXIT_BAD_PARAMS, EXIT_LOCALIZED, EXIT_NOT_LOCALIZED, EXIT_OPERATOR, EXIT_ROBOT,
                       LocalizeError, RunAborted, StartupError)
from .params import ParamError, read_params
from .run_record import StepLog, file_sha256, make_summary, new_record_dir, period_stats, write_summary
from .run_report import write_report
from .servo_stream import (next_reading_time, servo_jump_fraction, servo_jump_reason, servo_schedule,
                           servo_setpoints)
from .startup import RunSetup, startup_message
from .transport import CommandRefused, CommandsDisabled, StaleData
from .watchdog import REJECT_KINDS, watchdog

#: Latched error/warning texts from before this run arrive within this long after the
#: subscriptions connect; only texts after it count as new.
TEXT_SETTLE_S = 0.3
#: A FAULT's error text may arrive a few ms before its operating_state: wait this long for it.
FAULT_STATE_GRACE_S = 0.05
#: The start-up kinematics check: this many (measured_js, local/measured_cp) pairs, this far apart.
KINEMATICS_SAMPLES, KINEMATICS_SAMPLE_S = 5, 0.02
#: Wall-clock pauses of the run's polling loops (s): the probe topic, the text subscriptions,
#: a FAULT's state after its text; the watchdog's period while waiting for a reading; the wait
#: between looks at the readings; the watchdog's period while a move_jp runs.
PROBE_POLL_S, TEXT_POLL_S, FAULT_POLL_S = 0.1, 0.02, 0.005
READING_WATCHDOG_S, READING_POLL_S, MOVE_POLL_S = 0.01, 0.005, 0.02
#: While a decision waits for the arm to finish following its last stream: a look at measured_js
#: every SETTLE_POLL_S, and how long the measured joints may stand still, or measured_js stay
#: silent, before the wait ends (three periods of the dVRK's 100 Hz measured_js: an arm this far
#: from its setpoint that does not move is not following, or its joint state has frozen).
SETTLE_POLL_S, SETTLE_STILL_S = 0.005, 0.03

#: Particles of the Bayesian posterior shown in RViz (the most probable ones).
POSTERIOR_MARKER_POINTS = 200

#: One step's log entry, written while the next decision streams.
LoggedStep = collections.namedtuple("LoggedStep", "obs phase t_decision wall_decision decision_ms phase1 phase2 "
                                                  "moved t_obs")


def _print(text):
    print(text, flush=True)


class LocalizeRun:
    """One run of the localisation on one arm; ``run()`` returns the exit code.

    ``say(text)`` prints a console line; ``input_fn``/``console`` are the operator's console
    (``operator_console.Prompter``: default stdin when it is a terminal, else the transport's
    remote answers); ``setup_s``: the wall-clock seconds the set-up took (counted in the run's
    wall duration). Creates the record folder (and opens the bag in it) and connects the transport.
    """

    #: The record folder's name after its time stamp (None: the mode's name).
    record_name = None
    #: Whether the record has the localisation's step log and report (steps.csv, report.png).
    step_record = True

    def __init__(self, setup, transport, say=_print, input_fn=None, console=None, setup_s=0.0):
        self.setup = s = setup
        self.transport = t = transport
        self.controller = s.controller
        self.caps = step_caps(s, self.controller)
        self.envelope = s.envelope
        self.say = say
        self.wall_start = t.wall_time() - setup_s
        self.started_at = time.strftime("%Y-%m-%dT%H:%M:%S")
        # Record folder first: everything after this leaves a record.
        self.record_dir = new_record_dir(s.record_base, self.record_name or s.mode)
        self.bag_file = "run.bag" if s.params["bag"] else None
        if self.bag_file:
            t.open_bag(os.path.join(self.record_dir, self.bag_file))
        t.connect()
        self.arm = t.arm
        self.prompter = Prompter(
            auto_confirm=s.params["auto_confirm"], print_fn=say, is_shutdown=t.is_shutdown, remote=t.take_answer,
            sleep=t.sleep, input_fn=input_fn, console=console,
            waiting_note="no console on stdin (roslaunch gives none): publish 'yes' or 'no' on %s, run "
                         "the node with rosrun in a terminal, or stop with Ctrl+C" % t.confirm_topic)
        self.status = {"mode": s.mode, "state": "starting", "phase": None, "step": 0, "of": 0,
                       "dry_run": s.dry_run}
        self.text_mark = {"error": 0, "warning": 0}
        self.steps = StepLog()
        self.markers = RunMarkers(s.cone)
        self.registered = None
        self.kinematics_check = None  # the start-up check's figures (summary.json)
        self.phase1 = self.phase2 = self.moved = 0
        self.t_start = self.t_loc_start = self.t_loc_end = None
        self.final_tip = None
        self.decision_ms = []
        self.decision_times = []
        self.node_counts = {"node_checked": 0, "node_clipped": 0, "node_refused": 0, "setpoints_checked": 0,
                            "stream_retimed": 0, "settle_waits": 0}
        self.jump_fraction_max = 0.0  # the first setpoints' largest share of the jump limit, before any wait
        self.dry_setpoints = 0
        self._dry_prev = None
        self._used_reading = 0    # index of the last probe reading a decision used
        self._moving = False      # a move_jp (or homing) may be running on the arm
        self._hold_sent = False
        # Ctrl+C or a shutdown while a move_jp runs: hold, while the arm can still be commanded.
        t.on_shutdown(self._hold_at_shutdown)

    # -- small helpers ----------------------------------------------------------------------------
    def _abort(self, reason, code=EXIT_ROBOT, kind="internal"):
        """The RunAborted to raise, stamped now."""
        return RunAborted(reason, code, kind, self.transport.now())

    def set_status(self, **fields):
        self.status.update(fields)
        self.transport.publish_status(dict(self.status))

    def _check_shutdown(self, where):
        if self.transport.is_shutdown():
            raise self._abort("shutdown (Ctrl+C) during %s" % where, EXIT_OPERATOR, "operator")

    def _watchdog(self, where, homed=True, data=True):
        """Raise RunAborted unless the arm may be commanded now (docs: "Faults and aborts").

        ENABLED, homed (``homed``), no new error text or "not ready" warning since the start, and
        (``data``) measured_js and measured_cp fresh and valid.
        """
        p, t = self.setup.params, self.transport
        self._check_shutdown(where)
        h = self.arm.health()
        errors, warnings = self.arm.texts_since(self.text_mark)
        verdict = watchdog(t.now(), h["state"], h["js_received"], h["cp_received"], p["max_js_age"],
                           p["max_cp_age"], h["js_consecutive"], h["js_rejection"], p["max_rejected_js"],
                           errors, warnings, require_homed=homed, require_cp=data)
        if verdict is None or (not data and verdict[0] in ("stale_js", "stale_cp", "bad_js", "time_backwards")):
            return
        kind, reason = verdict
        if kind == "arm_error" and errors:
            # A FAULT's error text can come just before its operating_state: name the state.
            deadline = t.wall_time() + FAULT_STATE_GRACE_S
            while t.wall_time() < deadline:
                state = self.arm.operating_state()
                if state is None or state[0] != "ENABLED":
                    kind = "arm_state"
                    reason = "the arm is %s, not ENABLED; error: %s" % (
                        format_arm_state(self.setup.arm_name, state), errors[-1])
                    break
                t.sleep(FAULT_POLL_S)
        raise self._abort("%s (during %s)" % (reason, where), EXIT_ROBOT, kind)

    def _steps_text(self):
        """The step caps as the step counter shows them: 'up to 600 steps (60 s): phase I at most 600'."""
        cap1, cap2, total = self.caps
        phases = ", ".join("%s at most %d" % (name, cap) for name, cap in (("phase I", cap1), ("phase II", cap2))
                           if cap > 0)
        return "up to %d steps (%.0f s at %g Hz): %s" % (total, total / self.setup.rate, self.setup.rate, phases)

    def confirm(self, question):
        try:
            answer = self.prompter.confirm(question)
        except OperatorAbort as exc:
            raise self._abort(str(exc), EXIT_OPERATOR, "operator")
        self._check_shutdown("a prompt")
        if not answer:
            raise self._abort("operator answered no: %s" % question, EXIT_OPERATOR, "operator")

    def measured_q(self):
        try:
            q = self.arm.measured_jp(max_age=self.setup.params["max_js_age"])
        except StaleData as exc:
            h = self.arm.health()
            kind = "stale_js"
            if h["js_consecutive"] > 0 and h["js_rejection"] is not None:
                kind = REJECT_KINDS[h["js_rejection"][0]]
            raise self._abort("no valid joint state: %s" % exc, EXIT_ROBOT, kind)
        return q

    def tip_now(self):
        return self.setup.kdl.probe_tip_axis(self.measured_q())

    def probe_period(self):
        stamps = self.transport.reading_stamps()
        if len(stamps) >= 3:
            d = np.diff(stamps)
            d = d[d > 0]
            if d.size:
                return float(np.median(d))
        return 1.0 / self.setup.rate

    def wait_reading(self, after, what):
        """The first reading stamped at or after ROS time ``after`` and newer than any used.

        No decision (hence no motion) without it; the arm's watchdog keeps running meanwhile.
        """
        t, timeout = self.transport, self.setup.params["reading_timeout"]
        now = t.now()
        deadline = now + timeout + max(after - now, 0)
        wall_deadline = t.wall_time() + max(10.0, 20.0 * timeout)
        next_check = 0.0
        while True:
            latest = t.latest_reading()
            if latest is not None and latest.index > self._used_reading and latest.reading.stamp >= after:
                self._used_reading = latest.index
                return latest.reading
            if t.is_shutdown():
                raise self._abort("shutdown (Ctrl+C) while waiting for a probe reading (%s)" % what,
                                  EXIT_OPERATOR, "operator")
            if t.now() > deadline or t.wall_time() > wall_deadline:
                ignored = t.rejected_readings()
                raise self._abort("no probe reading on %s for %.2f s (%s): is the probe driver (or "
                                  "gamma_probe_sim.py) running and the arm publishing measured_cp?%s"
                                  % (t.reading_topic, timeout, what,
                                     " (%d non-finite readings ignored)" % ignored if ignored else ""),
                                  EXIT_ROBOT, "stale_cps")
            t.wait_reading(0 if latest is None else latest.index, READING_POLL_S)
            if t.wall_time() >= next_check:
                self._watchdog("the wait for a probe reading (%s)" % what)
                next_check = t.wall_time() + READING_WATCHDOG_S

    def _send_setpoint(self, q):
        """One servo_jp setpoint through the last gate (the arm client's envelope guard), or in a
        dry run the same check and the dry-run stream instead of the arm."""
        self.node_counts["setpoints_checked"] += 1
        if self.setup.dry_run:
            reason = self.envelope.check_setpoint(self._dry_prev, q)
            if reason is not None:
                raise self._abort("the safety envelope refused a (dry-run) setpoint: %s" % reason, EXIT_ROBOT,
                                  "envelope")
            self.transport.publish_dry_setpoint(q)
            self._dry_prev = np.asarray(q, dtype=float)
            self.dry_setpoints += 1
            return
        try:
            self.arm.servo_jp(q)
        except CommandRefused as exc:
            raise self._abort("the safety envelope refused a servo_jp setpoint: %s" % exc.reason, EXIT_ROBOT,
                              "envelope")

    def _move(self, q_goal, what):
        """move_jp to ``q_goal`` and wait for it with the watchdog running; RunAborted on any doubt."""
        reason = self.envelope.check_setpoint(None, q_goal)
        if reason is not None:
            raise self._abort("the safety envelope refused the move_jp of %s: %s" % (what, reason), EXIT_ROBOT,
                              "envelope")
        self._watchdog(what)
        self._moving = True
        handle = self.arm.move_jp(q_goal)
        timeout = self.setup.params["move_timeout"]
        deadline = self.transport.wall_time() + timeout
        while not handle.wait(timeout=MOVE_POLL_S):
            self._watchdog(what)
            if self.transport.wall_time() > deadline:
                raise self._abort("move_jp of %s did not finish within %.0f s (%s)" % (
                    what, timeout, format_arm_state(self.setup.arm_name, self.arm.operating_state())),
                    EXIT_ROBOT, "move_failed")
        self._moving = False
        self._watchdog(what)

    # -- the phases of a run ----------------------------------------------------------------------
    def check_connections(self):
        s, t, arm_name = self.setup, self.transport, self.setup.arm_name
        timeout = s.params["connect_timeout"]
        self.set_status(state="connecting")
        self.say("[localize] %s mode %s, decisions at %g Hz, servo_jp at %g Hz (%d setpoints per decision), %s time%s"
                 % (arm_name, s.mode, s.rate, s.servo_rate, s.ticks, "simulated" if t.use_sim_time else "wall",
                    "; DRY RUN: nothing is commanded to the arm" if s.dry_run else ""))
        missing = self.arm.wait_for_connections(timeout=timeout)
        deadline = t.wall_time() + timeout
        probe_ok = False
        while not probe_ok and t.wall_time() < deadline and not t.is_shutdown():
            probe_ok = t.probe_has_publisher()
            if not probe_ok:
                t.sleep(PROBE_POLL_S)
        self._check_shutdown("the connection check")
        if missing:
            raise self._abort("%s does not answer after %.0f s (missing: %s). Fix: is the dVRK console (or "
                              "mock_psm.py) running, and is ~arm right (PSM1/PSM2/PSM3; now %s)?"
                              % (arm_name, timeout, "; ".join(missing), arm_name), EXIT_BAD_PARAMS, "no_arm")
        if not probe_ok:
            raise self._abort("%s (dvrk_radioguide/ProbeReading) has no publisher after %.0f s. Fix: start the probe "
                              "driver or gamma_probe_sim.py, or set ~reading_topic"
                              % (t.reading_topic, timeout), EXIT_BAD_PARAMS, "no_probe")
        # Latched error/warning texts from before this run (an old FAULT...) are not news: let
        # them arrive, then count only what comes after.
        deadline = t.wall_time() + min(timeout, 2.0)
        while not self.arm.text_subscribers_connected() and t.wall_time() < deadline and not t.is_shutdown():
            t.sleep(TEXT_POLL_S)
        if not self.arm.text_subscribers_connected():
            t.log_warning("/%s/error or /%s/warning has no publisher: their texts are not watched"
                          % (arm_name, arm_name))
        t.sleep(TEXT_SETTLE_S)
        self.text_mark = self.arm.text_mark()
        self.say("[localize] connected: %s; probe readings on %s" % (
            format_arm_state(arm_name, self.arm.operating_state()), t.reading_topic))

    def enable_and_home(self):
        s, arm_name = self.setup, self.setup.arm_name
        state = self.arm.operating_state()
        if state[0] == "FAULT":
            raise self._abort("%s is in FAULT (%s): recover on the console (disable, enable, home), then rerun"
                              % (arm_name, self.arm.errors[-1] if self.arm.errors else "no error text"),
                              EXIT_ROBOT, "arm_state")
        if s.dry_run:
            if state[0] != "ENABLED" or not state[1]:
                raise self._abort("dry run: %s. Fix: enable and home the arm on the dVRK console first (a dry run "
                                  "never commands it), then rerun" % format_arm_state(arm_name, state),
                                  EXIT_BAD_PARAMS, "dry_run_not_ready")
        if state[0] != "ENABLED":
            self.set_status(state="confirm_enable")
            self.confirm("Enable %s? NOTHING MOVES: its motors power on and hold the arm where it stands. "
                         "Answer n or press Ctrl+C to stop here." % arm_name)
            if not self.arm.enable(timeout=10.0):
                self._check_shutdown("the enable")
                raise self._abort("%s did not become ENABLED: %s" % (
                    arm_name, format_arm_state(arm_name, self.arm.operating_state())), EXIT_ROBOT, "arm_state")
        self._watchdog("the enable", homed=False, data=False)
        self.check_kinematics()
        if not self.arm.is_homed():
            self.set_status(state="confirm_home")
            q = self.measured_q()
            self.confirm("Home %s? THE ARM MOVES to the home pose (%s): the insertion goes from %.1f mm to %.1f mm. "
                         "Ctrl+C during the homing sends hold." % (arm_name, format_joints(psm_model.HOME_JP),
                                                                   1e3 * q[2], 1e3 * psm_model.HOME_JP[2]))
            self._watchdog("the homing", homed=False, data=False)
            self.set_status(state="homing")
            self._moving = True
            if not self.arm.home(timeout=s.params["move_timeout"]):
                self._check_shutdown("the homing")
                self._watchdog("the homing", homed=False, data=False)
                raise self._abort("%s did not finish homing: %s" % (
                    arm_name, format_arm_state(arm_name, self.arm.operating_state())), EXIT_ROBOT, "move_failed")
            self._moving = False
        missing = self.arm.wait_for_connections(timeout=s.params["connect_timeout"],
                                                topics=("measured_js", "measured_cp"))
        if missing:
            raise self._abort("%s is ENABLED but publishes no valid %s" % (arm_name, " or ".join(missing)),
                              EXIT_ROBOT, "stale_cp" if missing == ["/%s/measured_cp" % arm_name] else "stale_js")
        self._watchdog("the start-up checks")
        self.say("[localize] %s" % format_arm_state(arm_name, self.arm.operating_state()))

    def check_kinematics(self):
        """Our FK of measured_js against the console's local/measured_cp, before anything moves.

        The arm is enabled and stands still (the dVRK publishes no joint state while disabled);
        a disagreement (another instrument on the console, a kinematics file of its own) stops
        the run with exit 2 and says which and by how much (``robot.kinematics_check``).
        """
        s, arm_name = self.setup, self.setup.arm_name
        missing = self.arm.wait_for_connections(timeout=s.params["connect_timeout"],
                                                topics=("measured_js", "local/measured_cp"))
        if missing:
            raise self._abort("cannot check our kinematics against %s: no %s after %.0f s. Fix: a dVRK 2.x console "
                              "publishes both while ENABLED; check the console" % (
                                  arm_name, " or ".join(missing), s.params["connect_timeout"]),
                              EXIT_BAD_PARAMS, "kinematics")
        samples = []
        for _ in range(KINEMATICS_SAMPLES):
            try:
                pose = self.arm.measured_cp(max_age=s.params["max_cp_age"], local=True)
            except StaleData as exc:
                raise self._abort("cannot check our kinematics: %s" % exc, EXIT_ROBOT, "stale_cp")
            samples.append((self.measured_q(), pose))
            self.transport.sleep(KINEMATICS_SAMPLE_S)
        verdict = compare_with_console(samples, s.kdl.fk_jaw, s.instrument)
        self.kinematics_check = {"instrument": s.instrument, "samples": verdict.samples,
                                 "position_error_mm": 1e3 * verdict.position_error_m,
                                 "rotation_error_deg": math.degrees(verdict.rotation_error_rad), "ok": verdict.ok}
        if not verdict.ok:
            raise self._abort(verdict.diagnosis, EXIT_BAD_PARAMS, "kinematics")
        self.say("[localize] kinematics (%s) agree with %s's local/measured_cp: %.3f mm, %.3f deg over %d samples"
                 % (s.instrument, arm_name, 1e3 * verdict.position_error_m, math.degrees(verdict.rotation_error_rad),
                    verdict.samples))

    def register(self):
        name = self.setup.params["register_param"]
        self.set_status(state="confirm_register")
        self.confirm("Touch registration: put the probe tip on the target now (move the arm by hand with its clutch "
                     "button), then answer y. The node moves nothing here; the tip position is recorded. Answer n "
                     "or press Ctrl+C to stop.")
        tip, _ = self.tip_now()
        self.registered = tip
        self.transport.set_param(name, [float(v) for v in tip])
        self.say("[localize] target registered at %s (PSM base frame), set %s" % (format_vector_mm(tip), name))

    def move_to_start(self):
        s = self.setup
        if s.dry_run:
            self.say("[localize] dry run: no move to the start pose; the controller starts where the arm stands")
            return
        tip, _ = s.kdl.probe_tip_axis(self.measured_q())
        start_tip, _ = s.kdl.probe_tip_axis(s.start_q)
        self.set_status(state="confirm_start_pose")
        self.confirm("Move %s to the start pose (%s) with move_jp? THE ARM MOVES: the probe tip goes from %s to %s "
                     "(%.1f mm away). Ctrl+C during the move sends hold." % (
                         s.arm_name, format_joints(s.start_q), format_vector_mm(tip), format_vector_mm(start_tip),
                         1e3 * np.linalg.norm(start_tip - tip)))
        self.set_status(state="moving_to_start")
        self._move(s.start_q, "the move to the start pose")
        error = np.abs(self.measured_q() - s.start_q)
        tolerance = np.where(np.array(psm_model.JOINT_TYPES) == psm_model.REVOLUTE,
                             psm_model.MOVE_JP_GOAL_TOLERANCE, 0.002)
        if np.any(error > tolerance):
            raise self._abort("the arm stopped %s away from the start pose" % np.round(error, 4).tolist(),
                              EXIT_ROBOT, "move_failed")

    def localize(self):
        """Phase I and Phase II until the controller's stop rule or the step limit: (outcome, reason)."""
        s, t = self.setup, self.transport
        p = s.params
        self.set_status(state="confirm_run")
        if s.dry_run:
            self.confirm("Start the DRY RUN (mode %s)? NOTHING MOVES: %s are computed and their setpoints published "
                         "on %s only. Ctrl+C stops it." % (s.mode, self._steps_text(), t.dry_run_topic))
        else:
            box = self.envelope.cfg
            self.confirm("Start the localisation (mode %s)? THE ARM MOVES ON ITS OWN for %s: the probe tip at most "
                         "%.1f mm per step, inside a box from %.0f mm above to %.0f mm below the start tip and %.0f mm "
                         "to each side (config/safety.yaml). Ctrl+C stops it and holds." % (
                             s.mode, self._steps_text(), 1e3 * box["max_tip_speed_m_s"] / s.rate,
                             1e3 * box["box_above_m"], 1e3 * box["box_below_m"], 1e3 * box["box_side_m"]))
        self._watchdog("the start")
        reading = self.wait_reading(t.now(), "first reading at the start pose")
        q = self.measured_q()
        obs = s.builder.reset(q[None], [reading.cps], **reading_counts(reading))
        self.controller.reset(obs)
        # The run's envelope gets the very box the controller's got at reset.
        self.envelope.set_box(obs.tip[0].numpy().astype(float), obs.axis[0].numpy().astype(float))
        last_cmd = q.copy()
        last_stamp = reading.stamp
        period = 1.0 / s.rate
        servo_period = 1.0 / s.servo_rate
        self.t_loc_start = t.now()
        self.say("[localize] started at the probe tip %s, first reading %.2f cps" % (
            format_vector_mm(obs.tip[0].numpy()), reading.cps))
        self._publish_observation(obs, None)
        outcome, reason = "not_localized", None
        pending = None  # the last observation's log, done while the next decision streams
        vetoes = self._stop_vetoes()
        while True:
            self._watchdog("the localisation")
            t_dec = t.now()
            wall0 = time.perf_counter()
            decision = self.controller.act(obs)
            self.decision_ms.append(1e3 * (time.perf_counter() - wall0))
            self.decision_times.append(t_dec)
            seen = self._stop_vetoes()
            if seen > vetoes:
                vetoes = seen
                self.say("[localize] step %d: the stop was not declared: the audit of the posterior (importance "
                         "draws about the tip) puts the source elsewhere; searching on" % (self.moved + 1))
            if bool(self.controller.refused[0]):
                raise self._abort("the controller's safety envelope refused its command at step %d (the arm holds "
                                  "its last setpoint)" % (self.moved + 1), EXIT_ROBOT, "envelope")
            phase = int(decision.phase[0])
            localized = bool(decision.localized[0])
            done = bool(decision.done[0]) or localized
            q_next, setpoints = self._gate(decision.q_setpoint[0].detach().cpu().numpy().astype(float), last_cmd)
            # Stream this decision's setpoints, timed to end just before the reading that follows.
            probe_t = self.probe_period()
            wanted = last_stamp + period - 0.25 * min(period, probe_t)
            recent = t.reading_stamps()[-10:] or [last_stamp]
            next_reading = next_reading_time(recent, wanted, probe_t)
            fraction = self.envelope.step_fraction(last_cmd, setpoints)
            times = servo_schedule(t.now(), next_reading, s.ticks, servo_period, margin=p["stream_margin"],
                                   min_spacing=p["stream_min_spacing"], rate_fraction=fraction)
            for i, sp in enumerate(setpoints):
                now = t.now()
                if now - times[i] > 0.5 * servo_period:
                    # This process stalled: the rest of the ramp is re-timed from now as a late
                    # decision's would be (squeezed to end before the reading if the envelope's
                    # speeds allow, else at the nominal spacing), never sent in a burst.
                    times[i:] = servo_schedule(now, next_reading, s.ticks - i, servo_period,
                                               margin=p["stream_margin"], min_spacing=p["stream_min_spacing"],
                                               rate_fraction=fraction)
                    self.node_counts["stream_retimed"] += 1
                if not t.sleep_until(times[i]):
                    raise self._abort("shutdown (Ctrl+C) while streaming", EXIT_OPERATOR, "operator")
                self._watchdog("the localisation (servo stream)")
                self._send_setpoint(sp)
                if i == 0 and pending is not None:
                    self._log_step(pending)
                    pending = None
            last_cmd = q_next
            if done:
                outcome = "localized" if localized else "not_localized"
                reason = None if localized else "the %s controller finished without declaring the source found" \
                    % s.mode
                break
            if phase == PHASE_SCAN:
                self.phase1 += 1
            elif phase == PHASE_POLICY:
                self.phase2 += 1
            self.moved += 1
            reading = self.wait_reading(max(times[-1], wanted), "step %d" % self.moved)
            last_stamp = reading.stamp
            obs = s.builder.build(self.measured_q()[None], [reading.cps], **reading_counts(reading))
            pending = LoggedStep(obs, phase, t_dec, wall0, self.decision_ms[-1], self.phase1, self.phase2, self.moved,
                                 last_stamp)
            if self.phase2 >= s.max_phase2 or self.phase1 >= s.max_phase1 or self.moved >= s.max_steps:
                reason = "step limit reached (phase I %d/%d, phase II %d/%d, total %d/%d)" % (
                    self.phase1, s.max_phase1, self.phase2, s.max_phase2, self.moved, s.max_steps)
                break
        if pending is not None:
            self._log_step(pending)
        # Hold: no more setpoints; the arm keeps the last one.
        self.t_loc_end = t.now()
        self.final_tip = self.tip_now()[0]
        self.set_status(state="holding", phase=PHASE_NAMES[PHASE_DONE])
        return outcome, reason

    def _gate(self, q_decision, last_cmd):
        """The last gate of one decision: ``(q_next, setpoints)`` to stream, or RunAborted.

        The decision passes the safety envelope against the joints measured now, and the first of
        its interpolated setpoints must be within the servo-jump limit of them. An arm still
        finishing the previous stream (a Phase I reorient turns the wrist up to ~70 deg in one
        cycle; the arm trails its setpoints by its tracking lag, and measured_js is up to one
        publishing period old) is waited for, up to ``~servo_settle`` s, with nothing sent: the
        arm keeps its last setpoint. An arm that does not come within the limit in that time, whose
        measured joints stop changing, or whose measured_js has gone silent, fails the check. A dry
        run's arm stands still: its stream is checked against the pose it would have, without a wait.
        """
        s, t = self.setup, self.transport
        q_now = self.measured_q()
        start = still_since = t.now()
        waited = False
        while True:
            q_safe, verdict = self.envelope.filter(q_now, q_decision)
            if q_safe is None:
                self.node_counts["node_checked"] += 1
                self.node_counts["node_refused"] += 1
                raise self._abort("the safety envelope refused the command of step %d: %s" % (
                    self.moved + 1, verdict.reason), EXIT_ROBOT, "envelope")
            q_next = q_safe if verdict.status == "clipped" else q_decision
            try:
                setpoints = servo_setpoints(last_cmd, q_next, s.ticks)
                jump = servo_jump_reason(last_cmd if s.dry_run else q_now, setpoints[0], last_cmd)
            except LocalizeError as exc:
                raise self._abort(str(exc), EXIT_ROBOT, "servo_jump")
            if not waited and not s.dry_run:
                self.jump_fraction_max = max(self.jump_fraction_max, servo_jump_fraction(q_now, setpoints[0]))
            if jump is None or s.dry_run or jump[0] != "measured":
                break
            now = t.now()
            received = self.arm.health()["js_received"]
            if now - start >= s.params["servo_settle"] or now - still_since > SETTLE_STILL_S \
                    or received is None or now - received > SETTLE_STILL_S:
                break
            waited = True
            t.sleep(SETTLE_POLL_S)
            self._watchdog("the wait for the arm to follow its setpoint")
            q_prev, q_now = q_now, self.measured_q()
            if np.any(q_now != q_prev):
                still_since = t.now()
        self.node_counts["node_checked"] += 1
        if verdict.status == "clipped":
            self.node_counts["node_clipped"] += 1
        if waited:
            self.node_counts["settle_waits"] += 1
        if jump is not None:
            waited_text = " (after waiting %.0f ms for the arm)" % (1e3 * (t.now() - start)) if waited else ""
            raise self._abort(jump[1] + waited_text, EXIT_ROBOT, "servo_jump")
        return q_next, setpoints

    def retract(self):
        s = self.setup
        if s.retract_m <= 0 or s.dry_run:
            return
        q = self.measured_q()
        goal = retract_pose(s.kdl.probe_pose(q), s.retract_m)
        try:
            q_goal = s.kdl.ik_probe(goal, q)
        except IKError as exc:
            self.say("[localize] no retract: the pose %.0f mm back along the probe axis is not reachable (%s)"
                     % (1e3 * s.retract_m, exc))
            return
        reason = self.envelope.check_setpoint(None, q_goal)
        if reason is not None:
            self.say("[localize] no retract: the safety envelope refuses it (%s)" % reason)
            return
        self.set_status(state="confirm_retract")
        self.confirm("Retract the probe %.1f mm back along its axis with move_jp? THE ARM MOVES: the probe tip goes "
                     "from %s to %s. Ctrl+C during the move sends hold." % (
                         1e3 * s.retract_m, format_vector_mm(goal[:3, 3] + s.retract_m * goal[:3, 2]),
                         format_vector_mm(goal[:3, 3])))
        self.set_status(state="retracting")
        self._move(q_goal, "the retract")
        self.say("[localize] retracted %.0f mm; holding" % (1e3 * s.retract_m))

    # -- per step: log, console, outputs ----------------------------------------------------------
    def _estimate(self, tip, axis):
        c = self.controller
        if not hasattr(c, "has_estimate") or not bool(c.has_estimate[0]):
            return None, None, None, None
        est = c.estimate
        source = est.source[0].detach().cpu().numpy().astype(float)
        angle, distance = estimate_geometry(tip, axis, source)
        return source, angle, distance, float(est.sigma_mm[0])

    def _log_step(self, step):
        s, obs, phase = self.setup, step.obs, step.phase
        tip = obs.tip[0].numpy().astype(float)
        axis = obs.axis[0].numpy().astype(float)
        source, angle, distance, _ = self._estimate(tip, axis)
        raw, filt = float(obs.cps_raw[0]), float(obs.cps_filtered[0])
        q = obs.q[0].numpy().astype(float)
        nan3 = [float("nan")] * 3
        est = source.tolist() if source is not None else nan3
        row = dict(step=step.moved, phase=phase, t_decision=step.t_decision, t_obs=step.t_obs,
                   wall_decision=step.wall_decision, decision_ms=step.decision_ms,
                   tip_x=tip[0], tip_y=tip[1], tip_z=tip[2], axis_x=axis[0], axis_y=axis[1], axis_z=axis[2],
                   cps_raw=raw, cps_filtered=filt, est_x=est[0], est_y=est[1], est_z=est[2],
                   est_angle_deg=float("nan") if angle is None else angle,
                   est_distance_mm=float("nan") if distance is None else distance,
                   localized=int(bool(getattr(self.controller, "localized", torch.zeros(1))[0])),
                   counts=float("nan") if obs.counts is None else float(obs.counts[0]),
                   dwell_s=float("nan") if obs.dwell_s is None else float(obs.dwell_s[0]),
                   posterior_r95_mm=self._posterior_radius())
        row.update({"q%d" % i: q[i] for i in range(6)})
        self.steps.append(**row)
        self.markers.add_step(tip, axis, raw, phase == PHASE_SCAN)
        if phase == PHASE_SCAN:
            k, of = step.phase1, self.caps[0]
        else:
            k, of = step.phase2, self.caps[1]
        # The mode may name its phases (the Bayesian search is no policy).
        name = getattr(self.controller, "phase_names", PHASE_NAMES).get(phase, str(phase))
        if step.moved % s.params["print_every"] == 0:
            self.say(format_step_line(name, k, of, raw, filt, angle, distance))
        self.set_status(state="running", phase=name, step=k, of=of, total=step.moved)
        self._publish_observation(obs, source)

    def _stop_vetoes(self):
        """How often the Bayesian stop's audit has kept the arm from declaring (0 for other modes)."""
        vetoes = getattr(self.controller, "vetoes", None)
        return 0 if vetoes is None else int(vetoes[0])

    def _posterior_radius(self):
        """The Bayesian posterior's 95 % radius (mm) now, NaN for a mode without a posterior."""
        post = getattr(self.controller, "posterior", None)
        return float("nan") if post is None else float(post.radius(0.95)[0])

    def _posterior_points(self):
        """(points (k, 3) m, weights (k,)) of the posterior's most probable particles, or None."""
        if getattr(self.controller, "posterior", None) is None:
            return None
        summary = self.controller.summary(0, points=POSTERIOR_MARKER_POINTS)
        return np.asarray(summary["points_m"]), np.asarray(summary["weights"])

    def _publish_observation(self, obs, source):
        t = self.transport
        t.publish_cps(float(obs.cps_raw[0]), float(obs.cps_filtered[0]))
        if source is not None:
            t.publish_estimate([float(v) for v in source])
        t.publish_markers(self.markers.markers(obs.tip[0].numpy().astype(float), obs.axis[0].numpy().astype(float),
                                               source, self._posterior_points()))

    # -- the whole run ----------------------------------------------------------------------------
    def run(self):
        t = self.transport
        self.t_start = t.now()
        code, outcome, reason, kind, t_abort = EXIT_ROBOT, "aborted", "the run did not start", "internal", None
        try:
            outcome, reason = self.body()
            code = EXIT_LOCALIZED if outcome == "localized" else EXIT_NOT_LOCALIZED
            kind = None
        except RunAborted as exc:
            outcome, reason, code, kind = "aborted", exc.reason, exc.code, exc.kind
            t_abort = exc.t if exc.t is not None else t.now()
        except KeyboardInterrupt:
            outcome, reason, code, kind, t_abort = "aborted", "Ctrl+C", EXIT_OPERATOR, "operator", t.now()
        except CommandsDisabled as exc:  # a dry run tried to command the arm: a bug, refused by the arm client
            outcome, reason, code, kind, t_abort = "aborted", str(exc), EXIT_ROBOT, "internal", t.now()
            t.log_error(reason)
        except Exception as exc:  # never leave a run without its record
            outcome, reason, code, kind, t_abort = ("aborted", "internal error: %s: %s" % (type(exc).__name__, exc),
                                                    EXIT_ROBOT, "internal", t.now())
            t.log_error(reason)
        if outcome == "aborted":
            self._hold_after_abort(kind)
            if self.setup.dry_run:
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
        if outcome != "aborted" and not t.is_shutdown():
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
        t.close_bag()
        return code

    def body(self):
        """The run between its set-up and its record: (outcome, reason); RunAborted on any doubt."""
        self.check_connections()
        self.enable_and_home()
        if self.setup.params["register_target"]:
            self.register()
        self.move_to_start()
        return self.localize()

    def _hold_at_shutdown(self):
        """The shutdown hook: a move_jp in progress is held while the arm can still be commanded."""
        if self._moving and not self.setup.dry_run and not self._hold_sent:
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
        if not self._moving or self.setup.dry_run or kind != "operator":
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

    def finish(self, outcome, reason, kind=None, t_abort=None):
        """Write the record (steps.csv, summary.json, report.png); returns the summary."""
        s, t = self.setup, self.transport
        if self.final_tip is None and len(self.steps):
            d = self.steps.arrays()
            self.final_tip = np.array([d["tip_x"][-1], d["tip_y"][-1], d["tip_z"][-1]])
        source, sigma = None, None
        if hasattr(self.controller, "has_estimate") and bool(self.controller.has_estimate[0]):
            source = self.controller.estimate.source[0].detach().cpu().numpy().astype(float).tolist()
            sigma = float(self.controller.estimate.sigma_mm[0])
            sigma = sigma if math.isfinite(sigma) else None
        files = {"steps": "steps.csv" if self.step_record else None,
                 "report": "report.png" if self.step_record else None, "bag": self.bag_file}
        now = t.now()
        dms = np.asarray(self.decision_ms, dtype=float)
        safety = dict(self.node_counts)
        safety["jump_fraction_max"] = round(self.jump_fraction_max, 4)
        safety.update({"controller_%s" % k: int(v) for k, v in self.controller.envelope.counts.items()})
        if s.dry_run:
            safety["dry_run_setpoints"] = self.dry_setpoints
        rejected = self.arm.rejection_counts()
        rejected["rejected_readings"] = t.rejected_readings()
        summary = make_summary(
            mode=s.mode, outcome=outcome, abort_reason=reason,
            abort_kind=kind if outcome == "aborted" else None, t_abort=t_abort if outcome == "aborted" else None,
            t_last_command=self.arm.t_last_motion, dry_run=s.dry_run,
            phase1_steps=self.phase1, phase2_steps=self.phase2,
            steps=self.moved, final_tip_position=None if self.final_tip is None else list(self.final_tip),
            estimated_target=source, estimate_sigma_mm=sigma, duration_s=max(now - self.t_start, 0.0),
            localization_duration_s=None if self.t_loc_start is None else
            max((self.t_loc_end if self.t_loc_end is not None else now) - self.t_loc_start, 0.0),
            wall_duration_s=t.wall_time() - self.wall_start, started_at=self.started_at, arm=s.arm_name,
            frame_id=s.frame, rate_hz=s.rate, servo_rate_hz=s.servo_rate, use_sim_time=t.use_sim_time,
            config_path=s.config_path, config_sha256=file_sha256(s.config_path),
            controller_config=s.config,
            policy_path=s.policy_path, policy_sha256=file_sha256(s.policy_path) if s.policy_path else None,
            start_joints=s.start_q.tolist(),
            registered_target=None if self.registered is None else list(self.registered),
            cycle_period=period_stats(self.decision_times),
            decision_time=None if dms.size == 0 else {"mean": float(dms.mean()), "p99": float(np.percentile(dms, 99)),
                                                       "max": float(dms.max())},
            safety=safety, rejected_js=rejected, kinematics_check=self.kinematics_check,
            probe_config_path=s.probe_config, probe_config_sha256=file_sha256(s.probe_config), instrument=s.instrument,
            files=files)
        write_summary(self.record_dir, summary)
        if self.step_record:
            self.steps.write_csv(os.path.join(self.record_dir, "steps.csv"))
            try:
                rounds = self.controller.scanner.rounds(0) if hasattr(self.controller, "scanner") else []
                write_report(os.path.join(self.record_dir, "report.png"), self.steps.arrays(), rounds, summary)
            except Exception as exc:  # a plot must never hide the summary
                t.log_warning("report.png not written: %s" % exc)
        fields = dict(state=outcome, phase=PHASE_NAMES[PHASE_DONE], total=self.moved, record=self.record_dir)
        if outcome != "localized":
            fields.update(reason=reason)
        if outcome == "aborted":
            fields.update(abort_kind=kind, t_abort=t_abort)
        self.set_status(**fields)
        return summary


def reading_counts(reading):
    """The reading's raw counts and dwell for the Observation (the Bayesian modes' exact
    likelihood), where the probe gives them: a reading without a positive dwell carries none, nor
    does one of 0 counts at a positive rate (a probe that reports only a rate; as calibration.py)."""
    dwell, counts = reading.dwell_s, reading.counts
    if dwell is None or counts is None or not (dwell > 0) or (counts == 0 and reading.cps > 0):
        return {}
    return {"counts": [float(reading.counts)], "dwell_s": [float(dwell)]}


def step_caps(setup, controller):
    """(phase I cap, phase II cap, total cap) in control steps: the protocol's caps (config/episodes.yaml,
    ~max_steps) and the controller's own (scan mode's step cap, a policy mode's Phase II cap); 0
    for a phase the mode does not run (scan has no Phase II, drl no Phase I). A mode judged by
    probe time (``budgeted``: the Bayesian ones) has one budget that either phase may use."""
    s = setup
    if getattr(controller, "budgeted", False):
        total = min(s.max_steps, controller.section["max_steps"])
        return (total if controller.use_scan else 0), total, total
    cap1 = min(s.max_phase1, s.max_steps, getattr(controller, "max_steps", None) or s.max_steps)
    if getattr(controller, "use_scan", True) is False:
        cap1 = 0
    cap2 = 0
    if hasattr(controller, "max_phase2_steps"):
        cap2 = min(s.max_phase2, s.max_steps, controller.max_phase2_steps)
    return cap1, cap2, min(s.max_steps, cap1 + cap2)


def run_localization(private, use_sim_time, clock_step, make_transport, startup_failed=None, say=_print,
                     input_fn=None, console=None, read=read_params, run_class=LocalizeRun,
                     name="hybrid_localize"):
    """The node from its private parameters to its exit code.

    ``private``: the private parameters (a dict); ``clock_step``: the simulated clock's step (s).
    ``make_transport(setup)`` gives the run's ``Transport``. Bad parameters or files: one line on
    stderr naming the problem and its fix, ``startup_failed(message)`` (the ROS edge publishes
    the status), exit 2, before any transport is made. Ctrl+C during start-up: exit 3.
    ``read``/``run_class``/``name``: another run on the same flow (the probe calibration).
    """
    transport = None
    try:
        params = read(private, use_sim_time, float(clock_step))
        started = time.monotonic()
        setup = RunSetup(params)
        transport = make_transport(setup)
        run = run_class(setup, transport, say=say, input_fn=input_fn, console=console,
                        setup_s=time.monotonic() - started)
    except (StartupError, ParamError, ValueError, OSError) as exc:
        # ConfigError, PolicyError, ControllerError... name the file and key
        if transport is not None:
            transport.close_bag()
        message = startup_message(exc)
        sys.stderr.write("%s: cannot start: %s\n" % (name, message))
        sys.stderr.flush()
        if startup_failed is not None:
            startup_failed(message)
        return EXIT_BAD_PARAMS
    except KeyboardInterrupt:
        if transport is not None:
            transport.close_bag()
        sys.stderr.write("%s: Ctrl+C during start-up; nothing was commanded\n" % name)
        return EXIT_OPERATOR
    try:
        return run.run()
    finally:
        transport.close_bag()
