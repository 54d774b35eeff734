"""Shared pieces of the rostest nodes (test/rostest_*.py): recording topics and waiting on them.

The waits poll through ``lockstep.wait``: on the wall clock that is a sleep, on a lockstep bench
(``dvrk_radioguide/ros/lockstep.py``) the test node's next turn, so a test node that has joined the
lockstep sees what it waits for in the turn it arrives.
"""
import faulthandler
import json
import os
import signal
import threading
import time
from xmlrpc.client import ServerProxy

import rosgraph
import rospy
from std_msgs.msg import String

from dvrk_radioguide.ros import lockstep
from dvrk_radioguide.ros.arm_client import pose_to_matrix


class Recorder(object):
    """Every message of one topic, with its arrival ROS time, in arrival order."""

    def __init__(self, topic, msg_type):
        self.topic = topic
        self._lock = threading.Lock()
        self._items = []
        self._sub = rospy.Subscriber(topic, msg_type, self._callback, queue_size=1000)

    def _callback(self, msg):
        with self._lock:
            self._items.append((rospy.get_rostime(), msg))

    def items(self, start=0):
        """(arrival, message) pairs from index ``start`` on."""
        with self._lock:
            return list(self._items[start:])

    def messages(self, start=0):
        return [m for _, m in self.items(start)]

    def __len__(self):
        with self._lock:
            return len(self._items)

    def wait_for(self, predicate, timeout, start=0):
        """The first message from index ``start`` on for which ``predicate(msg)`` holds, or None."""
        deadline = time.time() + timeout
        while True:
            for msg in self.messages(start):
                if predicate(msg):
                    return msg
            if time.time() > deadline or rospy.is_shutdown():
                return None
            lockstep.wait(None, 0.01)

    def wait_count(self, n, timeout, start=0):
        """True once at least ``n`` messages arrived from index ``start`` on."""
        deadline = time.time() + timeout
        while len(self) - start < n:
            if time.time() > deadline or rospy.is_shutdown():
                return False
            lockstep.wait(None, 0.01)
        return True


def catches_sigusr1(pid):
    """Whether process ``pid`` has a handler for SIGUSR1 (Linux: /proc/<pid>/status, SigCgt)."""
    try:
        with open("/proc/%d/status" % pid) as f:
            caught = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
    except (OSError, StopIteration, ValueError):
        return False
    return bool(caught & (1 << (signal.SIGUSR1 - 1)))


def dump_all_stacks(wait_s=1.0):
    """Ask every node of the graph for every thread's stack (SIGUSR1: ``ros.stack_dump``), then
    wait ``wait_s`` for them to be written: what a test that gave up on a node shows of where the
    graph hung. Each node writes to its stderr: a launched node's (``output="log"`` keeps only
    stdout in its log file) and this test node's show in the rostest's output, a node the test
    started in the log the test gave it. The pids come from the nodes' own ``getPid`` (the ROS
    slave API); every node of a rostest runs on this machine."""
    me = rospy.get_name()
    try:
        master = rosgraph.Master(me)
        state = master.getSystemState()
        nodes = sorted({n for group in state for _, names in group for n in names})
    except Exception as exc:  # noqa: BLE001 - a diagnostic must never fail the test's own report
        print("dump_all_stacks: no node list from the master: %s" % exc)
        return
    asked = []
    for node in nodes:
        try:
            pid = ServerProxy(master.lookupNode(node)).getPid(me)[2]
            if pid == os.getpid():
                faulthandler.dump_traceback(all_threads=True)
            elif catches_sigusr1(pid):
                os.kill(pid, signal.SIGUSR1)
            else:  # SIGUSR1 would end it (rosout, a node without the handler)
                asked.append("%s (%d: no handler, not asked)" % (node, pid))
                continue
            asked.append("%s (%d)" % (node, pid))
        except Exception as exc:  # noqa: BLE001 - a node that does not answer is itself the news
            asked.append("%s (no stack: %s)" % (node, exc))
    print("dump_all_stacks: asked %s (run %s)" % (", ".join(asked), rospy.get_param("/run_id", "?")))
    time.sleep(wait_s)


def end_process(proc):
    """Kill a node process that is still running, after asking every node for its stacks
    (``dump_all_stacks``): a node the test had to give up on hung somewhere."""
    if proc.poll() is not None:
        return
    dump_all_stacks()
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def wait_until(predicate, timeout, step=0.01):
    """Poll ``predicate()`` until it is true (returns True) or ``timeout`` s pass (False)."""
    deadline = time.time() + timeout
    while not predicate():
        if time.time() > deadline or rospy.is_shutdown():
            return False
        lockstep.wait(None, step)
    return True


def wait_for_text(store, text, timeout, start=0):
    """True once ``text`` is in ``store[start:]`` (ArmClient.warnings / .errors)."""
    return wait_until(lambda: any(text in t for t in list(store)[start:]), timeout)


def by_stamp(recorder):
    """{header stamp (ns): message} of everything a recorder holds."""
    return {m.header.stamp.to_nsec(): m for m in recorder.messages()}


def pose_matrix_of(msg):
    """4x4 matrix of a PoseStamped."""
    return pose_to_matrix(msg.pose)


def state_tuples(messages):
    """(state, is_homed, is_busy) of crtk OperatingState messages."""
    return [(m.state, m.is_homed, m.is_busy) for m in messages]


_report = {"sub": None, "msg": None}


def lockstep_report(timeout=10.0):
    """The lockstep clock's latched report (``{"names", "dropped", "written_off"}``), the latest
    one, or None when the bench has no lockstep clock. The first call subscribes (and holds the
    clock until the report is in); call it before a test's waits."""
    if not lockstep.enabled():
        return None
    if _report["sub"] is None:
        def keep(msg):
            _report["msg"] = msg

        _report["sub"] = rospy.Subscriber(lockstep.PARTICIPANTS_TOPIC, String, keep, queue_size=10)
        deadline = time.time() + timeout
        while _report["msg"] is None and time.time() < deadline and not rospy.is_shutdown():
            time.sleep(0.01)
    msg = _report["msg"]
    return None if msg is None else json.loads(msg.data)
