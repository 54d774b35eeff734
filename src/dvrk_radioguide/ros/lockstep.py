"""Lockstep simulated time: ``/clock`` advances only when every participant has done its step.

A bench on simulated time (``sim_clock.py _lockstep:=true``, ``sim_stack.launch lockstep:=true``)
whose results must not depend on how busy the machine is. The clock publishes a *turn*
``(tick k, phase p)``; every registered participant acknowledges it once it is idle; only then,
and once every message one participant published to another has been delivered, does the
clock publish the next turn. A participant is idle when it blocks in one of this module's waits:

- ``sleep_until(t)``: until ROS time ``t``;
- ``wait(cond, timeout)``: a poll point of a loop that waits for messages (and ROS-time
  deadlines); it returns at the participant's next turn, or at once when a message from another
  participant arrives during the participant's own phase, so the caller re-checks its condition.

Phases order the work inside one tick: ``PHYSICS`` (the mock PSM steps its joint model and
publishes its state), then ``SENSORS`` (the simulated probe reads the pose just published), then
``CONTROL`` (the localisation node, which sees both), then ``OBSERVERS`` (test nodes and
evaluation scripts, which see what the node did in the tick, and whose reactions, a fault
injected, reach the others from the next tick on). The clock skips turns in
which no participant is due, so time moves in jumps of whole ticks (``~step``, 5 ms) from one
due turn to the next.

What the scheme guarantees (the clock checks it; ``Schedule`` holds the rules):

1. No participant runs while another one's turn of an earlier (tick, phase) is unfinished: a turn
   starts only when every participant has acknowledged the previous one.
2. Every message a participant published to another participant before its acknowledgement has
   been delivered (its subscriber callbacks returned) before the next turn starts: each
   participant counts, per TCP connection, what it sent and what it received (the counts travel
   in the acknowledgements), and the clock waits until they agree. A message therefore arrives at
   the ROS time of the tick it was published at.
3. A participant in ``wait`` re-checks its condition after every such delivery that happens in its
   own phase, and at every one of its turns; it acknowledges only after a check that found nothing
   to do. So it reacts in the turn in which what it waits for arrived, never a tick later because
   the machine was slow.

What it does not guarantee:

- the order of two participants of the same phase that run in the same turn (the node and a
  test node), nor of messages that reach one subscriber from two senders in one turn;
- anything about processes that are not participants (``rostopic``, RViz, a wall-clock rostest
  node): their messages are not waited for, and they see time jump;
- wall-clock waits: a participant that blocks on the wall clock (``time.sleep``, a
  ``Condition.wait`` of its own) holds the clock for as long (simulated time stands still), which
  is harmless for waits on connections or on callbacks of another node, and a deadlock for waits
  on anything that needs time to pass, until the clock's ``~participant_timeout`` (wall seconds)
  drops the participant with a logged warning. A participant whose process ended is dropped at
  once. Drops are listed on ``/lockstep/participants``; the rostests check that there are none.

Costs: one acknowledgement (a short JSON string) per participant per turn, one more after each
message a participant receives outside its turn; ``scripts/bench_lockstep.py`` prints the speed.

Without lockstep (the real dVRK, wall time, or the paced ``sim_clock.py``) every function here
behaves exactly like the wall-clock code it replaces: ``sleep_until`` is ``rospy.sleep``,
``wait`` is ``Condition.wait`` (or ``time.sleep``), ``now`` is ``time.time``.

A process takes part by calling ``join()`` right after ``rospy.init_node`` and before it makes
any publisher or subscriber (the counts must cover every message of its connections).
"""
import json
import socket
import threading
import time
import warnings

import rosgraph
import rospy
from rosgraph_msgs.msg import Clock
from rospy import topics
from std_msgs.msg import String

PHYSICS, SENSORS, CONTROL, OBSERVERS = 0, 1, 2, 3
#: Settle rounds of one turn at most: an exchange that goes on for longer (a participant that
#: answers every message with another) moves on to the next turn, with a warning.
MAX_ROUNDS = 20
ENABLED_PARAM = "/lockstep/enabled"
GO_TOPIC = "/lockstep/go"
ACK_TOPIC = "/lockstep/ack"
PARTICIPANTS_TOPIC = "/lockstep/participants"


