"""The run's link to the world: a small transport interface, and the pieces both sides share.

The run loop (``localize_run.LocalizeRun``) never imports rospy. Everything it needs from the
outside goes through a ``Transport`` (the way crtk_python_client keeps rospy behind its ``ral``
layer): ``ros/localize_node.RosTransport`` is the real one, ``fake_transport.FakeTransport`` a
deterministic one for tests (a fake clock, the pure mock arm, a simulated probe).

A transport gives the run

- **time**: ROS time (``now``) and wall time (``wall_time``), ``sleep`` (wall seconds, for the
  run's polling loops) and ``sleep_until`` (a ROS time), shutdown (``is_shutdown``,
  ``on_shutdown``). Every blocking wait of the run is one of ``sleep``, ``sleep_until``,
  ``wait_reading`` or a wait of the arm (``Arm``): a transport that runs its own clock knows
  from these calls when the run is idle;
- **the arm**: ``arm``, an ``Arm`` (what the run uses of ``ros.arm_client.ArmClient``);
- **the probe**: readings (``Reading``: stamp, cps, counts, dwell_s) in a ``ReadingInbox``,
  whether the reading topic has a publisher;
- **the operator's remote answer** (``~confirm``) where the run has no console;
- **the outputs**: the status, the CPS raw/filtered, the estimated source, the markers (plain
  ``markers.MarkerSpec``), the dry run's setpoints, a parameter (the registered target);
- **the record's bag**: ``open_bag`` in the record folder; from then on everything the
  transport publishes or receives for the run is recorded, until ``close_bag``.
"""
import abc
import collections
import math
import threading

#: One probe reading: ``stamp`` (ROS time, s) at the end of a dwell window of ``dwell_s`` s,
#: in which ``counts`` counts gave ``cps``.
Reading = collections.namedtuple("Reading", "stamp cps counts dwell_s")
#: A reading with its place in the order of arrival (1, 2, ...): ``index`` tells a new one.
Received = collections.namedtuple("Received", "index reading")


class StaleData(RuntimeError):
    """A measurement is missing or older than the caller accepts."""


class CommandsDisabled(RuntimeError):
    """A command was asked of an arm client made without commands (a dry run): nothing was sent."""


class CommandRefused(RuntimeError):
    """The client's guard refused a setpoint: nothing was sent. ``reason`` says why."""

    def __init__(self, reason):
        super().__init__(reason)
        self.reason = reason


class MoveHandle(abc.ABC):
    """What ``Arm.move_jp`` returns."""

    @abc.abstractmethod
    def wait(self, timeout=10.0):
        """Block until the arm reported busy, then idle (True); False on timeout, FAULT, shutdown."""


class Arm(abc.ABC):
    """One arm, as the run uses it (``ros.arm_client.ArmClient`` is the real one).

    Attributes: ``errors`` (the error texts received, oldest first), ``t_last_motion`` and
    ``t_last_state_command`` (ROS time of the last servo_jp/move_jp and state_command sent, or
    None). Timeouts are wall-clock seconds. The commands raise ``CommandsDisabled`` on a client
    made without commands; ``servo_jp`` raises ``CommandRefused`` when the client's guard (the
    safety envelope) refuses the setpoint.
    """

    errors = ()
    t_last_motion = None
    t_last_state_command = None

    @abc.abstractmethod
    def operating_state(self):
        """(state, is_homed, is_busy) of the last operating_state, or None."""

    @abc.abstractmethod
    def is_homed(self):
        """Whether the last operating_state says homed."""

    @abc.abstractmethod
    def health(self):
        """What the watchdog needs, read at once: a dict of ``state`` (as operating_state),
        ``js_received`` / ``cp_received`` (ROS arrival time of the last accepted measured_js /
        measured_cp, or None), ``js_consecutive`` and ``js_rejection`` (the joint-state
        validator's ``consecutive`` and ``last_rejection``)."""

    @abc.abstractmethod
    def text_mark(self):
        """A mark for ``texts_since``: how many error and warning texts arrived so far."""

    @abc.abstractmethod
    def texts_since(self, mark):
        """(errors, warnings): the texts that arrived after ``mark``."""

    @abc.abstractmethod
    def text_subscribers_connected(self):
        """Whether the error and warning texts are being received (their topics have a publisher)."""

    @abc.abstractmethod
    def rejection_counts(self):
        """measured_js samples rejected by reason, ``rejected_cp`` and ``accepted_js``: a dict."""

    @abc.abstractmethod
    def wait_for_connections(self, timeout=5.0, topics=("operating_state",)):
        """Wait until ``topics`` of the arm answer (and the commands are connected); the names
        of those still missing (empty: all there)."""

    @abc.abstractmethod
    def enable(self, timeout=5.0):
        """Ask for ENABLED and wait for it; False on timeout or FAULT."""

    @abc.abstractmethod
    def home(self, timeout=10.0):
        """Home and wait until homed and idle after the homing move; False on timeout or a fault."""

    @abc.abstractmethod
    def move_jp(self, q):
        """Start an interpolated joint move to ``q`` (6,); a ``MoveHandle``."""

    @abc.abstractmethod
    def servo_jp(self, q):
        """Send one direct joint setpoint ``q`` (6,), after the guard."""

    @abc.abstractmethod
    def hold(self):
        """Ask the arm to stop where it is (CRTK ``hold``: ends a running move_jp)."""

    @abc.abstractmethod
    def measured_cp(self, max_age=None, local=False):
        """The console's jaw-tip pose (4, 4) of the last measured_cp (``local``: local/measured_cp,
        the kinematic chain from the RCM without the arm's base frame); ``StaleData`` when there is
        none or it arrived more than ``max_age`` s ago."""

    @abc.abstractmethod
    def measured_jp(self, max_age=None):
        """Joint positions (6,) of the last accepted measured_js; ``StaleData`` when there is
        none or it arrived more than ``max_age`` s ago (saying why, with the last rejection)."""


