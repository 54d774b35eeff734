"""The mock dVRK PSM without ROS: state machine, joint model, homing and move_jp.

``ros/mock_psm_node.py`` wraps it in the dVRK 2.2 topics. Kept free of ROS so that its
behaviour (what is accepted in which state, when busy turns on and off, when the arm faults)
is tested directly and shared with nothing else by accident. Times are seconds on the caller's
clock (ROS time in the node, so simulated time works).
"""
import numpy as np

from . import psm_model
from .joint_model import MoveJpTrajectory, ServoJointModel
from .operating_state import DISABLED, ENABLED, FAULT, PAUSED, PsmStateMachine, tracking_error_text

#: States in which the dVRK publishes joint and Cartesian states (none at all while DISABLED).
PUBLISHING_STATES = (ENABLED, PAUSED, FAULT)
GOAL_REACHED = "goal_reached"


class MockPsm:
    """One simulated PSM. Every input returns the events (operating_state, warning, ...) it causes."""

    def __init__(self, arm, joint_model, initial_jp, now, jaw=0.0):
        if not isinstance(joint_model, ServoJointModel):
            raise TypeError("joint_model must be a ServoJointModel")
        self.arm = arm
        self.sm = PsmStateMachine(arm)
        self.joints = joint_model
        q0 = np.clip(self._vector(initial_jp, "initial_jp"), psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
        self.joints.reset(q0[None].copy())
        self.servo_goal = q0.copy()
        self.trajectory = None
        self.trajectory_start = None
        self.jaw = float(np.clip(jaw, psm_model.JAW_LOWER, psm_model.JAW_UPPER))
        self.jaw_goal = self.jaw
        self.startup_events = self.sm.start(now)

    # -- measurements --------------------------------------------------------------------------
    @property
    def position(self):
        return self.joints.position[0].copy()

    @property
    def velocity(self):
        return self.joints.velocity[0].copy()

    @property
    def setpoint(self):
        return self.joints.setpoint[0].copy()

    @property
    def publishing(self):
        """Whether the dVRK would publish measured_js/cp now."""
        return self.sm.state in PUBLISHING_STATES

    # -- inputs -------------------------------------------------------------------------------
    def command(self, name, now):
        """A ``state_command`` string."""
        was = self.sm.state
        events = self.sm.command(name, now)
        if self.sm.state != was:
            # Powering on (or pausing, disabling) happens where the arm is: no jump, and no
            # setpoint left in the servo delay line to creep towards while powered down.
            self._hold()
        if self.sm.is_homing and self.trajectory is None:
            self._start_trajectory(psm_model.HOME_JP, now)
        if not self.sm.is_busy:
            self.trajectory = None
        return events

    def servo_jp(self, positions, now):
        """A direct setpoint; a wrong number of joints is ignored silently, as the dVRK does."""
        q = np.asarray(positions, dtype=float).reshape(-1)
        if q.shape != (psm_model.N_JOINTS,) or not np.all(np.isfinite(q)):
            return []
        if not self.sm.can_move():
            return self.sm.motion_rejected("servo_jp", now)
        events = []
        if self.trajectory is not None:  # a servo command ends a running move
            self.trajectory = None
            events += self.sm.set_busy(False, now)
        self.servo_goal = np.clip(q, psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
        return events

    def move_jp(self, positions, now):
        """An interpolated move; goals beyond the limits are clamped silently."""
        q = np.asarray(positions, dtype=float).reshape(-1)
        if q.shape != (psm_model.N_JOINTS,) or not np.all(np.isfinite(q)):
            return []
        if not self.sm.can_move():
            return self.sm.motion_rejected("move_jp", now)
        events = []
        if self.trajectory is not None:  # a new move replaces the running one: idle, then busy
            events += self.sm.set_busy(False, now)
        self._start_trajectory(q, now)
        return events + self.sm.set_busy(True, now)

    def hold(self, now):
        """Stop where the arm is (``hold`` topic)."""
        events = self.sm.set_busy(False, now) if self.trajectory is not None else []
        self.trajectory = None
        self._hold()
        return events

    def jaw_servo(self, positions, now):
        q = np.asarray(positions, dtype=float).reshape(-1)
        if q.shape != (1,) or not np.isfinite(q[0]):
            return []
        if not self.sm.can_move():
            return self.sm.motion_rejected("jaw/servo_jp", now)
        self.jaw_goal = float(np.clip(q[0], psm_model.JAW_LOWER, psm_model.JAW_UPPER))
        return []

    def inject_fault(self, text, now):
        self.trajectory = None
        self._hold()
        return self.sm.fault(text, now)

    # -- time ---------------------------------------------------------------------------------
    def tick(self, now):
        """Advance the joints one tick of the joint model's dt; returns events."""
        events = []
        if self.sm.state != ENABLED:
            self.joints.step(self.joints.position.copy())  # powered down or paused: holds
            return events
        if self.trajectory is not None:
            elapsed = now - self.trajectory_start
            setpoint = self.trajectory.sample(elapsed)
            if self.trajectory.done(elapsed):
                self.servo_goal = self.trajectory.sample(self.trajectory.duration)
                self.trajectory = None
                events += self.sm.set_busy(False, now)
                events.append((GOAL_REACHED, True, now))
        else:
            setpoint = self.servo_goal
        self.joints.step(setpoint[None].copy())
        self.jaw = self.jaw_goal
        if bool(self.joints.fault[0]):
            mask = list(self.joints.fault_joints[0]) + [False]
            events += self.inject_fault(tracking_error_text(self.arm, mask), now)
        return events

    # -- internals ----------------------------------------------------------------------------
    def _start_trajectory(self, goal, now):
        self.trajectory = MoveJpTrajectory(self.setpoint, goal)
        self.trajectory_start = now

    def _hold(self):
        q = self.joints.position.copy()
        self.joints.reset(q)
        self.servo_goal = q[0].copy()

    @staticmethod
    def _vector(values, name):
        q = np.asarray(values, dtype=float).reshape(-1)
        if q.shape != (psm_model.N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError("%s must be 6 finite joint values, got %r" % (name, values))
        return q


__all__ = ["MockPsm", "PUBLISHING_STATES", "GOAL_REACHED", "DISABLED", "ENABLED", "PAUSED", "FAULT"]
