"""Tests of the mock PSM core (``mock_psm.MockPsm``): no ROS, an explicit clock of 10 ms ticks."""
import math

import numpy as np
import pytest

from dvrk_radioguide.robot import psm_model
from dvrk_radioguide.robot.joint_model import MoveJpTrajectory, ServoJointModel
from dvrk_radioguide.robot.mock_psm import GOAL_REACHED, MockPsm
from dvrk_radioguide.robot.operating_state import ERROR, OPERATING_STATE, WARNING

DT = 0.01
HOME = psm_model.HOME_JP
POSE = np.array([0.3, -0.2, 0.15, 0.5, 0.2, -0.2])
#: move_jp arrival tolerance: the dVRK's 3 deg on revolute joints, 3 mm on the insertion.
GOAL_TOL = np.array([math.radians(3), math.radians(3), 0.003, math.radians(3), math.radians(3), math.radians(3)])


class Clock(object):
    """Drives a MockPsm tick by tick and keeps every event it returned."""

    def __init__(self, initial_jp=(0.0,) * 6):
        self.t = 0.0
        self.mock = MockPsm("PSM1", ServoJointModel(dt=DT), list(initial_jp), self.t)
        self.events = list(self.mock.startup_events)

    def do(self, method, *args):
        out = getattr(self.mock, method)(*(args + (self.t,)))
        self.events += out
        return out

    def tick(self, n=1):
        out = []
        for _ in range(n):
            self.t += DT
            out += self.mock.tick(self.t)
        self.events += out
        return out

    def tick_until_idle(self, limit_s=10.0):
        """Ticks until is_busy is false; returns (ticks taken, busy flags seen before each tick)."""
        n, busy_seen = 0, []
        while self.mock.sm.is_busy:
            busy_seen.append(self.mock.sm.is_busy)
            self.tick()
            n += 1
            assert n * DT < limit_s, "still busy after %g s" % limit_s
        return n, busy_seen


def states(events):
    return [tuple(e[1]) for e in events if e[0] == OPERATING_STATE]


def texts(events, kind):
    return [e[1] for e in events if e[0] == kind]


def enabled():
    c = Clock()
    c.do("command", "enable")
    return c


def homed():
    c = enabled()
    c.do("command", "home")
    c.tick_until_idle()
    return c


# -- start-up, enable, home ---------------------------------------------------------------------
def test_starts_disabled_not_homed_and_publishes_nothing():
    c = Clock()
    assert states(c.mock.startup_events) == [("DISABLED", False, False)]
    assert c.mock.sm.state == "DISABLED" and not c.mock.publishing
    assert c.tick(50) == []
    assert not c.mock.publishing
    np.testing.assert_array_equal(c.mock.position, np.zeros(6))


def test_enable_powers_on_where_the_arm_is():
    c = Clock(initial_jp=[0.1, -0.1, 0.05, 0.2, 0.0, 0.0])
    assert states(c.do("command", "enable")) == [("ENABLED", False, False)]
    assert c.mock.publishing
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, [0.1, -0.1, 0.05, 0.2, 0.0, 0.0], atol=1e-12)


def test_home_runs_a_trajectory_to_home_and_is_busy_until_it_ends():
    c = enabled()
    assert states(c.do("command", "home")) == [("ENABLED", True, True)]
    expected = MoveJpTrajectory(np.zeros(6), HOME).duration  # insertion 0 -> 0.12 m: ~1.55 s
    assert 1.5 < expected < 1.6
    start = len(c.events)
    insertion = []
    n = 0
    while c.mock.sm.is_busy:
        assert c.mock.sm.state == "ENABLED" and c.mock.sm.is_homed
        c.tick()
        insertion.append(c.mock.position[2])
        n += 1
        assert n < 500
    assert n == int(math.ceil(expected / DT - 1e-9))
    assert np.all(np.diff(insertion) >= -1e-12) and insertion[-1] > 0.11
    assert states(c.events[start:]) == [("ENABLED", True, False)]
    assert any(e[0] == GOAL_REACHED and e[1] is True for e in c.events[start:])
    assert c.mock.sm.state_text == "ENABLED (HOMED)"
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, HOME, atol=1e-4)


def test_home_when_already_homed_changes_nothing():
    c = homed()
    assert c.do("command", "home") == []
    assert not c.mock.sm.is_busy and c.mock.trajectory is None