class ReadingInbox:
    """The probe readings as they arrive (from any thread): the latest, the recent stamps.

    ``put`` ignores a reading whose cps is not a finite number >= 0 (it is never fed to the
    filter: the stream goes stale instead) and counts it in ``rejected``.
    """

    #: Stamps kept for the period and the next reading's prediction.
    STAMPS = 20

    def __init__(self, wait=None):
        self._cond = threading.Condition()
        # wait(cond, timeout) with cond held, as Condition.wait: a transport whose time is not the
        # wall clock's (a lockstep bench) waits on its own clock.
        self._wait = wait if wait is not None else (lambda cond, timeout: cond.wait(timeout))
        self._latest = None
        self._count = 0
        self._stamps = []
        self.rejected = 0

    def put(self, reading):
        """Take one reading; False when it was rejected."""
        with self._cond:
            if not (math.isfinite(reading.cps) and reading.cps >= 0.0):
                self.rejected += 1
                return False
            self._count += 1
            self._latest = Received(self._count, reading)
            self._stamps.append(reading.stamp)
            del self._stamps[:-self.STAMPS]
            self._cond.notify_all()
            return True

    def latest(self):
        """The last reading taken, as ``Received``, or None."""
        with self._cond:
            return self._latest

    def stamps(self):
        """Stamps of the last readings taken (at most ``STAMPS``), oldest first."""
        with self._cond:
            return list(self._stamps)

    def wait_newer(self, index, timeout):
        """Block until a reading after ``index`` is there, at most ``timeout`` s (wall clock, or
        the clock of the ``wait`` given)."""
        with self._cond:
            if self._count <= index:
                self._wait(self._cond, timeout)


class Transport(abc.ABC):
    """What the run needs from the outside world; see the module docstring.

    Attributes: ``arm`` (an ``Arm``, once ``connect`` returned), ``use_sim_time``, and the
    names the run's messages quote: ``reading_topic``, ``confirm_topic``, ``dry_run_topic``.
    """

    arm = None
    use_sim_time = False
    reading_topic = "/gamma_probe/reading"
    confirm_topic = "~confirm"
    dry_run_topic = "~dry_run/servo_jp"

    @abc.abstractmethod
    def connect(self):
        """Make the arm client, the subscriptions and the publishers (after ``open_bag``: the
        bag then records everything from the first message)."""

    # -- time -----------------------------------------------------------------------------------
    @abc.abstractmethod
    def now(self):
        """ROS time (s)."""

    @abc.abstractmethod
    def wall_time(self):
        """Wall-clock time (s) for the run's wall-clock deadlines (a transport whose waits do not
        run on the wall clock, as a lockstep bench's, gives its own clock's time)."""

    @abc.abstractmethod
    def sleep(self, seconds):
        """Sleep ``seconds`` of wall-clock time (a polling loop's pause; of ``wall_time``'s clock)."""

    @abc.abstractmethod
    def sleep_until(self, t):
        """Sleep until ROS time ``t``; False when a shutdown cut the sleep short."""

    @abc.abstractmethod
    def is_shutdown(self):
        """Whether the run must stop (Ctrl+C, a shutdown request)."""

    @abc.abstractmethod
    def on_shutdown(self, callback):
        """Have ``callback()`` called at a shutdown, while the arm can still be commanded."""

    # -- the probe ------------------------------------------------------------------------------
    @abc.abstractmethod
    def probe_has_publisher(self):
        """Whether someone publishes on the reading topic."""

    @abc.abstractmethod
    def latest_reading(self):
        """The last probe reading taken, as ``Received``, or None."""

    @abc.abstractmethod
    def wait_reading(self, index, timeout):
        """Block until a reading after ``index`` arrived, at most ``timeout`` s (wall clock)."""

    @abc.abstractmethod
    def reading_stamps(self):
        """Stamps of the last readings taken, oldest first."""

    @abc.abstractmethod
    def rejected_readings(self):
        """How many readings were ignored (non-finite or negative cps)."""

    # -- the operator ---------------------------------------------------------------------------
    @abc.abstractmethod
    def take_answer(self):
        """A pending remote answer (True yes, False no), taken, or None."""

    # -- outputs --------------------------------------------------------------------------------
    @abc.abstractmethod
    def publish_status(self, status):
        """The run's status, a dict of JSON values (``~status``)."""

    @abc.abstractmethod
    def publish_cps(self, raw, filtered):
        """The CPS of the last observation, raw and Kalman-filtered."""

    @abc.abstractmethod
    def publish_estimate(self, source):
        """The estimated source (x, y, z) in the arm's base frame (m)."""

    @abc.abstractmethod
    def publish_markers(self, markers):
        """The markers to show (a list of ``markers.MarkerSpec``)."""

    @abc.abstractmethod
    def publish_dry_setpoint(self, q):
        """A dry run's setpoint (6,), in place of a servo_jp."""

    @abc.abstractmethod
    def set_param(self, name, value):
        """Set a parameter (the registered target for the simulated probe)."""

    # -- the record's bag -----------------------------------------------------------------------
    @abc.abstractmethod
    def open_bag(self, path):
        """Start recording into the bag file ``path``."""

    @abc.abstractmethod
    def close_bag(self):
        """Stop recording and close the bag (may be called again)."""

    # -- logs -----------------------------------------------------------------------------------
    @abc.abstractmethod
    def log_warning(self, text):
        """A warning for the log (not the operator's console)."""

    @abc.abstractmethod
    def log_error(self, text):
        """An error for the log."""
