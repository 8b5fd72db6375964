"""The console's mode machine: allowed transitions, the STOP latch, human override, faults."""

import itertools

import pytest

from console.modes import ALLOWED_TRANSITIONS, Mode, ModeMachine


def machine_in(mode: Mode) -> ModeMachine:
    m = ModeMachine()
    if mode is Mode.TELEOP:
        m.request_teleop()
    elif mode is Mode.AUTONOMOUS:
        m.request_autonomy(ready=True)
    elif mode is Mode.STOPPED:
        m.stop()
    assert m.mode is mode
    return m


def test_starts_idle_and_nobody_may_move():
    m = ModeMachine()
    assert m.mode is Mode.IDLE
    assert not m.operator_may_move() and not m.policy_may_move()


def test_only_the_mode_decides_who_moves():
    assert machine_in(Mode.TELEOP).operator_may_move()
    assert not machine_in(Mode.TELEOP).policy_may_move()
    assert machine_in(Mode.AUTONOMOUS).policy_may_move()
    assert not machine_in(Mode.AUTONOMOUS).operator_may_move()
    stopped = machine_in(Mode.STOPPED)
    assert not stopped.operator_may_move() and not stopped.policy_may_move()


@pytest.mark.parametrize("mode", [Mode.IDLE, Mode.TELEOP, Mode.AUTONOMOUS])
def test_stop_latches_from_every_mode(mode):
    m = machine_in(mode)
    assert m.stop("STOP pressed").mode is Mode.STOPPED
    # Nothing but reset_stop leaves STOPPED.
    assert m.request_teleop().accepted is False
    assert m.request_autonomy(ready=True).accepted is False
    assert m.request_idle().accepted is False
    assert m.operator_input("joystick").accepted is False
    assert m.fault("robot lost").accepted is False
    assert m.mode is Mode.STOPPED
    assert m.reset_stop().mode is Mode.IDLE  # never straight back into motion


def test_reset_stop_can_be_refused():
    m = machine_in(Mode.STOPPED)
    t = m.reset_stop(allowed=False, why_not="inference worker died")
    assert not t.accepted and "inference worker died" in t.reason
    assert m.mode is Mode.STOPPED
    assert m.reset_stop().mode is Mode.IDLE


def test_reset_stop_outside_stopped_does_nothing():
    m = machine_in(Mode.TELEOP)
    assert m.reset_stop().accepted is False
    assert m.mode is Mode.TELEOP


def test_human_override_during_autonomy():
    m = machine_in(Mode.AUTONOMOUS)
    t = m.operator_input("joystick")
    assert m.mode is Mode.TELEOP and t.previous is Mode.AUTONOMOUS
    assert "override" in t.reason


def test_operator_input_in_idle_starts_teleop():
    m = ModeMachine()
    m.operator_input("jog button")
    assert m.mode is Mode.TELEOP


def test_autonomy_refused_when_not_ready():
    m = machine_in(Mode.TELEOP)
    t = m.request_autonomy(ready=False, why_not="no fresh frame")
    assert not t.accepted and "no fresh frame" in t.reason
    assert m.mode is Mode.TELEOP


@pytest.mark.parametrize("mode", [Mode.AUTONOMOUS, Mode.TELEOP])
def test_fault_holds_still_in_idle(mode):
    m = machine_in(mode)
    t = m.fault("robot lost")
    assert m.mode is Mode.IDLE and t.reason == "robot lost"
    assert m.reason == "robot lost"


def test_autonomy_fault_only_stops_autonomy():
    m = machine_in(Mode.TELEOP)
    assert m.autonomy_fault("low confidence").accepted is False
    assert m.mode is Mode.TELEOP
    m = machine_in(Mode.AUTONOMOUS)
    m.autonomy_fault("stale frame")
    assert m.mode is Mode.IDLE


def test_listeners_see_changes_and_refusals():
    seen = []
    m = ModeMachine(on_change=seen.append)
    m.request_teleop()
    m.stop()
    m.request_teleop()  # refused
    assert [(t.previous, t.mode, t.accepted) for t in seen] == [
        (Mode.IDLE, Mode.TELEOP, True),
        (Mode.TELEOP, Mode.STOPPED, True),
        (Mode.STOPPED, Mode.STOPPED, False),
    ]


def test_transition_table_is_closed_and_stopped_needs_reset():
    assert set(ALLOWED_TRANSITIONS) == set(Mode)
    for source, targets in ALLOWED_TRANSITIONS.items():
        assert source not in targets
        assert targets <= set(Mode)
    assert ALLOWED_TRANSITIONS[Mode.STOPPED] == {Mode.IDLE}
    for mode in (Mode.IDLE, Mode.TELEOP, Mode.AUTONOMOUS):
        assert Mode.STOPPED in ALLOWED_TRANSITIONS[mode]


def test_random_sequences_never_leave_stopped_without_reset():
    calls = ["request_teleop", "request_idle", "operator_input", "fault", "autonomy_fault"]
    for sequence in itertools.product(calls, repeat=3):
        m = machine_in(Mode.STOPPED)
        for name in sequence:
            method = getattr(m, name)
            method("x") if name in ("fault", "autonomy_fault", "operator_input") else method()
        assert m.mode is Mode.STOPPED, sequence
