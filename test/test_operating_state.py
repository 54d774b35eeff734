"""Tests of the dVRK operating state machine (pure, clock-driven)."""
import pytest

from dvrk_radioguide.robot.operating_state import (
    COMMANDS, DISABLED, ENABLED, ERROR, FAULT, OPERATING_STATE, PAUSED, STATUS, UNDEFINED, WARNING,
    Event, OperatingState, PsmStateMachine, tracking_error_text,
)

TRACKING = "received [PSM1-PID: tracking error, mask (1 for error): 1 1 1 1 1 1 1]"


def kinds(events):
    return [e.kind for e in events]


def op_states(events):
    return [tuple(e.payload) for e in events if e.kind == OPERATING_STATE]


def warnings(events):
    return [e.payload for e in events if e.kind == WARNING]


# Ways to reach each situation of the table (the state text is what warnings quote).
def disabled():
    sm = PsmStateMachine()
    sm.start(0.0)
    return sm


def enabled():
    sm = disabled()
    sm.command("enable", 0.1)
    return sm


def homing():
    sm = enabled()
    sm.command("home", 0.2)
    return sm


def homed():
    sm = homing()
    sm.set_busy(False, 1.8)
    return sm


def moving():
    sm = homed()
    sm.set_busy(True, 2.0)
    return sm


def paused():
    sm = homed()
    sm.command("pause", 2.0)
    return sm


def faulted():
    sm = homed()
    sm.fault(TRACKING, 2.0)
    return sm


SITUATIONS = {
    "DISABLED (DISABLED)": disabled,
    "ENABLED (ENABLED)": enabled,
    "ENABLED (HOMING)": homing,
    "ENABLED (HOMED)": homed,
    "PAUSED (PAUSED)": paused,
    "FAULT (FAULT)": faulted,
}

# What the dVRK 2.2 console does (its operating-state machine as observed), written here independently of the
# module's tables: (situation, command) -> (state, is_homed, is_busy) afterwards, for every pair
# the console accepts. Every other pair must answer with the console's warning and change nothing.
ACCEPTED_OUTCOMES = {
    ("DISABLED (DISABLED)", "enable"): (ENABLED, False, False),
    ("DISABLED (DISABLED)", "disable"): (DISABLED, False, False),
    ("DISABLED (DISABLED)", "unhome"): (DISABLED, False, False),
    ("ENABLED (ENABLED)", "enable"): (ENABLED, False, False),
    ("ENABLED (ENABLED)", "disable"): (DISABLED, False, False),
    ("ENABLED (ENABLED)", "pause"): (PAUSED, False, False),
    ("ENABLED (ENABLED)", "home"): (ENABLED, True, True),
    ("ENABLED (ENABLED)", "unhome"): (ENABLED, False, False),
    ("ENABLED (HOMING)", "enable"): (ENABLED, True, True),
    ("ENABLED (HOMING)", "disable"): (DISABLED, False, False),
    ("ENABLED (HOMING)", "pause"): (PAUSED, True, False),
    ("ENABLED (HOMING)", "home"): (ENABLED, True, True),
    ("ENABLED (HOMING)", "unhome"): (ENABLED, False, False),
    ("ENABLED (HOMED)", "enable"): (ENABLED, True, False),
    ("ENABLED (HOMED)", "disable"): (DISABLED, False, False),
    ("ENABLED (HOMED)", "pause"): (PAUSED, True, False),
    ("ENABLED (HOMED)", "home"): (ENABLED, True, False),
    ("ENABLED (HOMED)", "unhome"): (ENABLED, False, False),
    ("PAUSED (PAUSED)", "disable"): (DISABLED, False, False),
    ("PAUSED (PAUSED)", "pause"): (PAUSED, True, False),
    ("PAUSED (PAUSED)", "resume"): (ENABLED, True, False),
    ("PAUSED (PAUSED)", "unhome"): (PAUSED, False, False),
    ("FAULT (FAULT)", "disable"): (DISABLED, False, False),
    ("FAULT (FAULT)", "unhome"): (FAULT, False, False),
}


