"""Episodes through the whole ROS stack: the node run once per target on a running simulated bench.

The bench (``launch/sim_stack.launch``: mock PSM, simulated probe, optionally ``/clock``) stays
up; for each target the simulated probe's ``~target`` is set, the ground-truth topic is awaited
until it shows the new source, and ``hybrid_localize.py`` runs as a subprocess with
``auto_confirm`` (it moves the arm to the start pose itself). The run is scored from its record
(``run_record.score_record``) against the ground truth read from the topic. Used by
``scripts/ros_evaluate.py`` and the end-to-end rostests; the caller has called ``rospy.init_node``
(and ``lockstep.join()``, on a lockstep bench).

On a lockstep bench (``lockstep.py``) a sequence of episodes gives the same records however loaded
the machine: the probe's noise restarts from ``seed + index`` with each target, and the caller
holds the clock (simulated time stands still) while a node starts, until it has joined the
lockstep, and from the moment it has left it until its process is gone. (An episode still
depends on the ones before it in the same bench: the arm starts where the last one left it.)
"""
import os
import subprocess
import threading
import time

import numpy as np
import rospy
from geometry_msgs.msg import PointStamped

from ..run import run_record
from . import lockstep
from .crtk import OperatingState, StringStamped
from .probe_sim_node import GROUND_TRUTH_TOPIC

TARGET_PARAM = "/gamma_probe_sim/target"
SEED_PARAM = "/gamma_probe_sim/seed"
NODE_NAME = "hybrid_localize"


class StackEpisodes(object):
    def __init__(self, mode, record_dir, node_params=None, timeout_s=900.0, start_tip=None,
                 radius_mm=5.0, max_phase1_steps=1000, max_phase2_steps=150, log_dir=None, seed=None,
                 max_steps=None):
        """``seed``: the probe's noise seed of episode ``index`` is ``seed + index`` (None: the
        probe's own, whose noise then runs on from episode to episode). ``max_phase1_steps``,
        ``max_phase2_steps``, ``max_steps``: the scoring's caps (``run_record.score_record``)."""
        self.mode = mode
        self.seed = seed
        self.record_dir = os.path.abspath(record_dir)
        self.node_params = dict(node_params or {})
        self.timeout_s = float(timeout_s)
        self.start_tip = start_tip
        self.radius_mm, self.max_p1, self.max_p2 = radius_mm, max_phase1_steps, max_phase2_steps
        self.max_steps = max_steps
        self.log_dir = log_dir or self.record_dir
        self._lock = threading.Lock()
        self._truth = None
        self._state = None
        self._sub = rospy.Subscriber(GROUND_TRUTH_TOPIC, PointStamped, self._on_truth, queue_size=5)
        self._sub_state = rospy.Subscriber("/PSM1/operating_state", OperatingState, self._on_state, queue_size=10)
        self._pub_command = rospy.Publisher("/PSM1/state_command", StringStamped, queue_size=5, latch=True)
        os.makedirs(self.record_dir, exist_ok=True)
        # The latched ground truth and arm state arrive as the connections come up. On a lockstep
        # bench this process holds the clock (on the wall clock, on purpose) until they are in, so
        # that their arrival does not fall into one turn or another with the machine's speed.
        deadline = time.time() + 20.0
        while time.time() < deadline and not rospy.is_shutdown():
            with self._lock:
                if self._truth is not None and self._state is not None:
                    break
            time.sleep(0.01)

    def _on_truth(self, msg):
        with self._lock:
            self._truth = np.array([msg.point.x, msg.point.y, msg.point.z])

    def _on_state(self, msg):
        with self._lock:
            self._state = msg.state

    def recover_fault(self, timeout=20.0):
        """An episode that ended in FAULT leaves the arm there: disable it (the next node run
        enables and homes it, as the dVRK's recovery is disable, enable, home)."""
        with self._lock:
            state = self._state
        if state != "FAULT":
            return False
        msg = StringStamped()
        msg.header.stamp = rospy.get_rostime()
        msg.string = "disable"
        self._pub_command.publish(msg)
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            with self._lock:
                if self._state == "DISABLED":
                    return True
            lockstep.wait(None, 0.05)
        raise RuntimeError("the arm did not leave FAULT after disable")

    def ground_truth(self):
        with self._lock:
            return None if self._truth is None else self._truth.copy()

    def set_target(self, target, timeout=20.0, seed=None):
        """Move the simulated source (and set the probe's noise seed) and wait until the
        ground-truth topic shows it."""
        target = np.asarray(target, dtype=float)
        if seed is not None:
            rospy.set_param(SEED_PARAM, int(seed))
        rospy.set_param(TARGET_PARAM, [float(v) for v in target])
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            truth = self.ground_truth()
            if truth is not None and np.allclose(truth, target, atol=1e-9):
                return truth
            lockstep.wait(None, 0.02)
        raise RuntimeError("the ground truth on %s did not move to %s within %.0f s"
                           % (GROUND_TRUTH_TOPIC, target.tolist(), timeout))

    def run(self, target, index=0):
        """One episode; returns (score dict, record folder, node exit code)."""
        self.recover_fault()
        truth = self.set_target(target, seed=None if self.seed is None else self.seed + index)
        before = run_record_folders(self.record_dir)
        params = dict({"mode": self.mode, "auto_confirm": True, "record_dir": self.record_dir, "retract_mm": 0.0,
                       "print_every": 50}, **self.node_params)
        cmd = ["rosrun", "dvrk_radioguide", "hybrid_localize.py", "__name:=%s" % NODE_NAME]
        cmd += ["_%s:=%s" % (k, _arg(v)) for k, v in sorted(params.items())]
        log_path = os.path.join(self.log_dir, "node_%03d.log" % index)
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            code = wait_node(proc, "/" + NODE_NAME, self.timeout_s)
        new = sorted(run_record_folders(self.record_dir) - before)
        if len(new) != 1:
            raise RuntimeError("episode %d: the node (exit %s) left %d record(s); log %s" % (index, code, len(new), log_path))
        folder = os.path.join(self.record_dir, new[0])
        summary = run_record.read_summary(folder)
        steps = run_record.read_steps(os.path.join(folder, "steps.csv"))
        start_tip = self.start_tip if self.start_tip is not None else truth * np.nan
        score = run_record.score_record(summary, steps, truth, start_tip, self.radius_mm, self.max_p1, self.max_p2,
                                         self.max_steps)
        score.update({"outcome": summary["outcome"], "abort_reason": summary["abort_reason"], "exit_code": code,
                      "record": folder, "wall_s": summary["wall_duration_s"], "duration_s": summary["duration_s"],
                      "target": truth.tolist()})
        return score


