"""The lockstep clock's rules (``lockstep.Schedule``, no ROS): when a turn is over and which comes next."""
import os

import pytest

if os.environ.get("DVRK_RADIOGUIDE_REQUIRE_ROS"):  # set by make test: no skipping there
    from dvrk_radioguide.ros import lockstep
else:
    lockstep = pytest.importorskip("dvrk_radioguide.ros.lockstep", reason="needs the catkin workspace (make test)")

MS = 1000000  # ns
START, STEP = 100000 * MS, 5 * MS


def ack(s, k=None, p=None, r=0, due=None, phase=0, settle=None, tx=(), rx=(), pull=False, w=1, v=None):
    """An idle participant's answer to the current turn (or to turn (k, p, r))."""
    return {"k": s.k if k is None else k, "p": s.p if p is None else p, "r": r, "v": s.version if v is None else v,
            "due": None if due is None else [due, phase], "settle": settle, "pull": pull, "w": w, "busy": False,
            "tx": [list(e) for e in tx], "rx": [list(e) for e in rx]}


def bench():
    """A schedule with the mock (phase 0, every 10 ms) and the node (phase 2) joined and idle."""
    s = lockstep.Schedule(START, STEP)
    for name in ("/mock", "/node"):
        s.join(name)
    s.ack("/mock", ack(s, due=START + 10 * MS, phase=lockstep.PHYSICS))
    s.ack("/node", ack(s, due=START + 5 * MS, phase=lockstep.CONTROL))
    return s


def test_a_participant_that_joined_is_waited_for_until_it_answers():
    s = lockstep.Schedule(START, STEP)
    s.join("/mock")
    assert s.pending() == ["/mock"] and not s.quiescent()
    s.ack("/mock", ack(s, due=START + 10 * MS))
    assert s.quiescent()


def test_the_next_turn_is_the_earliest_due_one_and_empty_ticks_are_skipped():
    s = bench()
    assert s.next_turn() == (1, lockstep.CONTROL, 0)    # the node at 5 ms, phase 2
    s.advance(s.next_turn())
    assert s.pending() == ["/node"]                      # its turn: the clock waits for it
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL))
    assert s.next_turn() == (2, lockstep.PHYSICS, 0)     # the mock at 10 ms; 10..45 ms hold nobody
    s.advance(s.next_turn())
    s.ack("/mock", ack(s, due=START + 20 * MS))
    assert s.next_turn() == (4, lockstep.PHYSICS, 0)


def test_phases_of_one_tick_run_in_order():
    s = bench()
    s.ack("/node", ack(s, due=START + 10 * MS, phase=lockstep.CONTROL))
    s.advance(s.next_turn())
    assert (s.k, s.p) == (2, lockstep.PHYSICS)
    s.ack("/mock", ack(s, due=START + 20 * MS))
    assert s.next_turn() == (2, lockstep.CONTROL, 0)     # the same tick, a later phase


def test_an_idle_answer_stands_until_the_participant_turn():
    s = bench()
    s.ack("/node", ack(s, due=START + 100 * MS, phase=lockstep.CONTROL))
    for _ in range(3):                                   # the mock's turns: the node need not answer
        s.advance(s.next_turn())
        assert s.pending() == ["/mock"]
        s.ack("/mock", ack(s, due=s.time_ns() + 10 * MS))
    assert s.quiescent()


def test_the_turn_waits_for_messages_in_flight_between_participants():
    s = bench()
    s.advance(s.next_turn())                             # the node's turn: it sends 3 messages to the mock
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, tx=[("a:1", "/mock", 3)]))
    assert s.in_flight() == {"a:1": ("/node", "/mock", 3)} and not s.quiescent()
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 2)]))
    assert not s.quiescent()
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 3)]))
    assert s.quiescent()


def test_a_receipt_ahead_of_the_sender_report_also_holds_the_turn():
    s = bench()
    s.advance(s.next_turn())
    # The mock reports a message the node's (older) answer does not count yet.
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 1)]))
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL))
    assert s.in_flight() == {"a:1": ("/node", "/mock", -1)} and not s.quiescent()


def test_messages_to_or_from_non_participants_are_not_waited_for():
    s = bench()
    s.advance(s.next_turn())
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, tx=[("a:1", "/rviz", 5)]))
    assert s.quiescent()


def test_lost_messages_are_written_off_once():
    s = bench()
    s.advance(s.next_turn())
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, tx=[("a:1", "/mock", 3)]))
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 2)]))
    assert s.forgive() == {"a:1": ("/node", "/mock", 1)}
    assert s.quiescent()


def test_what_was_written_off_goes_with_the_participant():
    """A node started anew under the same name counts from 0, on a connection whose "host:port"
    may be the one its former self had: the loss written off before must not stand for it."""
    s = bench()
    s.advance(s.next_turn())
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, tx=[("a:1", "/mock", 3)]))
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 2)]))
    s.forgive()
    s.leave("/node")
    s.join("/node")
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, tx=[("a:1", "/mock", 1)]))
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 1)]))
    assert s.in_flight() == {}