# -- the clock's bookkeeping (pure: no ROS, tested in test/test_lockstep.py) --------------------
class Schedule(object):
    """Participants, their latest acknowledgements, and the next turn.

    A turn is ``(k, p)`` (tick k, phase p), run in rounds ``r`` = 0, 1, ...: a participant that
    waits in its own phase for an answer to what it just sent asks for a *settle* round, which
    the clock runs, once everything is delivered, if anything was sent in the round that ends.

    An acknowledgement is a dict: ``k``, ``p``, ``r`` (the turn and round it answers), ``v`` (the
    membership it answers: each join or leave makes a new one, which every participant must
    answer, since what it reports depends on who takes part), ``due`` (``[t_ns, phase]``: its next
    turn is the first after the one it answers at or after ROS time ``t_ns``, in ``phase``),
    ``settle`` (``[k, p, r]``: it wants to re-check after round r of turn (k, p); or None), ``pull``
    and ``w`` (a poll that received something from another participant wants its next own phase
    after the turn in which the clock learns of it, which is the turn of the delivery, since the
    clock waits for that answer; ``w`` numbers the participant's waits), ``tx`` / ``rx``
    (``[[connection, peer, count], ...]``: messages sent to / received from other participants,
    per connection), ``busy`` (true for the join: not idle yet).
    """

    def __init__(self, start_ns, step_ns):
        if step_ns <= 0:
            raise ValueError("the tick must be > 0 ns")
        self.start_ns, self.step_ns = int(start_ns), int(step_ns)
        self.k, self.p, self.r = 0, 0, 0
        self.acks = {}        # name -> latest acknowledgement
        # (connection, sender, receiver) -> sent - received accepted as lost (a full queue, a
        # connection one side lost and the other still lists). A connection is its two ends
        # ("host:port>host:port", ``_conn_key``), which a later connection could reuse.
        self.forgiven = {}
        self.version = 0      # of the membership
        self.round_sent = 0   # messages sent between participants when the round began

    def time_ns(self, k=None):
        return self.start_ns + (self.k if k is None else k) * self.step_ns

    @property
    def names(self):
        return sorted(self.acks)

    def join(self, name):
        self._forget(name)
        self.acks[name] = {"k": None, "p": None, "r": None, "due": None, "tx": [], "rx": [], "busy": True}
        self.version += 1

    def leave(self, name):
        self._forget(name)
        if self.acks.pop(name, None) is not None:
            self.version += 1

    def _forget(self, name):
        # A participant that joins again (a node started anew under the same name) counts its
        # connections from 0: what was lost to its former self is no longer in its counts.
        self.forgiven = {c: n for c, n in self.forgiven.items() if name not in (c[1], c[2])}

    def ack(self, name, ack):
        """Store ``ack`` if ``name`` is a participant; False otherwise (ignored)."""
        if name not in self.acks:
            return False
        if ack.get("pull") and ack.get("due"):
            phase = int(ack["due"][1])
            pulled = (self.k, phase) if phase > self.p else (self.k + 1, phase)
            previous = self.acks[name]
            if previous.get("w") == ack.get("w") and previous.get("_pulled") is not None:
                pulled = min(pulled, previous["_pulled"])
            ack["_pulled"] = pulled
        self.acks[name] = ack
        return True

    def due_turn(self, ack):
        """The turn ``ack`` asks for: the first one after the turn it answers, at or after its
        ``due`` time, in its phase; None while it is busy."""
        due = ack.get("due")
        if ack.get("busy") or not due or ack.get("k") is None:
            return None
        k, p = int(ack["k"]), int(ack["p"])
        t_ns, phase = int(due[0]), int(due[1])
        if t_ns <= self.time_ns(k) and phase > p:
            turn = (k, phase)
        else:
            turn = (max(k + 1, -(-(t_ns - self.start_ns) // self.step_ns)), phase)
        pulled = ack.get("_pulled")
        return turn if pulled is None else min(turn, pulled)

    def due_now(self):
        """Participants whose turn the current one is (the clock names them in the turn: it maps
        the due times and pulls, so participants and clock cannot disagree)."""
        now = (self.k, self.p)
        return sorted(n for n, a in self.acks.items() if self.due_turn(a) is not None and self.due_turn(a) <= now)

    def settling(self):
        """Participants that asked for a settle round before the current one (in a settle round:
        those it is for)."""
        return sorted(n for n, a in self.acks.items()
                      if self.r > 0 and self._settle_round(a) is not None and self._settle_round(a) < self.r)

    def _settle_round(self, a):
        """The round of the current turn after which ``a`` wants to re-check, or None."""
        settle = a.get("settle")
        if settle is None or (int(settle[0]), int(settle[1])) != (self.k, self.p):
            return None
        return int(settle[2])

    def pending(self):
        """Participants the current round waits for: busy ones, idle ones whose turn has come, those
        that asked for this settle round and have not re-checked, and those that have not answered
        the current membership. (An idle participant's acknowledgement otherwise stands until its
        turn: it need not answer the turns before, which keeps the traffic down.)"""
        now = (self.k, self.p)
        out = []
        for name, a in self.acks.items():
            turn = self.due_turn(a)
            settle = self._settle_round(a)
            if turn is None or turn <= now or a.get("v") != self.version or (settle is not None and settle < self.r):
                out.append(name)
        return sorted(out)

    def sent(self):
        """Messages sent between participants so far, as reported."""
        return sum(n for name, a in self.acks.items() for _, peer, n in a.get("tx") or () if peer in self.acks)

    def in_flight(self):
        """``{connection: (sender, receiver, sent - received)}`` between participants, where the
        difference is not what was forgiven: messages not yet delivered, or a count not yet
        reported."""
        sent, received = {}, {}
        for name, a in self.acks.items():
            for conn, peer, n in a.get("tx") or ():
                sent[conn] = (name, peer, n)
            for conn, peer, n in a.get("rx") or ():
                received[conn] = (peer, name, n)
        out = {}
        for conn in set(sent) | set(received):
            src, dst, _ = sent.get(conn) or received.get(conn)
            if src not in self.acks or dst not in self.acks:
                continue
            diff = (sent[conn][2] if conn in sent else 0) - (received[conn][2] if conn in received else 0)
            if diff != self.forgiven.get((conn, src, dst), 0):
                out[conn] = (src, dst, diff)
        return out

    def quiescent(self):
        return not self.pending() and not self.in_flight()

    def forgive(self):
        """Accept what is in flight now as lost (returns it): a message dropped by a full queue
        would otherwise hold the clock for ever."""
        lost = self.in_flight()
        for conn, (src, dst, diff) in lost.items():
            self.forgiven[(conn, src, dst)] = diff
        return lost

    def next_turn(self):
        """What comes after the current round, everything being delivered: ``(k, p, r)``. Another
        round of the same turn if a participant asked to re-check after this one and something
        was sent in it; else the earliest turn a participant asks for (the next tick's phase 0
        when none asks)."""
        if self.r < MAX_ROUNDS and self.sent() != self.round_sent and \
                any(self._settle_round(a) == self.r for a in self.acks.values()):
            return (self.k, self.p, self.r + 1)
        turns = [t for t in (self.due_turn(a) for a in self.acks.values()) if t is not None]
        k, p = min(turns) if turns else (self.k + 1, 0)
        return (k, p, 0)

    def advance(self, turn):
        k, p, r = (int(v) for v in turn) if len(turn) == 3 else (int(turn[0]), int(turn[1]), 0)
        if (k, p, r) <= (self.k, self.p, self.r):
            raise ValueError("turn %s is not after %s" % ((k, p, r), (self.k, self.p, self.r)))
        self.k, self.p, self.r = k, p, r
        self.round_sent = self.sent()


def to_ns(t):
    """Seconds (float) to whole nanoseconds, rounding the float's error away."""
    return int(round(float(t) * 1e9))


def grid_after(now_ns, period_ns):
    """The first multiple of ``period_ns`` after ``now_ns``: a loop's next wake-up on a grid of
    absolute simulated time, so that loops keep the same phase to each other whenever they start."""
    return (int(now_ns) // int(period_ns) + 1) * int(period_ns)


# -- a process's side ---------------------------------------------------------------------------
class _Wall(object):
    """Not a participant: the wall-clock (or paced simulated) behaviour, unchanged."""

    active = False
    name = None
    phase = CONTROL

    def sleep_until(self, t):

        remaining = t - rospy.get_rostime().to_sec()
        if remaining > 0:
            rospy.sleep(remaining)

    def sleep_until_ns(self, t_ns):
        self.sleep_until(t_ns * 1e-9)

    def wait(self, cond=None, timeout=0.01):
        if cond is None:
            time.sleep(timeout)
        else:
            cond.wait(timeout)

    def now(self):
        return time.time()

    def arrival(self, stamp):
        return time.time()

    def participants(self):
        return ()

    def leave(self):
        pass


class _Turn(object):
    __slots__ = ("k", "p", "r", "t", "v", "names", "due")

    def __init__(self, k, p, r, t, v, names, due):
        self.k, self.p, self.r, self.t, self.v, self.names, self.due = k, p, r, t, v, names, due

    def key(self):
        return (self.k, self.p, self.r, self.v)


class Participant(object):
    """This process's part in the lockstep (one per process: ``join()`` makes it)."""

    active = True

    def __init__(self, name, phase):

        self._rospy = rospy
        self._String = String
        self.name, self.phase = name, int(phase)
        self._cv = threading.Condition(threading.RLock())
        self._incoming = None   # the latest turn received
        self._turn = None       # the latest turn taken into account (its /clock has arrived)
        self._names = frozenset()
        self._membership = 0    # membership changes seen (a poll in its own phase re-checks on one)
        self._deliveries = 0    # messages received from participants so far ...
        self._deliveries_seen = 0   # ... when the last wait returned
        self._wait_id = 0
        self._sent = 0          # messages sent to participants so far ...
        self._sent_seen = 0     # ... when the last wait returned
        self._waiting = None    # None: busy; else the wait in progress (dict)
        self._tx, self._rx = {}, {}   # connection -> [peer, count]
        self._last_ack = None
        self._acked_v = None    # the membership and pull of the last answer sent
        self._acked_pull = None
        self._left = False
        self._settled = None    # the subscriptions and membership whose connections were last settled
        self._pub = _make_publisher(ACK_TOPIC, String)
        # The clock's turns: on the shared topic when who takes part changes (and latched, for a
        # newcomer), on this participant's own topic when a turn concerns it.
        self._subs = [rospy.Subscriber(GO_TOPIC, String, self._on_go, queue_size=10, tcp_nodelay=True),
                      rospy.Subscriber(GO_TOPIC + name, String, self._on_go, queue_size=10, tcp_nodelay=True),
                      rospy.Subscriber("/clock", Clock, self._on_clock, queue_size=10, tcp_nodelay=True)]

    # -- what the clock says ------------------------------------------------------------------
    def _on_go(self, msg):
        d = json.loads(msg.data)
        with self._cv:
            incoming = _Turn(int(d["k"]), int(d["p"]), int(d.get("r", 0)), int(d["t"]), int(d.get("v", 0)),
                             frozenset(d.get("names") or ()), frozenset(d.get("due") or ()))
            if self._incoming is not None and incoming.key() <= self._incoming.key():
                return  # an older turn, over the other topic
            if self._incoming is not None and incoming.v != self._incoming.v:
                self._membership += 1
            self._incoming = incoming
            self._names = incoming.names
            self._take()

    def _on_clock(self, _msg):
        with self._cv:
            self._take()

    def _take(self):
        """Take the latest turn into account once ROS time has reached it (the /clock message and
        the turn come over different connections, in either order)."""
        turn = self._incoming
        if turn is None or (self._turn is not None and turn.key() == self._turn.key()):
            return
        if self._rospy.get_rostime().to_nsec() < turn.t:
            return
        self._turn = turn
        w = self._waiting
        if w is None:
            return  # busy: it answers when it next blocks
        if self._wakes(w, turn):
            self._cv.notify_all()  # the waiting thread runs, and answers afterwards
            return
        if w["kind"] == "poll" and self._membership != w["m0"]:
            w["pull"] = True
        if turn.v != self._acked_v or w["pull"] != self._acked_pull:
            # A new membership must be answered by everyone (what each reports depends on who
            # takes part); otherwise an idle participant's last answer stands until its turn.
            self._send_ack()

    def _wakes(self, w, turn):
        """Whether ``turn`` ends the wait ``w``: its due turn; for a poll in its own phase, a settle
        round after the one it asked for (everything sent before is delivered: it re-checks), or a
        change of who takes part (it may be waiting for that)."""
        if (turn.k, turn.p) != w["turn0"] and self.name in turn.due:
            return True
        if w["kind"] != "poll" or turn.p != self.phase:
            return False
        if w["settle"] is not None and (turn.k, turn.p) == w["turn0"] and turn.r > w["settle"][2]:
            return True
        return self._membership != w["m0"]

    def _ack_if_idle(self):
        """Re-acknowledge from a callback thread while the waiting thread idles; not once its
        turn has come (it acknowledges after its work: an acknowledgement now would release the
        clock before that work)."""
        w, turn = self._waiting, self._turn
        if w is None or (turn is not None and self._wakes(w, turn)):
            return
        self._send_ack()

    # -- what this process sends and receives -------------------------------------------------
    def _count_tx(self, key, peer, n, fresh=False):
        """Count ``n`` messages sent on connection ``key`` to ``peer``; ``fresh``: the first on a new
        connection, whose count starts anew (a closed connection's two ends can come back)."""
        with self._cv:
            entry = self._tx.get(key)
            if entry is None or fresh or entry[0] != peer:
                self._tx[key] = [peer, n]
            else:
                entry[1] += n
            if peer in self._names:
                self._sent += n
            if not getattr(_tls, "in_callback", False):
                # Sent by another thread while the waiting one idles: the clock must know at once
                # (from a subscriber callback, the acknowledgement after the callback covers it).
                self._ack_if_idle()

    def _count_rx(self, key, peer, n, fresh=False):
        with self._cv:
            entry = self._rx.get(key)
            if entry is None or fresh or entry[0] != peer:
                self._rx[key] = [peer, n]
            else:
                entry[1] += n
            if peer in self._names:
                self._deliveries += 1
            w = self._waiting
            if w is None:
                return  # busy: it answers when it next blocks
            if peer in self._names and w["kind"] == "poll":
                # A poll re-checks in its next own phase after a delivery, not only at its interval:
                # the clock says which (the turn this process sees may be behind the clock's).
                w["pull"] = True
            self._ack_if_idle()  # what the callback did (and sent) is done

    def _send_ack(self, busy=False, bye=False):
        if self._left and not bye:
            return  # after the bye: the clock no longer waits for this process
        if bye:
            ack = {"n": self.name, "bye": True}
        else:
            turn = self._turn
            w = self._waiting
            ack = {"n": self.name, "k": None if turn is None else turn.k, "p": None if turn is None else turn.p,
                   "r": None if turn is None else turn.r, "v": None if turn is None else turn.v,
                   "due": None if w is None else [w["due"], w["phase"]],
                   "settle": None if w is None else w["settle"], "pull": bool(w and w["pull"]),
                   "w": None if w is None else w["id"], "busy": busy or w is None}
            live_tx, live_rx = _live_connections()
            names = self._names
            ack["tx"] = [[k, v[0], v[1]] for k, v in self._tx.items() if v[0] in names and k in live_tx]
            ack["rx"] = [[k, v[0], v[1]] for k, v in self._rx.items() if v[0] in names and k in live_rx]
        data = json.dumps(ack, separators=(",", ":"))
        if data == self._last_ack:
            return
        self._last_ack = data
        self._acked_v, self._acked_pull = ack.get("v"), ack.get("pull")
        try:
            self._pub.publish(self._String(data))
        except self._rospy.ROSException:
            pass  # shutting down

    # -- waits ----------------------------------------------------------------------------------
    def _block(self, due_ns, kind, wall_timeout=None):
        """Idle until the turn due at ``due_ns`` (``kind`` "time"), or for a "poll" until then, a
        settle round or a change of who takes part; returns False at shutdown."""
        rospy = self._rospy
        with self._cv:
            if self._left or rospy.is_shutdown():
                return False
            self._settle_connections()
            turn = self._turn
            # A poll in its own turn after sending something may wait for the answer: it asks for a
            # settle round, in which it re-checks once everything sent in this one is delivered.
            settle = [turn.k, turn.p, turn.r] if kind == "poll" and turn is not None and turn.p == self.phase \
                and self._sent != self._sent_seen else None
            self._wait_id += 1
            # Deliveries while this process was busy count as arriving in this wait: whether one
            # came just before or just after the answer must not change when it re-checks.
            w = {"due": int(due_ns), "phase": self.phase, "kind": kind, "settle": settle, "id": self._wait_id,
                 "pull": kind == "poll" and self._deliveries != self._deliveries_seen,
                 "turn0": None if turn is None else (turn.k, turn.p), "m0": self._membership}
            if turn is not None and kind == "time" and turn.t >= w["due"] and turn.p >= w["phase"]:
                return True  # already due in the current turn: stay busy, as a past sleep returns at once
            self._waiting = w
            self._send_ack()
            deadline = None if wall_timeout is None else time.time() + wall_timeout
            try:
                while True:
                    if self._left or rospy.is_shutdown():
                        return False
                    turn = self._turn
                    if turn is not None and self._wakes(w, turn):
                        return True
                    remaining = 0.5 if deadline is None else deadline - time.time()
                    if remaining <= 0:
                        return True
                    self._cv.wait(min(remaining, 0.5))
            finally:
                self._waiting = None
                self._deliveries_seen = self._deliveries
                self._sent_seen = self._sent

    def _settle_connections(self, timeout=2.0, latch_timeout=0.3):
        """Before idling, after a new subscription or a change of who takes part: hold the clock
        (on the wall clock) until every subscription of this process is connected to every
        publisher the master lists for it, and each new latched connection has delivered its
        message (or ``latch_timeout`` passed: a latched topic may have none yet). Connections come
        up on the wall clock; a message that arrived a tick early or late with the machine's speed
        would change what follows."""

        subs = dict(topics.get_topic_manager().subs)
        key = (frozenset(subs), self._membership)
        if key == self._settled:
            return
        self._settled = key
        try:
            state = rosgraph.Master(self.name).getSystemState()
        except Exception:  # noqa: BLE001 - no master answer: nothing to wait for
            return
        wanted = {topic: set(nodes) for topic, nodes in state[0] if topic in subs}
        start = time.time()
        while time.time() - start < timeout and not self._rospy.is_shutdown():
            waiting = False
            for topic, impl in subs.items():
                conns = [c for c in list(impl.connections or ()) if getattr(c, "socket", None) is not None]
                if wanted.get(topic, set()) - {getattr(c, "callerid_pub", None) for c in conns}:
                    waiting = True
                elif time.time() - start < latch_timeout and any(
                        getattr(c, "is_latched", False) and getattr(c, "latch", None) is None
                        and getattr(c, "stat_num_msg", 0) == 0 for c in conns):
                    waiting = True
            if not waiting:
                return
            self._cv.release()
            try:
                time.sleep(0.005)
            finally:
                self._cv.acquire()

    def sleep_until(self, t):
        self.sleep_until_ns(to_ns(t))

    def sleep_until_ns(self, t_ns):
        if not self._block(int(t_ns), "time"):
            raise self._rospy.ROSInterruptException("rospy shutdown")

    def wait(self, cond=None, timeout=0.01):
        """A poll point: returns ``timeout`` simulated seconds on (the next tick at least), in the
        caller's own phase, or at its first own phase after a message from another participant;
        in its own turn, also once everything it sent in it is delivered (a settle round). Never
        on the wall clock: a participant that ran while the clock takes it for idle would race the
        others (while someone holds the clock, the clock's ``~participant_timeout`` ends that)."""
        turn = self._turn
        now = self._rospy.get_rostime().to_nsec()
        due = now + max(to_ns(timeout), 1)
        if turn is not None and turn.p < self.phase and due <= turn.t:
            due = turn.t  # this tick's own phase is still to come
        if cond is None:
            self._block(due, "poll")
            return
        saved = _release(cond)
        try:
            self._block(due, "poll")
        finally:
            _acquire(cond, saved)

    def now(self):
        return self._rospy.get_rostime().to_sec()

    def arrival(self, stamp):
        # A receive thread's ROS time may still be the tick before (the /clock message and the data
        # come over different connections); the sender's stamp is the tick of the delivery.
        return stamp.to_sec() if stamp is not None and not stamp.is_zero() else self.now()

    def participants(self):
        with self._cv:
            return tuple(sorted(self._names))

    def hello(self):
        with self._cv:
            self._send_ack(busy=True)

    def leave(self):
        with self._cv:
            if self._left:
                return
            self._left = True
            self._send_ack(bye=True)
            self._cv.notify_all()


def _release(cond):
    if hasattr(cond, "_release_save"):
        return cond._release_save()
    cond.release()
    return None


def _acquire(cond, saved):
    if hasattr(cond, "_acquire_restore"):
        cond._acquire_restore(saved)
    else:
        cond.acquire()


def _make_publisher(topic, kind, latch=False):
    """A publisher that writes in the caller's thread (no queue thread: less latency, and a
    message published just before exit still goes out)."""

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rospy.Publisher(topic, kind, queue_size=None, latch=latch, tcp_nodelay=True)


# -- counting every message of this process's connections ---------------------------------------
_hooks = {"participant": None, "installed": False}
_tls = threading.local()


def _cached_key(c):
    """The key ``_conn_key`` gave connection ``c`` for the socket it has now, or None."""
    cached = getattr(c, "_lockstep_key", None)
    if cached is None or cached[0] is not getattr(c, "socket", None):
        return None
    return cached[1]


def _conn_key(c, publisher_side):
    """(key, fresh) of a connection: its two ends, "subscriber host:port>publisher host:port", the
    same string on both sides; ``fresh`` the first time this socket is counted.

    Both ends, because one end can come back in another connection while the other side still
    lists the old one: a subscriber whose connection broke leaves its publisher holding that
    connection until the publisher's next write fails (a latched topic may write again minutes
    later), while the port is given to a new connection of the subscriber's. Keyed by the socket,
    because rospy reconnects a broken subscriber connection with the same connection object and a
    new socket (a new port): its counts start anew, as the publisher's side of it does."""
    key = _cached_key(c)
    if key is not None:
        return key, False
    sock = getattr(c, "socket", None)
    if sock is None:
        return None, False
    try:
        # Small messages must not wait for Nagle's algorithm: the clock waits for each one.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        mine, theirs = sock.getsockname(), sock.getpeername()
    except (OSError, AttributeError):
        return None, False
    sub, pub = (theirs, mine) if publisher_side else (mine, theirs)
    key = "%s:%d>%s:%d" % (sub[0], sub[1], pub[0], pub[1])
    try:
        c._lockstep_key = (sock, key)
    except AttributeError:
        pass
    _live["new_keys"] = _live.get("new_keys", 0) + 1
    return key, True


_OWN_PREFIX = "/lockstep/"   # the protocol's own topics are not counted
_live = {"lists": None, "held": None, "keys": (set(), set())}


def _live_connections():
    """Keys of this process's open publisher and subscriber connections. Recomputed only when a
    connection list changed (rospy replaces the list on every change) or a key was added. The
    lists the keys came from are held, so that no later list can have the same id."""

    tm = topics.get_topic_manager()
    lists = tuple(impl.connections for impls in (tm.pubs, tm.subs) for impl in list(impls.values()))
    ident = (tuple(id(c) for c in lists), _live.get("new_keys", 0))
    if ident != _live["lists"]:
        _live["lists"], _live["held"] = ident, lists
        _live["keys"] = tuple({_cached_key(c) for impl in list(impls.values())
                               for c in list(impl.connections or ())} - {None} for impls in (tm.pubs, tm.subs))
    return _live["keys"]


def _install_hooks(participant):
    """Count, per connection, every message this process publishes and every message whose
    subscriber callbacks have returned (rospy's publisher and subscriber internals, wrapped)."""

    _hooks["participant"] = participant
    if _hooks["installed"]:
        return
    _hooks["installed"] = True
    original_publish = topics._PublisherImpl.publish
    original_receive = topics._SubscriberImpl.receive_callback

    def publish(self, message, connection_override=None):
        part = _hooks["participant"]
        lock = self.c_lock
        if part is None or lock is None or self.resolved_name.startswith(_OWN_PREFIX):
            return original_publish(self, message, connection_override)
        with lock:  # the connection list cannot change between the send and the count
            conns = list(self.connections) if connection_override is None else [connection_override]
            result = original_publish(self, message, connection_override)
            if result is not False:
                for c in conns:
                    key, fresh = _conn_key(c, True)
                    if key is not None:
                        part._count_tx(key, getattr(c, "endpoint_id", None), 1, fresh)
        return result

    def receive_callback(self, msgs, connection):
        _tls.in_callback = True
        try:
            original_receive(self, msgs, connection)
        finally:
            _tls.in_callback = False
        part = _hooks["participant"]
        if part is not None and msgs:
            key, fresh = _conn_key(connection, False)
            if key is not None:
                part._count_rx(key, getattr(connection, "callerid_pub", None), len(msgs), fresh)

    topics._PublisherImpl.publish = publish
    topics._SubscriberImpl.receive_callback = receive_callback


# -- the module's API ---------------------------------------------------------------------------
_state = {"me": _Wall()}


def enabled():
    """Whether this ROS graph runs on a lockstep clock (``/use_sim_time`` and ``/lockstep/enabled``)."""

    try:
        return bool(rospy.get_param("/use_sim_time", False)) and bool(rospy.get_param(ENABLED_PARAM, False))
    except Exception:  # noqa: BLE001 - no master: not lockstep
        return False


def join(phase=CONTROL, timeout=30.0):
    """Take part in the lockstep if the graph runs on one; returns this process's participant
    (inactive, with the wall-clock behaviour, when there is no lockstep). Call it right after
    ``rospy.init_node``, before any publisher or subscriber is made."""

    me = _state["me"]
    if me.active or not enabled():
        return me
    part = Participant(rospy.get_caller_id(), phase)
    _install_hooks(part)
    deadline = time.time() + timeout
    while not rospy.is_shutdown():
        with part._cv:
            ready = part._turn is not None
        if ready and part._pub.get_num_connections() > 0:
            break
        if time.time() > deadline:
            rospy.logerr("lockstep: %s is set but no lockstep clock answers on %s within %.0f s: %s runs without "
                         "taking part" % (ENABLED_PARAM, GO_TOPIC, timeout, rospy.get_caller_id()))
            _hooks["participant"] = None
            return me
        time.sleep(0.01)
    part.hello()
    rospy.on_shutdown(part.leave)
    _state["me"] = part
    return part


def me():
    """This process's participant (the inactive one unless ``join`` made it active)."""
    return _state["me"]


def active():
    return _state["me"].active


def sleep_until(t):
    """Until ROS time ``t`` (s). Raises ``rospy.ROSInterruptException`` at shutdown."""
    _state["me"].sleep_until(t)


def sleep_until_ns(t_ns):
    _state["me"].sleep_until_ns(t_ns)


def wait(cond=None, timeout=0.01):
    """One poll of a wait loop: ``cond.wait(timeout)`` (or ``time.sleep``) on the wall clock, the
    next turn in lockstep. ``cond`` (a ``threading.Condition``) is held by the caller, as for
    ``cond.wait``."""
    _state["me"].wait(cond, timeout)


def now():
    """The clock a wait measures its settling time on: wall time, or ROS time in lockstep."""
    return _state["me"].now()


def arrival(stamp):
    """When a message stamped ``stamp`` arrived, on the clock ``now`` uses: the wall clock at its
    arrival, or in lockstep the stamp (the tick it was published at, which is the tick it arrived
    in), so that a receive thread's view of simulated time, which may lag by a tick, does not count."""
    return _state["me"].arrival(stamp)


def leave():
    _state["me"].leave()
