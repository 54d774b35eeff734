"""Bench demo: drive the PSM along a scripted straight path toward a known target and show the CPS.

This is not localisation (the path is computed from ``~target``, the simulated source's position):
it shows the bench working end to end - the arm client, the mock or real PSM, the simulated probe
and the Kalman filter - until the localisation node runs the real method. Decisions at ``~rate``
(10 Hz); between decisions ``servo_jp`` setpoints are streamed at ``~servo_rate`` (100 Hz),
interpolated, so the arm never sees a jump.
Parameters: ``~arm``, ``~target`` (x y z, m, PSM base frame), ``~speed`` (m/s, 0.01),
``~stop_distance`` (m, 0.003), ``~rate``, ``~servo_rate``, ``~auto_confirm`` (must be true: this
demo asks nothing and refuses to move a robot without it).
"""
import numpy as np
import rospy

from ..probe.cps_filter import CpsKalmanFilter
from ..probe.counting_noise import NoiseModel
from ..robot.kinematics import IKError, PsmKinematics
from .arm_client import ArmClient, StaleData
from .probe_sim_node import READING_TOPIC, parse_target
from .stack_dump import dump_stacks_on_sigusr1
from dvrk_radioguide.msg import ProbeReading


def look_at(tip, axis, target):
    """Probe pose (4,4) at ``tip`` whose +z points at ``target``, turned minimally from ``axis``."""
    z = target - tip
    z = z / np.linalg.norm(z)
    v = np.cross(axis, z)
    c = float(np.dot(axis, z))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    turn = np.eye(3) + vx + vx @ vx / (1.0 + c) if c > -0.999 else -np.eye(3)
    return turn


class ScriptedApproach(object):
    def __init__(self):
        if not rospy.get_param("~auto_confirm", False):
            raise ValueError("the scripted approach moves the arm without asking: set ~auto_confirm true "
                             "(only against the mock PSM or with the arm clear)")
        self.arm = ArmClient(rospy.get_param("~arm", "PSM1"))
        self.target = parse_target(rospy.get_param("~target"))
        self.speed = float(rospy.get_param("~speed", 0.01))
        self.stop_distance = float(rospy.get_param("~stop_distance", 0.003))
        self.rate = float(rospy.get_param("~rate", 10.0))
        self.servo_rate = float(rospy.get_param("~servo_rate", 100.0))
        self.kin = PsmKinematics.from_config()
        self.kalman = CpsKalmanFilter.from_config(noise=NoiseModel.from_config())
        self.reading = None
        rospy.Subscriber(READING_TOPIC, ProbeReading, self._on_reading, queue_size=5)

    def _on_reading(self, msg):
        self.reading = msg

    def run(self):
        missing = self.arm.wait_for_connections(timeout=10.0)
        if missing:
            rospy.logerr("scripted_approach: no answer from %s: is the PSM (or mock_psm.py) running?", missing)
            return 2
        if not (self.arm.enable(10.0) and self.arm.home(20.0)):
            rospy.logerr("scripted_approach: could not enable and home the arm (state %s)", self.arm.operating_state())
            return 1
        q = self.arm.measured_jp(max_age=0.1)
        tip, axis = self.kin.probe_tip_axis(q)
        print("[bench] probe tip at %s mm, target at %s mm, %.1f mm away" % (
            np.round(tip * 1e3, 1).tolist(), np.round(self.target * 1e3, 1).tolist(),
            1e3 * np.linalg.norm(self.target - tip)))
        step, setpoint = 0, q.copy()
        ticks = max(int(round(self.servo_rate / self.rate)), 1)
        servo = rospy.Rate(self.servo_rate)
        while not rospy.is_shutdown():
            try:
                q = self.arm.measured_jp(max_age=0.1)
            except StaleData as exc:
                rospy.logerr("scripted_approach: holding: %s", exc)
                return 1
            tip, axis = self.kin.probe_tip_axis(q)
            distance = np.linalg.norm(self.target - tip)
            raw = self.reading.cps if self.reading is not None else float("nan")
            filtered = self.kalman.update(raw) if self.reading is not None else float("nan")
            print("[bench] step %3d  distance %6.1f mm  CPS raw %7.2f  filtered %7.2f" % (
                step, 1e3 * distance, raw, filtered))
            if distance <= self.stop_distance:
                print("[bench] probe tip within %.1f mm of the target after %d steps: holding" % (
                    1e3 * self.stop_distance, step))
                return 0
            advance = min(self.speed / self.rate, distance - self.stop_distance * 0.5)
            goal = np.eye(4)
            goal[:3, :3] = look_at(tip, axis, self.target) @ self.kin.probe_pose(q)[:3, :3]
            goal[:3, 3] = tip + advance * (self.target - tip) / distance
            try:
                q_next = self.kin.ik_probe(goal, setpoint)
            except IKError as exc:
                rospy.logerr("scripted_approach: target not reachable from here (%s): holding", exc)
                return 1
            for k in range(1, ticks + 1):
                self.arm.servo_jp(setpoint + (q_next - setpoint) * k / ticks)
                servo.sleep()
            setpoint = q_next
            step += 1
        return 1


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node("scripted_approach")
    try:
        node = ScriptedApproach()
    except (ValueError, KeyError) as exc:
        rospy.logfatal("scripted_approach: %s" % exc)
        raise SystemExit(2)
    code = node.run()
    rospy.signal_shutdown("scripted approach finished")
    raise SystemExit(code)
