"""A simulated clock: ``/clock`` paced on the wall clock, or in lockstep with its participants.

``rosrun dvrk_radioguide sim_clock.py _speed:=3`` with ``/use_sim_time`` true makes every node
of the stack (mock PSM, simulated probe, localisation node) run on simulated time.

Paced (default): simulated time advances by ``~step`` seconds per message, at ``speed``
simulated seconds per wall second. If the machine cannot keep up, the clock does not run ahead
of the wall pacing: it lags and catches up without skipping simulated time. What happens in one
step then depends on how fast the nodes run: a slow machine makes late decisions.

Lockstep (``~lockstep:=true``, ``sim_stack.launch lockstep:=true``): time advances when every
participant (``dvrk_radioguide.ros.lockstep``: the mock PSM, the simulated probe, the
localisation node and the test nodes) has done its step and every message between them has been
delivered, as fast as they go (``~max_speed`` caps it; 0: no cap). The results then do not depend
on the machine's load. The module's docstring says what is and is not guaranteed. With
``~expect`` (participant names, e.g. "/mock_psm /gamma_probe_sim /my_test") time stands still at
``~start`` until all of them have joined (or ``~expect_timeout`` wall seconds passed, with a
warning), so that a bench starts at the same simulated time whenever each process comes up;
without it the clock ticks at ``~speed`` until a participant joins. A participant that does not answer for
``~participant_timeout`` wall seconds, or whose process ended, is dropped with a warning (listed
on the latched ``/lockstep/participants``); messages between participants that stay undelivered
for ``~lost_timeout`` s (a full queue dropped them) are written off with a warning.

Parameters: ``~speed`` (simulated s per wall s, default 1), ``~step`` (simulated s per tick,
default 0.005: the 100 Hz loops of the mock and the node see 5 ms resolution), ``~start`` (the
first simulated time, s, default 100; not 0, which rospy takes for "no clock yet"),
``~lockstep`` (false), ``~max_speed`` (0), ``~participant_timeout`` (60 s), ``~lost_timeout`` (10 s),
``~expect`` (none), ``~expect_timeout`` (120 s).
The clock never reads ROS time itself.
"""
import json
import os
import threading
import time

import rospy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from . import lockstep as ls
from .stack_dump import dump_stacks_on_sigusr1