# -- motion rejected when not ready ------------------------------------------------------------
def _disabled():
    return Clock()


def _homing():
    c = enabled()
    c.do("command", "home")
    c.tick(10)
    return c


def _faulted():
    c = homed()
    c.do("inject_fault", "test fault")
    return c


def _paused():
    c = homed()
    c.do("command", "pause")
    return c


@pytest.mark.parametrize("make", [_disabled, enabled, _homing, _faulted, _paused])
@pytest.mark.parametrize("kind", ["servo_jp", "move_jp"])
def test_motion_is_rejected_with_the_dvrk_warning_unless_enabled_and_homed(make, kind):
    c = make()
    before = c.mock.position
    busy = c.mock.sm.is_busy
    out = c.do(kind, HOME + 0.01)
    assert texts(out, WARNING) == ["PSM1: %s, arm not ready" % kind]
    assert states(out) == []
    assert c.mock.sm.is_busy == busy
    if not busy:  # nothing moves (while homing the homing move goes on)
        c.tick(20)
        np.testing.assert_allclose(c.mock.position, before, atol=1e-12)


def test_not_ready_warning_is_throttled():
    c = Clock()
    first = c.do("servo_jp", HOME)
    second = c.do("servo_jp", HOME)
    assert texts(first, WARNING) == ["PSM1: servo_jp, arm not ready"]
    assert second == []


# -- move_jp --------------------------------------------------------------------------------------
def test_move_jp_is_busy_then_idle_and_arrives_within_the_goal_tolerance():
    c = homed()
    out = c.do("move_jp", POSE)
    assert states(out) == [("ENABLED", True, True)]
    expected = MoveJpTrajectory(c.mock.setpoint, POSE).duration
    start = len(c.events)
    n, busy_seen = c.tick_until_idle()
    assert all(busy_seen) and n == int(math.ceil(expected / DT - 1e-9))
    assert states(c.events[start:]) == [("ENABLED", True, False)]
    assert np.all(np.abs(c.mock.position - POSE) <= GOAL_TOL)
    np.testing.assert_allclose(c.mock.setpoint, POSE, atol=1e-12)


def test_zero_move_is_still_busy_then_idle():
    c = homed()
    out = c.do("move_jp", c.mock.setpoint)
    assert states(out) == [("ENABLED", True, True)]
    assert states(c.tick()) == [("ENABLED", True, False)]
    assert c.mock.sm.state == "ENABLED"


def test_move_jp_beyond_the_limits_is_clamped_silently():
    c = homed()
    goal = np.array([3.0, -2.0, 0.5, 6.0, 2.0, -2.0])
    out = c.do("move_jp", goal)
    assert texts(out, WARNING) == [] and texts(out, ERROR) == []
    c.tick_until_idle()
    c.tick(30)
    clamped = np.clip(goal, psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)
    np.testing.assert_allclose(c.mock.setpoint, clamped, atol=1e-12)
    np.testing.assert_allclose(c.mock.position, clamped, atol=1e-4)
    assert c.mock.sm.state == "ENABLED" and texts(c.events, ERROR) == []


def test_a_new_move_replaces_the_running_one_with_idle_then_busy():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(20)
    out = c.do("move_jp", HOME)
    assert states(out) == [("ENABLED", True, False), ("ENABLED", True, True)]
    c.tick_until_idle()
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, HOME, atol=1e-4)


def test_hold_stops_a_move_where_the_arm_is():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(40)
    out = c.do("hold")
    assert states(out) == [("ENABLED", True, False)]
    held = c.mock.position
    assert np.abs(held - POSE).max() > 0.05  # stopped well before the goal
    c.tick(30)
    np.testing.assert_allclose(c.mock.position, held, atol=1e-12)


def test_disable_during_a_move_stops_it_and_clears_homed():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(40)
    out = c.do("command", "disable")
    assert states(out) == [("DISABLED", False, False)]
    assert c.mock.trajectory is None and not c.mock.publishing
    held = c.mock.position
    c.tick(30)
    np.testing.assert_allclose(c.mock.position, held, atol=1e-12)


