"""A deterministic ``Transport`` for tests: a fake clock, the pure mock arm and a simulated probe.

``FakeTransport`` runs a whole localisation (``localize_run.LocalizeRun``) without ROS, in
seconds, and the same way every time:

- **the clock** stands still while the run computes and moves only when the run waits (its
  ``sleep``, ``sleep_until`` and ``wait_reading``, and the arm's waits): it then jumps from one
  event to the next (ROS time and wall time are the same fake clock);
- **the arm** is ``FakeArm``: ``robot.mock_psm.MockPsm`` (the state machine and joint model of
  the ROS mock PSM) stepped at ``mock_rate`` on that clock, behind the same client behaviour
  as ``ros.arm_client.ArmClient`` (measured_js validated as it arrives, busy-then-idle waits,
  the guard before each servo_jp, no commands at all in a dry run);
- **the probe** is ``probe.simulated_probe.SimulatedProbe`` reading at ``probe_rate`` from the
  arm's jaw pose (measured_cp), as ``gamma_probe_sim.py`` does;
- **faults** are injected with ``inject`` (the ROS mock's and probe's fault kinds), at a time
  (``at``) or when a condition on the run holds (``when``: its status, the commands sent...);
- **the operator** is ``ScriptedOperator`` (answers, "n", Ctrl+C as KeyboardInterrupt, Ctrl+D
  as EOFError) on the run's console, remote answers (``answer``), or ``ctrl_c`` (a shutdown:
  the run's shutdown hooks, then ``is_shutdown``).

Everything the run published is kept (``statuses``, ``cps``, ``estimates``, ``markers``,
``dry_setpoints``, ``params``, ``bag``), and the arm keeps what it was sent (``FakeArm.commands``).
"""
import numpy as np

from .. import config, paths
from ..probe.counting_noise import NoiseModel
from ..probe.probe_model import ProbeParams
from ..probe.simulated_probe import SimulatedProbe
from ..robot import psm_model
from ..robot.joint_model import JOINT_MODEL_SCHEMA, ServoJointModel
from ..robot.kinematics import PsmKinematics
from ..robot.mock_psm import MockPsm
from ..robot.operating_state import ERROR, OPERATING_STATE, WARNING
from .transport import Arm, CommandRefused, CommandsDisabled, MoveHandle, Reading, ReadingInbox, StaleData, Transport
from .watchdog import JointStateValidator

#: What ``FakeTransport.inject`` does, by kind (the ROS mock's ``~fault/inject`` and the probe's).
FAULTS = {
    "stop_publishing": "measured_js and measured_cp go silent",
    "stop_measured_cp": "measured_cp goes silent, measured_js goes on",
    "fault": "the arm goes to FAULT with an error text",
    "error_text": "an error text on /<arm>/error, the arm stays ENABLED",
    "unhome": "the arm is unhomed (as from the console)",
    "nan": "one measured_js sample with NaN positions",
    "nan_persist": "every measured_js sample has NaN positions",
    "wrong_names": "measured_js carries joint names that are not the PSM's",
    "time_backwards": "measured_js stamps run backwards",
    "repeat_stamps": "every measured_js state is sent twice, the repeat restamped 0.4 us earlier or later "
                     "(the dVRK bridge publishing its latest state)",
    "repeat_only": "measured_js repeats its last state for ever (the arm's state no longer updates)",
    "probe_stop": "no more probe readings",
    "probe_nan": "one probe reading with a NaN rate",
    "resume": "clear every injected fault except FAULT",
}