def test_a_settle_round_follows_a_round_with_traffic_for_who_asked():
    s = bench()
    s.advance(s.next_turn())                             # (1, 2, 0): the node sends, then waits for an answer
    turn = [s.k, s.p, s.r]
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, settle=turn, tx=[("a:1", "/mock", 1)]))
    s.ack("/mock", ack(s, k=0, p=0, due=START + 10 * MS, rx=[("a:1", "/node", 1)], tx=[("b:1", "/node", 1)]))
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, settle=turn, tx=[("a:1", "/mock", 1)],
                       rx=[("b:1", "/mock", 1)]))
    assert s.quiescent() and s.next_turn() == (1, lockstep.CONTROL, 1)
    s.advance(s.next_turn())
    assert s.pending() == ["/node"]                      # it re-checks in the settle round
    s.ack("/node", ack(s, r=1, due=START + 50 * MS, phase=lockstep.CONTROL, settle=[s.k, s.p, 1],
                       tx=[("a:1", "/mock", 1)], rx=[("b:1", "/mock", 1)]))
    assert s.next_turn() == (2, lockstep.PHYSICS, 0)     # nothing sent in round 1: the next turn


def test_a_settle_round_needs_traffic():
    s = bench()
    s.advance(s.next_turn())
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL, settle=[s.k, s.p, s.r]))
    assert s.next_turn() == (2, lockstep.PHYSICS, 0)


def test_a_delivery_pulls_a_poll_to_its_next_own_phase_after_the_turn_the_clock_is_in():
    s = bench()
    s.ack("/node", ack(s, due=START + 50 * MS, phase=lockstep.CONTROL))
    s.advance(s.next_turn())                             # (2, 0): the mock sends to the node
    s.ack("/mock", ack(s, due=START + 20 * MS, tx=[("c:1", "/node", 1)]))
    s.ack("/node", ack(s, k=0, p=0, due=START + 50 * MS, phase=lockstep.CONTROL, rx=[("c:1", "/mock", 1)],
                       pull=True))
    assert s.next_turn() == (2, lockstep.CONTROL, 0)     # this tick's control phase, not at 50 ms


def test_every_participant_answers_a_new_membership():
    s = bench()
    s.join("/test")
    assert set(s.pending()) == {"/mock", "/node", "/test"}
    for name, phase in (("/mock", 0), ("/node", 2), ("/test", 3)):
        s.ack(name, ack(s, due=START + 10 * MS, phase=phase))
    assert s.quiescent()
    s.leave("/test")
    assert set(s.pending()) == {"/mock", "/node"}


def test_the_participants_due_now_are_named():
    s = bench()
    s.advance(s.next_turn())
    assert s.due_now() == ["/node"]


def test_turns_only_move_forward():
    s = bench()
    with pytest.raises(ValueError):
        s.advance((0, 0, 0))


def test_grid_after_keeps_loops_on_absolute_time():
    assert lockstep.grid_after(100004 * MS, 10 * MS) == 100010 * MS
    assert lockstep.grid_after(100010 * MS, 10 * MS) == 100020 * MS
    assert lockstep.to_ns(100.01) == 100010 * MS


# -- the connection keys the counts travel under ---------------------------------------------------

class _Sock(object):
    """A connected TCP socket's two addresses."""

    def __init__(self, mine, theirs):
        self.mine, self.theirs = mine, theirs

    def setsockopt(self, *args):
        pass

    def getsockname(self):
        return self.mine

    def getpeername(self):
        return self.theirs


class _Conn(object):
    def __init__(self, sock):
        self.socket = sock


def test_both_ends_of_a_connection_get_the_same_key():
    sub, pub = ("127.0.0.1", 40001), ("127.0.0.1", 35000)
    key_pub, fresh_pub = lockstep._conn_key(_Conn(_Sock(pub, sub)), True)
    key_sub, fresh_sub = lockstep._conn_key(_Conn(_Sock(sub, pub)), False)
    assert key_pub == key_sub and fresh_pub and fresh_sub


def test_a_subscriber_port_used_again_with_another_publisher_is_another_connection():
    # The publisher still lists the connection the subscriber lost; the port goes to a new one.
    sub = ("127.0.0.1", 40001)
    stale, _ = lockstep._conn_key(_Conn(_Sock(("127.0.0.1", 35000), sub)), True)
    new, _ = lockstep._conn_key(_Conn(_Sock(sub, ("127.0.0.1", 36000))), False)
    assert stale != new


def test_a_reconnected_subscriber_counts_anew_under_its_new_socket():
    # rospy reconnects a broken subscriber connection with the same object and a new socket.
    pub = ("127.0.0.1", 35000)
    conn = _Conn(_Sock(("127.0.0.1", 40001), pub))
    first, fresh = lockstep._conn_key(conn, False)
    assert fresh and lockstep._conn_key(conn, False) == (first, False)  # cached while the socket lasts
    conn.socket = _Sock(("127.0.0.1", 40002), pub)
    second, fresh = lockstep._conn_key(conn, False)
    assert fresh and second != first
    assert lockstep._cached_key(conn) == second
    assert lockstep._conn_key(_Conn(None), False) == (None, False)  # not connected: not counted