# -- servo_jp -------------------------------------------------------------------------------------
def test_small_servo_steps_are_followed():
    c = homed()
    target = HOME.copy()
    for _ in range(100):  # 1 mrad / 0.1 mm per tick: 0.1 rad and 10 mm in 1 s
        target = target + np.array([1e-3, -1e-3, 1e-4, 1e-3, 1e-3, -1e-3])
        assert c.do("servo_jp", target) == []
        c.tick()
        assert np.all(np.abs(c.mock.position - target) < psm_model.SERVO_TRACKING_TOLERANCE)
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, target, atol=1e-5)
    assert c.mock.sm.state == "ENABLED" and texts(c.events, ERROR) == []


def test_far_servo_jp_faults_with_the_tracking_error_text():
    c = homed()
    assert c.do("servo_jp", HOME + np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])) == []
    out = c.tick()
    assert states(out) == [("FAULT", True, False)]
    assert texts(out, ERROR) == ["PSM1: received [PSM1-PID: tracking error, mask (1 for error): 0 0 1 0 0 0 0]"]
    assert c.mock.sm.state == "FAULT"


def test_far_servo_on_every_joint_flags_every_arm_joint():
    c = homed()
    c.do("servo_jp", HOME + np.array([1.0, 0.8, 0.1, 2.0, 1.0, -1.0]))
    text = texts(c.tick(), ERROR)[0]
    assert text.startswith("PSM1: received [PSM1-PID: tracking error, mask (1 for error): 1 1 1 1 1 1 ")


def test_recovery_from_fault_is_disable_enable_home():
    c = homed()
    c.do("servo_jp", HOME + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
    c.tick()
    assert c.mock.sm.state == "FAULT"
    out = c.do("command", "home")
    assert texts(out, WARNING) == ['PSM1: command "home" is not supported in state "FAULT (FAULT)"']
    assert states(c.do("command", "disable")) == [("DISABLED", False, False)]
    assert states(c.do("command", "enable")) == [("ENABLED", False, False)]
    assert states(c.do("command", "home")) == [("ENABLED", True, True)]
    c.tick_until_idle()
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, HOME, atol=1e-4)
    assert c.do("servo_jp", HOME + 1e-3) == []  # accepted again


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros(7), [], np.full(6, np.nan)])
def test_servo_jp_with_wrong_length_or_nan_is_ignored_silently(bad):
    c = homed()
    before = c.mock.setpoint
    assert c.do("servo_jp", bad) == []
    assert c.do("move_jp", bad) == []
    c.tick(20)
    np.testing.assert_array_equal(c.mock.setpoint, before)
    np.testing.assert_allclose(c.mock.position, before, atol=1e-4)  # settles where it was going
    assert c.mock.sm.state == "ENABLED" and not c.mock.sm.is_busy


def test_servo_jp_ends_a_running_move():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(10)
    q = c.mock.setpoint
    out = c.do("servo_jp", q)
    assert states(out) == [("ENABLED", True, False)] and c.mock.trajectory is None


# -- pause / resume, fault injection, construction ----------------------------------------------
def test_pause_holds_and_resume_keeps_homed():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(30)
    assert states(c.do("command", "pause")) == [("PAUSED", True, False)]
    held = c.mock.position
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, held, atol=1e-12)
    assert c.mock.publishing
    assert states(c.do("command", "resume")) == [("ENABLED", True, False)]
    assert c.mock.sm.can_move()


def test_inject_fault_reports_the_text_and_holds():
    c = homed()
    c.do("move_jp", POSE)
    c.tick(30)
    out = c.do("inject_fault", "fault injected")
    assert states(out) == [("FAULT", True, False)]
    assert texts(out, ERROR) == ["PSM1: fault injected"]
    held = c.mock.position
    c.tick(20)
    np.testing.assert_allclose(c.mock.position, held, atol=1e-12)


def test_initial_jp_is_clipped_and_checked():
    c = Clock(initial_jp=[0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    assert c.mock.position[2] == pytest.approx(psm_model.JOINT_UPPER[2])
    with pytest.raises(ValueError, match="initial_jp"):
        MockPsm("PSM1", ServoJointModel(), [0.0] * 5, 0.0)
    with pytest.raises(ValueError, match="initial_jp"):
        MockPsm("PSM1", ServoJointModel(), [0.0] * 5 + [float("nan")], 0.0)
    with pytest.raises(TypeError, match="ServoJointModel"):
        MockPsm("PSM1", object(), [0.0] * 6, 0.0)