@pytest.mark.parametrize("situation", sorted(SITUATIONS))
@pytest.mark.parametrize("command", COMMANDS)
def test_every_state_command_pair(situation, command):
    sm = SITUATIONS[situation]()
    assert sm.state_text == situation
    before = (sm.state, sm.is_homed, sm.is_busy)
    events = sm.command(command, 5.0)
    key = (situation, command)
    if key in ACCEPTED_OUTCOMES:
        assert warnings(events) == []
        assert (sm.state, sm.is_homed, sm.is_busy) == ACCEPTED_OUTCOMES[key]
        expected_op = [] if ACCEPTED_OUTCOMES[key] == before else [ACCEPTED_OUTCOMES[key]]
        assert op_states(events) == expected_op
    else:
        assert events == [Event(WARNING, 'PSM1: command "%s" is not supported in state "%s"'
                                % (command, situation), 5.0)]
        assert (sm.state, sm.is_homed, sm.is_busy) == before


def test_warning_texts_match_the_real_console():
    sm = homed()
    assert warnings(sm.command("resume", 3.0)) == ['PSM1: command "resume" is not supported in state "ENABLED (HOMED)"']
    sm.fault(TRACKING, 3.1)
    assert warnings(sm.command("home", 3.2)) == ['PSM1: command "home" is not supported in state "FAULT (FAULT)"']
    assert sm.not_ready_warning("servo_jp") == "PSM1: servo_jp, arm not ready"
    psm2 = PsmStateMachine("PSM2")
    psm2.start(0.0)
    assert warnings(psm2.command("pause", 0.1)) == [
        'PSM2: command "pause" is not supported in state "DISABLED (DISABLED)"']


def test_unknown_command_is_a_warning_and_changes_nothing():
    sm = enabled()
    assert sm.command("fly", 1.0) == [Event(WARNING, "PSM1: fly doesn't seem to be a valid state_command", 1.0)]
    assert (sm.state, sm.is_homed, sm.is_busy) == (ENABLED, False, False)


def test_start_then_enable_home_busy_idle_sequence():
    sm = PsmStateMachine()
    assert sm.state == UNDEFINED and not sm.can_move()
    assert warnings(sm.command("enable", 0.0)) == ['PSM1: command "enable" is not supported in state "UNDEFINED (UNDEFINED)"']
    events = sm.start(0.5)
    assert events == [Event(OPERATING_STATE, OperatingState(DISABLED, False, False), 0.5),
                      Event(STATUS, "PSM1: current state DISABLED", 0.5)]
    events = sm.command("enable", 1.0)
    assert events == [Event(OPERATING_STATE, OperatingState(ENABLED, False, False), 1.0),
                      Event(STATUS, "PSM1: current state ENABLED", 1.0)]
    assert not sm.can_move()
    events = sm.command("home", 2.0)
    assert events == [Event(OPERATING_STATE, OperatingState(ENABLED, True, True), 2.0),
                      Event(STATUS, "PSM1: current state HOMING", 2.0)]
    assert sm.is_homing and sm.is_homed and sm.is_busy and not sm.can_move()
    events = sm.set_busy(False, 3.6)  # the node's homing trajectory ended
    assert events == [Event(OPERATING_STATE, OperatingState(ENABLED, True, False), 3.6),
                      Event(STATUS, "PSM1: current state HOMED", 3.6)]
    assert sm.can_move() and not sm.is_homing
    # A move_jp, even a zero one: busy then idle, the state stays ENABLED (HOMED).
    assert sm.begin_busy(4.0) == [Event(OPERATING_STATE, OperatingState(ENABLED, True, True), 4.0)]
    assert sm.can_move()  # a new goal may replace the running one
    assert sm.set_busy(True, 4.1) == []
    assert sm.end_busy(4.01) == [Event(OPERATING_STATE, OperatingState(ENABLED, True, False), 4.01)]


def test_events_only_on_change():
    sm = homed()
    assert sm.command("enable", 5.0) == []
    assert sm.command("home", 5.1) == []  # already homed: nothing to do
    assert sm.set_busy(False, 5.2) == []
    sm.command("pause", 5.3)
    assert sm.command("pause", 5.4) == []
    sm.command("disable", 5.5)
    assert sm.command("disable", 5.6) == []
    assert sm.command("unhome", 5.7) == []