class ScriptedOperator:
    """The operator's console from a script: each prompt takes the next item; a string is the
    line typed ("y", "n"...), an exception (class or instance) is raised (KeyboardInterrupt for
    Ctrl+C, EOFError for Ctrl+D). After the script: end of input (Ctrl+D)."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.prompts = []

    def __call__(self, prompt):
        self.prompts.append(prompt)
        answer = self.answers.pop(0) if self.answers else EOFError
        if isinstance(answer, BaseException) or (isinstance(answer, type) and issubclass(answer, BaseException)):
            raise answer
        return answer


class FakeMoveHandle(MoveHandle):
    def __init__(self, arm, generation):
        self._arm = arm
        self._generation = generation

    def wait(self, timeout=10.0):
        return self._arm.wait_busy_then_idle(self._generation, timeout)


class FakeArm(Arm):
    """The mock PSM behind ArmClient's behaviour, on the fake clock (see the module docstring).

    ``present=False``: an arm namespace with no console (nothing ever answers).
    """

    def __init__(self, world, arm_name, joint_model, initial_jp, commands=True, guard=None, present=True):
        self.world = world
        self.name = arm_name
        self.present = present
        self.commands_enabled = bool(commands)
        self.guard = guard
        self.mock = MockPsm(arm_name, joint_model, initial_jp, world.t)
        self.errors, self.warnings = [], []
        self.text_counts = {"warning": 0, "error": 0}
        self.js_validator = JointStateValidator()
        self.rejected_cp = 0
        self.js = None            # (q in the dVRK order, arrival time) of the last accepted measured_js
        self.cp_received = None   # arrival time of the last measured_cp
        self.cp_q = None          # the (true) joints of that measured_cp
        self._states = []         # (arrival index, state, is_homed, is_busy, arrival time)
        self.last_servo_setpoint = None
        self.t_last_motion = self.t_last_state_command = None
        self.sent = {"servo_jp": 0, "move_jp": 0, "state_command": 0, "hold": 0}
        self.commands = []        # (time, command, payload) of everything sent to the mock
        self.faults = set()
        self._nan_once = False
        self._backwards_stamp = None
        self._published = None    # (names, positions, stamp) of the last measured_js sent
        self._repeats = 0
        self._events(self.mock.startup_events)

    # -- the mock's side ------------------------------------------------------------------------
    def _events(self, events):
        if not self.present:
            return
        for kind, payload, _ in events:
            if kind == OPERATING_STATE:
                self._states.append((len(self._states), payload.state, payload.is_homed, payload.is_busy,
                                     self.world.t))
            elif kind in (ERROR, WARNING):
                (self.errors if kind == ERROR else self.warnings).append(payload)
                self.text_counts[kind] += 1

    def tick(self, t):
        """One tick of the mock: the joint model, then measured_js and measured_cp as they arrive."""
        self._events(self.mock.tick(t))
        if not (self.present and self.mock.publishing) or "stop_publishing" in self.faults:
            return
        names, positions, stamp = list(psm_model.JOINT_NAMES), self.mock.position, t
        if self._nan_once or "nan_persist" in self.faults:
            positions = np.full(6, np.nan)
            self._nan_once = False
        if "wrong_names" in self.faults:
            names = ["joint_%d" % i for i in range(6)]
        if "time_backwards" in self.faults:
            self._backwards_stamp = (t if self._backwards_stamp is None else self._backwards_stamp) - self.world.tick_s
            stamp = self._backwards_stamp
        if "repeat_only" in self.faults and self._published is not None:
            # The bridge keeps sending its last state: the arm's state no longer updates.
            self._receive(*self._repeat())
        else:
            self._published = (names, positions, stamp)
            self._receive(names, positions, stamp)
            if "repeat_stamps" in self.faults:
                # The bridge publishes the same state twice, restamped within rounding either way.
                self._receive(*self._repeat())
        if "stop_measured_cp" not in self.faults:
            self.cp_received, self.cp_q = t, self.mock.position

    def _repeat(self):
        names, positions, stamp = self._published
        self._repeats += 1
        return names, positions, stamp + (0.4e-6 if self._repeats % 2 else -0.4e-6)

    def _receive(self, names, positions, stamp):
        q, _ = self.js_validator.check(names, positions, stamp)
        if q is not None:  # rejected samples and repeats never become the latest
            self.js = (q, self.world.t)

    def inject(self, kind):
        t = self.world.t
        if kind == "resume":
            self.faults.clear()
            self._backwards_stamp = None
        elif kind == "fault":
            self._events(self.mock.inject_fault("fault injected by the test", t))
        elif kind == "error_text":
            self._events([(ERROR, "%s: an error injected by the test" % self.name, t)])
        elif kind == "unhome":
            self._events(self.mock.command("unhome", t))
        elif kind == "nan":
            self._nan_once = True
        else:
            self.faults.add(kind)

    def _send(self, name, payload=None):
        self.sent[name] += 1
        self.commands.append((self.world.t, name, payload))

    def _publisher(self, name):
        if not self.commands_enabled:
            raise CommandsDisabled("%s: %s refused: this client was made with commands disabled (dry run)"
                                   % (self.name, name))

    # -- waits (ArmClient's, on the fake clock) -------------------------------------------------
    def _wait(self, predicate, timeout, fail=None):
        if predicate():
            return True
        self.world.advance(self.world.t + timeout,
                           stop=lambda: predicate() or self.world.is_shutdown() or (fail is not None and fail()))
        return predicate()

    def _failed_since(self, generation, states=("FAULT",)):
        return lambda: any(s[1] in states for s in self._states if s[0] >= generation)

    def wait_busy_then_idle(self, generation, timeout):
        def arrived():
            seen_busy = False
            for s in self._states:
                if s[0] < generation:
                    continue
                if s[3]:
                    seen_busy = True
                elif seen_busy:
                    return True
            return False

        return self._wait(arrived, timeout, fail=self._failed_since(generation, ("FAULT", "DISABLED", "PAUSED")))

    def wait_for_connections(self, timeout=5.0, topics=("operating_state",)):
        def missing():
            out = []
            for topic in topics:
                if topic == "operating_state":
                    if not self._states:
                        out.append("/%s/operating_state" % self.name)
                elif (topic == "measured_js" and self.js is None) or \
                        (topic in ("measured_cp", "local/measured_cp") and self.cp_received is None):
                    out.append("/%s/%s" % (self.name, topic))
            return out

        self.world.advance(self.world.t + timeout, stop=lambda: not missing() or self.world.is_shutdown())
        return missing()

    # -- the Arm interface ------------------------------------------------------------------------
    def operating_state(self):
        return None if not self._states else tuple(self._states[-1][1:4])

    def is_homed(self):
        s = self.operating_state()
        return s is not None and s[1]

    def health(self):
        v = self.js_validator
        return {"state": self.operating_state(), "js_received": None if self.js is None else self.js[1],
                "cp_received": self.cp_received, "js_consecutive": v.consecutive, "js_rejection": v.last_rejection}

    def text_mark(self):
        return dict(self.text_counts)

    def texts_since(self, mark):
        out = []
        for kind, store in (("error", self.errors), ("warning", self.warnings)):
            n = min(self.text_counts[kind] - mark.get(kind, 0), len(store))
            out.append(list(store[len(store) - n:]) if n > 0 else [])
        return tuple(out)

    def text_subscribers_connected(self):
        return self.present

    def rejection_counts(self):
        out = dict(self.js_validator.counts)
        out["rejected_cp"] = self.rejected_cp
        out["accepted_js"] = self.js_validator.accepted
        out["repeated_js"] = self.js_validator.repeats
        return out

    def _command(self, name):
        self._publisher("state_command")
        generation = len(self._states)
        self._send("state_command", name)
        self.t_last_state_command = self.world.t
        if self.present:
            self._events(self.mock.command(name, self.world.t))
        return generation

    def enable(self, timeout=5.0):
        generation = self._command("enable")
        return self._wait(lambda: bool(self._states) and self._states[-1][1] == "ENABLED", timeout,
                          fail=self._failed_since(generation))

    def home(self, timeout=10.0, settle=0.15):
        state = self.operating_state()
        if state is not None and state[0] == "ENABLED" and state[1] and not state[2]:
            self._command("home")
            return True
        generation = self._command("home")

        def settled():
            after = [s for s in self._states if s[0] >= generation]
            if not after or not any(s[3] for s in after):
                return False
            last = self._states[-1]
            return last[1] == "ENABLED" and last[2] and not last[3] and self.world.t - last[4] >= settle

        return self._wait(settled, timeout, fail=self._failed_since(generation, ("FAULT", "DISABLED", "PAUSED")))

    def move_jp(self, q):
        self._publisher("move_jp")
        q = np.asarray(q, dtype=float).reshape(-1)
        generation = len(self._states)
        self._send("move_jp", q.copy())
        if self.present:
            self._events(self.mock.move_jp(q, self.world.t))
        self.t_last_motion = self.world.t
        self.last_servo_setpoint = None
        return FakeMoveHandle(self, generation)

    def servo_jp(self, q):
        self._publisher("servo_jp")
        q = np.asarray(q, dtype=float).reshape(-1)
        if self.guard is not None:
            reason = self.guard(self.last_servo_setpoint, q)
            if reason is not None:
                raise CommandRefused(reason)
        self._send("servo_jp", q.copy())
        if self.present:
            self._events(self.mock.servo_jp(q, self.world.t))
        self.t_last_motion = self.world.t
        self.last_servo_setpoint = q

    def hold(self):
        self._publisher("hold")
        self._send("hold")
        if self.present:
            self._events(self.mock.hold(self.world.t))

    def measured_cp(self, max_age=None, local=False):
        """The console's jaw-tip pose (4, 4) from its own kinematics (no base frame: ``local`` or not)."""
        if self.cp_received is None:
            raise StaleData("no measured_cp received from /%s yet" % self.name)
        age = self.world.t - self.cp_received
        if max_age is not None and age > max_age:
            raise StaleData("/%s/measured_cp is %.3f s old (accepting %.3f s)" % (self.name, age, max_age))
        return self.world.kinematics.fk_jaw(self.cp_q)

    def measured_jp(self, max_age=None):
        try:
            if self.js is None:
                raise StaleData("no measured_js received from /%s yet" % self.name)
            age = self.world.t - self.js[1]
            if max_age is not None and age > max_age:
                raise StaleData("/%s/measured_js is %.3f s old (accepting %.3f s)" % (self.name, age, max_age))
        except StaleData as exc:
            v = self.js_validator
            if v.last_rejection is not None and v.consecutive > 0:
                raise StaleData("%s; the %d samples since were rejected: %s" % (exc, v.consecutive,
                                                                                 v.last_rejection[1]))
            raise
        return self.js[0].copy()