def hold_until_joined(proc, name, timeout_s):
    """On a lockstep bench, hold the clock (this process does not answer its turn: simulated time
    stands still) until the node ``name`` started as ``proc`` has joined the lockstep, so that it
    joins at the same simulated time however long its start takes; True once it has (or when
    there is no lockstep), False if its process ended first or ``timeout_s`` wall seconds passed."""
    me = lockstep.me()
    if not me.active:
        return True
    deadline = time.time() + timeout_s
    while name not in me.participants():
        if proc.poll() is not None or time.time() > deadline or rospy.is_shutdown():
            return False
        time.sleep(0.01)  # on the wall clock, on purpose
    return True


def wait_node(proc, name, timeout_s):
    """Wait for the node process ``proc`` (node name ``name``) to end; its exit code.

    On a lockstep bench this process (a participant) holds the clock while the node starts, until
    the node has joined the lockstep (``hold_until_joined``), and again from the turn in which the
    node left the lockstep until its process has ended: the next step of this process then comes
    at the same simulated time however long the node's start and exit take on the wall clock.
    """
    deadline = time.time() + timeout_s
    me = lockstep.me()
    hold_until_joined(proc, name, timeout_s)
    while proc.poll() is None and time.time() < deadline and not rospy.is_shutdown():
        if me.active and name not in me.participants():
            break  # it left: hold the clock until its process is gone
        lockstep.wait(None, 0.05)
    try:
        return proc.wait(timeout=max(deadline - time.time(), 1.0))
    except subprocess.TimeoutExpired:
        proc.terminate()
        return proc.wait(timeout=30)


def _arg(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def run_record_folders(base):
    if not os.path.isdir(base):
        return set()
    return {d for d in os.listdir(base) if os.path.isfile(os.path.join(base, d, "summary.json"))}