def test_fault_and_recovery():
    sm = moving()
    events = sm.fault(tracking_error_text("PSM1", [True] * 7), 3.0)
    assert events == [Event(ERROR, "PSM1: " + TRACKING, 3.0),
                      Event(OPERATING_STATE, OperatingState(FAULT, True, False), 3.0),
                      Event(STATUS, "PSM1: current state FAULT", 3.0)]
    assert not sm.can_move() and not sm.is_busy
    with pytest.raises(ValueError):
        sm.set_busy(True, 3.1)
    assert warnings(sm.command("enable", 3.2)) == ['PSM1: command "enable" is not supported in state "FAULT (FAULT)"']
    # A second error while in FAULT is still reported, the state event is not repeated.
    assert kinds(sm.fault("another error", 3.3)) == [ERROR]
    # Recovery: disable, enable, home.
    assert op_states(sm.command("disable", 4.0)) == [(DISABLED, False, False)]
    assert op_states(sm.command("enable", 4.1)) == [(ENABLED, False, False)]
    assert op_states(sm.command("home", 4.2)) == [(ENABLED, True, True)]
    assert op_states(sm.set_busy(False, 5.8)) == [(ENABLED, True, False)]
    assert sm.can_move()


def test_tracking_error_text_formats_the_mask():
    assert tracking_error_text("PSM2", [False, True, False, False, False, False, False]) == \
        "received [PSM2-PID: tracking error, mask (1 for error): 0 1 0 0 0 0 0]"


def test_disable_and_unhome_clear_homed_and_stop_motion():
    sm = moving()
    assert op_states(sm.command("disable", 3.0)) == [(DISABLED, False, False)]
    assert op_states(sm.command("enable", 3.1)) == [(ENABLED, False, False)]
    assert not sm.can_move()  # enabling again does not make the arm homed
    sm = moving()
    assert op_states(sm.command("unhome", 3.0)) == [(ENABLED, False, False)]
    assert not sm.is_busy and not sm.can_move()
    sm = homing()
    sm.command("unhome", 0.5)
    assert not sm.is_homing and not sm.is_busy and not sm.is_homed


def test_pause_stops_motion_and_resume_keeps_homed():
    sm = moving()
    assert op_states(sm.command("pause", 3.0)) == [(PAUSED, True, False)]
    assert not sm.can_move()
    assert sm.set_busy(False, 3.1) == []  # the node's late end-of-move changes nothing
    assert op_states(sm.command("resume", 4.0)) == [(ENABLED, True, False)]
    assert sm.can_move()


def test_rejected_motion_warnings_are_throttled_like_the_dvrk():
    sm = disabled()
    texts = []
    for k in range(31):  # one servo_jp every 0.1 s for 3 s
        texts.append(warnings(sm.motion_rejected("servo_jp", 10.0 + 0.1 * k)))
    emitted = [(k, t) for k, t in enumerate(texts) if t]
    assert emitted[0] == (0, ["PSM1: servo_jp, arm not ready"])
    # Next message only after more than 2 s, counting the rejections so far.
    assert emitted[1][0] == 21 and emitted[1][1] == ["PSM1: servo_jp, arm not ready (21 errors)"]
    assert len(emitted) == 2
    # Becoming ready resets the count: the next rejection is reported at once, plain.
    sm.command("enable", 20.0)
    sm.command("home", 20.1)
    sm.set_busy(False, 21.7)
    sm.command("disable", 22.0)
    assert warnings(sm.motion_rejected("move_jp", 22.1)) == ["PSM1: move_jp, arm not ready"]


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        PsmStateMachine("")
    sm = PsmStateMachine()
    with pytest.raises(ValueError):
        sm.fault("too early", 0.0)
    sm.start(0.0)
    with pytest.raises(ValueError):
        sm.start(1.0)
    with pytest.raises(ValueError):
        sm.command("enable", float("nan"))
    with pytest.raises(ValueError):
        sm.command("enable", None)
    with pytest.raises(ValueError):
        sm.fault("", 1.0)
    with pytest.raises(ValueError):
        sm.set_busy(True, 1.0)  # DISABLED