class FakeTransport(Transport):
    """The run's world on a fake clock; see the module docstring.

    ``target``: the simulated source (m, base frame); ``guard``/``commands``: as ArmClient's (the
    safety envelope's ``check_setpoint``; False in a dry run); ``arm_state``: "disabled" (as a
    console starts), "enabled" or "homed" (ready for a dry run); ``arm_present`` /
    ``probe_present``: whether the arm answers and the probe topic has a publisher; ``noise``:
    the simulated probe's noise kind (default config/probe.yaml's), ``seed`` its seed;
    ``joint_model``: values that replace config/mock_psm.yaml's servo tracking (e.g. a slower arm,
    ``{"bandwidth_hz": 4.0}``).
    """

    def __init__(self, target, arm_name="PSM1", guard=None, commands=True, arm_state="disabled",
                 arm_present=True, probe_present=True, mock_rate=100.0, probe_rate=10.0, probe_phase_s=0.005,
                 noise=None, seed=0, initial_jp=None, start_time=1000.0, reading_topic="/gamma_probe/reading",
                 instrument=psm_model.DEFAULT_INSTRUMENT, probe_params=None, joint_model=None):
        self.t = float(start_time)
        self.t0 = self.t
        self.tick_s = 1.0 / mock_rate
        self.probe_s = 1.0 / probe_rate
        self.probe_phase_s = probe_phase_s
        self._ticks = 0
        self._readings = 0
        self._shutdown = False
        self._hooks = []
        self._actions = []    # (time, action) to run at that time
        self._triggers = []   # [predicate, action] to run once predicate(self) holds
        self.reading_topic = reading_topic
        self.confirm_topic = "/hybrid_localize/confirm"
        self.dry_run_topic = "/hybrid_localize/dry_run/servo_jp"
        self.target = np.asarray(target, dtype=float)
        self.probe_present = probe_present
        self.probe_faults = set()
        self._probe_nan_once = False
        section = config.load_config(paths.config_file("mock_psm.yaml"),
                                     {"joint_model": JOINT_MODEL_SCHEMA})["joint_model"]
        joint_model = ServoJointModel.from_config(dict(section, **dict(joint_model or {}, dt=self.tick_s)))
        self._arm = FakeArm(self, arm_name, joint_model, [0.0] * 6 if initial_jp is None else initial_jp,
                            commands=commands, guard=guard, present=arm_present)
        # The console's kinematics: its measured_cp and the probe's true pose follow its instrument.
        self.kinematics = PsmKinematics.from_config(instrument=instrument)
        base = NoiseModel.from_config()
        # The simulated probe: config/probe.yaml's, or a probe of other parameters (``probe_params``).
        self.probe = SimulatedProbe(self.kinematics.probe_transform,
                                    ProbeParams.from_config() if probe_params is None else probe_params,
                                    NoiseModel(noise or base.kind, dwell_s=self.probe_s, sigma_abs=base.sigma_abs,
                                               sigma_rel=base.sigma_rel), seed=seed)
        self.inbox = ReadingInbox()
        self.answers = []
        self.statuses, self.cps, self.estimates, self.markers, self.dry_setpoints = [], [], [], [], []
        self.params, self.warnings_logged, self.errors_logged = {}, [], []
        self.bag, self.bag_path, self.bag_closed = None, None, False
        self.connected = False
        if arm_state in ("enabled", "homed"):
            self._arm._events(self._arm.mock.command("enable", self.t))
        if arm_state == "homed":
            self._arm._events(self._arm.mock.command("home", self.t))
            self.advance(self.t + 5.0, stop=lambda: self._arm.operating_state()[1:] == (True, False))
            self.advance(self.t + 1.0)  # the joints settle on the home pose
        self._arm.commands.clear()

    # -- the fake world ---------------------------------------------------------------------------
    @property
    def fake_arm(self):
        """The arm (also before ``connect``)."""
        return self._arm

    @property
    def status(self):
        """The last status the run published ({} before the first)."""
        return self.statuses[-1][1] if self.statuses else {}

    def at(self, t, action):
        """Run ``action()`` at fake time ``t`` (s)."""
        self._actions.append((float(t), action))
        self._actions.sort(key=lambda item: item[0])

    def when(self, predicate, action):
        """Run ``action()`` once, as soon as ``predicate(self)`` holds (checked at every event and
        status)."""
        self._triggers.append([predicate, action])

    def inject(self, kind):
        """One of ``FAULTS``, now."""
        if kind not in FAULTS:
            raise ValueError("unknown fault %r; known: %s" % (kind, ", ".join(FAULTS)))
        if kind == "probe_stop":
            self.probe_faults.add(kind)
        elif kind == "probe_nan":
            self._probe_nan_once = True
        else:
            if kind == "resume":
                self.probe_faults.clear()
            self._arm.inject(kind)

    def answer(self, yes):
        """A remote answer on ~confirm."""
        self.answers.append(bool(yes))

    def ctrl_c(self):
        """Ctrl+C on the node: its shutdown hooks run (the arm can still be commanded), then it
        is shut down."""
        if not self._shutdown:
            for hook in self._hooks:
                hook()
            self._shutdown = True

    def _check_triggers(self):
        for trigger in list(self._triggers):
            if trigger in self._triggers and trigger[0](self):
                self._triggers.remove(trigger)
                trigger[1]()

    def _next_tick(self):
        return self.t0 + (self._ticks + 1) * self.tick_s

    def _next_reading(self):
        return self.t0 + self.probe_phase_s + (self._readings + 1) * self.probe_s

    def advance(self, until, stop=None):
        """Move the clock to ``until``, running every mock tick, probe reading and timed action
        due on the way; stop early, at an event, once ``stop()`` holds. Returns ``stop()``'s value."""
        while True:
            self._check_triggers()
            if stop is not None and stop():
                return True
            tick, reading = self._next_tick(), self._next_reading()
            action = self._actions[0][0] if self._actions else float("inf")
            t_next = min(tick, reading, action)
            if t_next > until:
                self.t = max(self.t, until)
                self._check_triggers()
                return bool(stop is not None and stop())
            self.t = max(self.t, t_next)
            if action == t_next:
                self._actions.pop(0)[1]()
            elif tick == t_next:
                self._ticks += 1
                self._arm.tick(self.t)
            else:
                self._readings += 1
                self._read_probe()

    def _read_probe(self):
        arm = self._arm
        fresh = arm.cp_received is not None and self.t - arm.cp_received <= 0.5
        if "probe_stop" in self.probe_faults or not fresh or not self.probe_present:
            return
        cps, counts, _ = self.probe.read(self.kinematics.fk_jaw(arm.cp_q), self.target)
        if self._probe_nan_once:
            cps, self._probe_nan_once = float("nan"), False
        reading = Reading(self.t, cps, counts, self.probe.noise.dwell_s)
        self._record(self.reading_topic, reading)
        self.inbox.put(reading)

    def _record(self, topic, message):
        if self.bag is not None and not self.bag_closed:
            self.bag.append((self.t, topic, message))

    # -- the Transport interface ------------------------------------------------------------------
    def connect(self):
        self.connected = True
        self.arm = self._arm

    def now(self):
        return self.t

    def wall_time(self):
        return self.t

    def sleep(self, seconds):
        self.advance(self.t + max(seconds, 0.0))

    def sleep_until(self, t):
        self.advance(t)  # a wall-clock ROS sleep is not cut short by a shutdown
        return True

    def is_shutdown(self):
        return self._shutdown

    def on_shutdown(self, callback):
        self._hooks.append(callback)

    def probe_has_publisher(self):
        return self.probe_present

    def latest_reading(self):
        return self.inbox.latest()

    def wait_reading(self, index, timeout):
        self.advance(self.t + timeout, stop=lambda: (self.inbox.latest() or (0,))[0] > index)

    def reading_stamps(self):
        return self.inbox.stamps()

    def rejected_readings(self):
        return self.inbox.rejected

    def take_answer(self):
        return self.answers.pop(0) if self.answers else None

    def publish_status(self, status):
        self.statuses.append((self.t, dict(status)))
        self._record("~status", dict(status))
        self._check_triggers()

    def publish_cps(self, raw, filtered):
        self.cps.append((self.t, raw, filtered))
        self._record("~cps_raw", raw)
        self._record("~cps_filtered", filtered)

    def publish_estimate(self, source):
        self.estimates.append((self.t, list(source)))
        self._record("~estimated_source", list(source))

    def publish_markers(self, markers):
        self.markers.append(list(markers))

    def publish_dry_setpoint(self, q):
        self.dry_setpoints.append((self.t, np.asarray(q, dtype=float).copy()))
        self._record(self.dry_run_topic, list(q))

    def set_param(self, name, value):
        self.params[name] = value

    def open_bag(self, path):
        self.bag_path, self.bag = path, []

    def close_bag(self):
        self.bag_closed = True

    def log_warning(self, text):
        self.warnings_logged.append(text)

    def log_error(self, text):
        self.errors_logged.append(text)