class SimClock(object):
    def __init__(self, speed=1.0, step=0.005, start=100.0):
        for name, value in (("~speed", speed), ("~step", step), ("~start", start)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError("%s must be a number > 0, got %r" % (name, value))
        self.speed, self.step, self.start = float(speed), float(step), float(start)
        self.pub = rospy.Publisher("/clock", Clock, queue_size=10)

    def spin(self):
        wall0 = time.time()
        k = 0
        msg = Clock()
        while not rospy.core.is_shutdown():
            sim = self.start + k * self.step
            msg.clock = rospy.Time.from_sec(sim)
            self.pub.publish(msg)
            k += 1
            delay = wall0 + k * self.step / self.speed - time.time()
            if delay > 0:
                time.sleep(delay)


class LockstepClock(object):
    """The lockstep clock: ``Schedule`` plus its topics, timeouts and pacing."""

    def __init__(self, speed=1.0, step=0.005, start=100.0, max_speed=0.0, participant_timeout=60.0,
                 lost_timeout=10.0, expect=(), expect_timeout=120.0):
        for name, value in (("~speed", speed), ("~step", step), ("~start", start),
                            ("~participant_timeout", participant_timeout), ("~lost_timeout", lost_timeout)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError("%s must be a number > 0, got %r" % (name, value))
        if not (isinstance(max_speed, (int, float)) and max_speed >= 0):
            raise ValueError("~max_speed must be a number >= 0 (0: no cap), got %r" % (max_speed,))
        self.speed, self.step, self.start = float(speed), float(step), float(start)
        self.max_speed = float(max_speed)
        self.expect = set(expect)
        self.expect_deadline = time.time() + float(expect_timeout)
        self.participant_timeout, self.lost_timeout = float(participant_timeout), float(lost_timeout)
        self.schedule = ls.Schedule(ls.to_ns(start), ls.to_ns(step))
        self.lock = threading.RLock()
        self.dropped = []        # {"name", "reason", "t"}
        self.written_off = 0     # messages given up as lost
        self.turns = 0
        self.turn_wall = time.time()   # when the current turn was published
        self.last_ack_wall = time.time()
        self.pace = None         # (wall, sim ns) the pacing counts from
        self.published_tick = None
        self.reported = None     # the turn whose wait was last reported
        self.pending_since = {}  # name -> wall time the clock began to wait for it
        self.in_flight_since = None
        rospy.set_param(ls.ENABLED_PARAM, True)
        self.pub_clock = ls._make_publisher("/clock", Clock, latch=True)
        self.pub_go = ls._make_publisher(ls.GO_TOPIC, String, latch=True)   # to all: a change of who takes part
        self.pub_own = {}   # name -> its own turn topic: a turn goes to those it concerns only
        self.pub_who = rospy.Publisher(ls.PARTICIPANTS_TOPIC, String, queue_size=10, latch=True)
        self.sub = rospy.Subscriber(ls.ACK_TOPIC, String, self._on_ack, queue_size=1000, tcp_nodelay=True)
        trace = os.environ.get("DVRK_LOCKSTEP_TRACE")
        self.trace = open(trace, "w") if trace else None  # every turn and answer, for debugging

    # -- publishing -----------------------------------------------------------------------------
    def _publish_turn(self, again=False):
        s = self.schedule
        t_ns = s.time_ns()
        if s.k != self.published_tick:
            self.pub_clock.publish(Clock(clock=rospy.Time(nsecs=t_ns)))
            self.published_tick = s.k
        due = s.due_now()
        data = String(json.dumps({"k": s.k, "p": s.p, "r": s.r, "t": t_ns, "v": s.version, "names": s.names,
                                  "due": due}, separators=(",", ":")))
        if again or not s.acks or not self.pub_own:
            self.pub_go.publish(data)
        else:
            # Those whose turn it is, and in a settle round those that asked for it; the others
            # need not hear of it (their last answer stands until their turn).
            for name in set(due) | set(s.settling()):
                pub = self.pub_own.get(name)
                if pub is not None:
                    pub.publish(data)
        if self.trace:
            self.trace.write("G %.6f %s\n" % (time.time(), data.data))
        if not again:
            self.turns += 1
            self.turn_wall = time.time()

    def _publish_who(self):
        self.pub_who.publish(String(json.dumps({"names": self.schedule.names, "dropped": self.dropped,
                                                "written_off": self.written_off})))

    def _membership_changed(self):
        """Tell everyone at once (the current turn again, with the new names): each participant
        reports its counts with the participants only, so a newcomer's must be in them."""
        self._publish_who()
        self._publish_turn(again=True)

    def _advance(self, turn):
        """Publish ``turn``, no faster than ``~max_speed`` (or ``~speed`` with no participant)."""
        cap = self.max_speed if self.schedule.acks else self.speed
        t_ns = self.schedule.time_ns(turn[0])
        if cap > 0:
            if self.pace is None or self.pace[2] != cap:
                self.pace = (time.time(), self.schedule.time_ns(), cap)
            delay = self.pace[0] + (t_ns - self.pace[1]) * 1e-9 / cap - time.time()
            if delay > 0:
                time.sleep(delay)
        else:
            self.pace = None
        self.schedule.advance(turn)
        self._publish_turn()

    def _waiting_for_expected(self):
        """Whether time must still stand still for an expected participant."""
        if not self.expect:
            return False
        missing = self.expect - set(self.schedule.acks)
        if not missing:
            self.expect = set()
            return False
        if time.time() > self.expect_deadline:
            rospy.logwarn("sim_clock: %s did not join the lockstep within ~expect_timeout: time runs without"
                          % ", ".join(sorted(missing)))
            self.expect = set()
            return False
        return True

    def _maybe_advance(self):
        s = self.schedule
        if s.acks and s.quiescent() and not self._waiting_for_expected():
            turn = s.next_turn()
            if s.r + 1 == ls.MAX_ROUNDS and turn == (s.k, s.p, s.r + 1):
                rospy.logwarn("sim_clock: t = %.3f s (phase %d): %d settle rounds, the last one asked by %s; the "
                              "next turn comes after one more" % (
                                  s.time_ns() * 1e-9, s.p, ls.MAX_ROUNDS,
                                  ", ".join(n for n, a in s.acks.items() if s._settle_round(a) == s.r)))
            self._advance(turn)

    # -- acknowledgements ---------------------------------------------------------------------
    def _on_ack(self, msg):
        try:
            ack = json.loads(msg.data)
            name = ack["n"]
        except (ValueError, KeyError, TypeError):
            rospy.logwarn_throttle(5.0, "sim_clock: a malformed lockstep acknowledgement: %r" % msg.data[:200])
            return
        with self.lock:
            self.last_ack_wall = time.time()
            if self.trace:
                self.trace.write("A %.6f %s\n" % (self.last_ack_wall, msg.data))
            s = self.schedule
            if ack.get("bye"):
                if name in s.acks:
                    s.leave(name)
                    self._unpublish(name)
                    rospy.loginfo("sim_clock: %s left the lockstep" % name)
                    self._membership_changed()
            else:
                if name not in s.acks:
                    s.join(name)
                    self.pub_own[name] = ls._make_publisher(ls.GO_TOPIC + name, String, latch=True)
                    rospy.loginfo("sim_clock: %s joined the lockstep at t = %.3f s" % (name, s.time_ns() * 1e-9))
                    self._membership_changed()
                s.ack(name, ack)
            self._maybe_advance()

    # -- timeouts -------------------------------------------------------------------------------
    def _alive(self, name):
        """Whether ``name`` still has an open connection on the acknowledgement topic."""
        impl = getattr(self.sub, "impl", None)
        for c in list(getattr(impl, "connections", None) or ()):
            if getattr(c, "callerid_pub", None) == name and getattr(c, "socket", None) is not None \
                    and not getattr(c, "done", False):
                return True
        return False

    def _unpublish(self, name):
        pub = self.pub_own.pop(name, None)
        if pub is not None:
            pub.unregister()

    def _drop(self, name, reason):
        self.schedule.leave(name)
        self._unpublish(name)
        t = self.schedule.time_ns() * 1e-9
        self.dropped.append({"name": name, "reason": reason, "t": t})
        rospy.logwarn("sim_clock: dropped %s from the lockstep at t = %.3f s: %s" % (name, t, reason))
        self._membership_changed()

    def _check(self):
        with self.lock:
            s = self.schedule
            now = time.time()
            if not s.acks:
                if not self._waiting_for_expected():
                    self._advance((s.k + 1, 0, 0))
                return
            waited = now - self.turn_wall
            pending = s.pending()
            # Each participant's wait counts from when the clock began to wait for it.
            self.pending_since = {n: self.pending_since.get(n, now) for n in pending}
            in_flight = s.in_flight() if not pending else {}
            self.in_flight_since = (self.in_flight_since or now) if in_flight else None
            if waited > 5.0 and self.reported != (s.k, s.p):
                self.reported = (s.k, s.p)
                rospy.logwarn("sim_clock: t = %.3f s (phase %d) waits for %.0f s (wall) on %s" % (
                    s.time_ns() * 1e-9, s.p, waited, ", ".join(pending) if pending else "messages in flight: %s" % (
                        ", ".join("%s -> %s: %+d" % v for v in in_flight.values()))))
            for name in pending:
                held = now - self.pending_since[name]
                if held > 1.0 and not self._alive(name):
                    self._drop(name, "its process ended without leaving (no connection)")
                elif held > self.participant_timeout:
                    self._drop(name, "no acknowledgement for %.0f s (wall): it waits on something that needs "
                                     "simulated time while it holds the clock" % held)
            if in_flight and now - self.in_flight_since > self.lost_timeout:
                lost = s.forgive()
                self.in_flight_since = None
                self.written_off += sum(max(d, 0) for _, _, d in lost.values())
                rospy.logwarn("sim_clock: written off as lost after %.0f s: %s" % (
                    self.lost_timeout, ", ".join("%s -> %s: %+d" % v for v in lost.values())))
                self._publish_who()
            self._maybe_advance()

    def spin(self):
        with self.lock:
            self._publish_turn()
            self._publish_who()
        report = time.time()
        sim0, wall0, turns0 = self.schedule.time_ns(), time.time(), self.turns
        while not rospy.core.is_shutdown():
            time.sleep(self.step / self.speed if not self.schedule.acks else 0.05)
            self._check()
            if time.time() - report > 30.0:
                with self.lock:
                    sim, turns = self.schedule.time_ns(), self.turns
                wall = time.time()
                rospy.loginfo("sim_clock: lockstep %.1f simulated s in %.1f wall s (%.2f x), %d turns (%.0f per "
                              "wall s), participants %s" % (
                                  (sim - sim0) * 1e-9, wall - wall0, (sim - sim0) * 1e-9 / max(wall - wall0, 1e-9),
                                  turns - turns0, (turns - turns0) / max(wall - wall0, 1e-9),
                                  ", ".join(self.schedule.names)))
                report, sim0, wall0, turns0 = wall, sim, wall, turns


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node("sim_clock")
    lockstep = bool(rospy.get_param("~lockstep", False))
    try:
        common = (float(rospy.get_param("~speed", 1.0)), float(rospy.get_param("~step", 0.005)),
                  float(rospy.get_param("~start", 100.0)))
        if lockstep:
            expect = rospy.get_param("~expect", "")
            if isinstance(expect, str):
                expect = expect.replace(",", " ").split()
            node = LockstepClock(*common, max_speed=float(rospy.get_param("~max_speed", 0.0)),
                                 participant_timeout=float(rospy.get_param("~participant_timeout", 60.0)),
                                 lost_timeout=float(rospy.get_param("~lost_timeout", 10.0)),
                                 expect=[rospy.names.resolve_name(str(n)) for n in expect],
                                 expect_timeout=float(rospy.get_param("~expect_timeout", 120.0)))
        else:
            node = SimClock(*common)
    except ValueError as exc:
        rospy.logfatal("sim_clock: %s" % exc)
        raise SystemExit(2)
    if lockstep:
        rospy.loginfo("sim_clock: lockstep, %g s ticks%s", node.step,
                      ", at most %g x real time" % node.max_speed if node.max_speed > 0 else "")
    else:
        rospy.loginfo("sim_clock: /clock at %g x real time, %g s steps", node.speed, node.step)
    node.spin()
