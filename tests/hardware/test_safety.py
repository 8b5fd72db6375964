"""The safety layer: clamps, rate limits, travel window, watchdog, latched emergency stop, stop wins."""

import threading
import time

import pytest

from hardware.robot import Robot, RobotStatus
from hardware.safety import SafetyConfig, SafetyLayer


class RecordingRobot(Robot):
    """Records calls; optionally knows its position; `move_delay_s` makes moves slow (to race stops)."""

    def __init__(self, position=None, move_delay_s=0.0):
        self.calls = []
        self.position = position  # (advance_mm, rotate_deg) or None = unknown
        self.move_delay_s = move_delay_s
        self.lock = threading.Lock()

    def connect(self):
        self.calls.append(("connect",))

    def disconnect(self):
        self.calls.append(("disconnect",))

    def status(self):
        known = self.position is not None
        return RobotStatus(
            connected=True,
            state="Idle",
            advance_mm=self.position[0] if known else None,
            rotate_deg=self.position[1] if known else None,
            position_known=known,
        )

    def move(self, advance_mm, rotate_deg):
        if self.move_delay_s:
            time.sleep(self.move_delay_s)
        with self.lock:
            self.calls.append(("move", advance_mm, rotate_deg))
            if self.position is not None:
                self.position = (self.position[0] + advance_mm, self.position[1] + rotate_deg)

    def stop(self):
        with self.lock:
            self.calls.append(("stop",))

    def emergency_stop(self):
        with self.lock:
            self.calls.append(("estop",))

    def kinds(self):
        return [call[0] for call in self.calls]


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def layer(robot=None, clock=None, **config):
    return SafetyLayer(
        robot or RecordingRobot(), SafetyConfig(**config), clock=clock or Clock(), watchdog_thread=False
    )


def test_commands_are_clamped_to_one_step():
    robot = RecordingRobot()
    safety = layer(robot)
    forwarded = safety.move(10.0, -100.0, source="policy")
    assert (forwarded.advance_mm, forwarded.rotate_deg) == (2.0, -15.0)
    assert robot.calls == [("move", 2.0, -15.0)]
    assert [event.kind for event in safety.events] == ["clamped"]
    assert safety.events[0].source == "policy"


def test_rate_limit_bounds_the_sustained_speed():
    clock = Clock()
    robot = RecordingRobot()
    safety = layer(robot, clock, max_advance_speed_mm_s=10.0, max_rotate_speed_deg_s=60.0)
    assert safety.move(2.0, 15.0) is not None  # the first full step is allowed (bucket starts full)
    clock.now += 0.1  # 0.1 s later: 1 mm and 6 deg have refilled
    forwarded = safety.move(2.0, 15.0)
    assert forwarded.advance_mm == pytest.approx(1.0) and forwarded.rotate_deg == pytest.approx(6.0)
    assert safety.move(2.0, 0.0) is None  # no time passed: nothing left
    total = 0.0
    for _ in range(100):  # 100 commands over 1 s cannot move more than 10 mm (+ the initial burst)
        clock.now += 0.01
        forwarded = safety.move(2.0, 0.0)
        total += forwarded.advance_mm if forwarded else 0.0
    assert total == pytest.approx(10.0, abs=1e-6)


def test_travel_window_applies_when_position_known():
    robot = RecordingRobot(position=(299.0, 715.0))
    clock = Clock()
    safety = layer(robot, clock)
    forwarded = safety.move(2.0, 15.0)
    assert forwarded.advance_mm == pytest.approx(1.0) and forwarded.rotate_deg == pytest.approx(5.0)
    clock.now += 1.0
    assert safety.move(1.0, 1.0) is None  # at both limits: nothing goes out
    clock.now += 1.0
    assert safety.move(-1.0, -1.0) is not None  # moving back is allowed
    unknown = layer(RecordingRobot(position=None))
    assert unknown.move(2.0, 0.0).advance_mm == 2.0  # unknown position: the robot's own limits apply


def test_emergency_stop_latches_until_reset():
    robot = RecordingRobot()
    clock = Clock()
    safety = layer(robot, clock)
    safety.emergency_stop(source="joystick")
    assert robot.kinds() == ["estop", "stop"]
    assert safety.estop_latched and "emergency stop latched" in safety.status().alarm
    clock.now += 1.0
    assert safety.move(1.0, 0.0) is None
    assert "move" not in robot.kinds()
    safety.reset_emergency_stop(source="operator")
    assert safety.status().alarm is None
    assert safety.move(1.0, 0.0) is not None
    assert robot.kinds()[-1] == "move"


def test_watchdog_stops_a_robot_whose_commands_stopped():
    robot = RecordingRobot()
    clock = Clock()
    safety = layer(robot, clock, watchdog_timeout_s=0.5)
    assert not safety.check_watchdog()  # never moved: nothing to stop
    safety.move(1.0, 0.0)
    clock.now += 0.4
    assert not safety.check_watchdog()
    safety.heartbeat(source="joystick")  # alive, holding still
    clock.now += 0.4
    assert not safety.check_watchdog()
    clock.now += 0.2
    assert safety.check_watchdog()
    assert robot.kinds() == ["move", "stop"]
    assert safety.events[-2].kind == "watchdog"
    clock.now += 5.0
    assert not safety.check_watchdog()  # fires once, not every check


def test_watchdog_thread_stops_the_robot():
    robot = RecordingRobot()
    safety = SafetyLayer(robot, SafetyConfig(watchdog_timeout_s=0.1, watchdog_check_s=0.01))
    try:
        safety.move(1.0, 0.0)
        deadline = time.monotonic() + 5.0
        while "stop" not in robot.kinds() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert robot.kinds() == ["move", "stop"]
    finally:
        safety.close()


def test_a_stop_wins_over_racing_moves():
    robot = RecordingRobot(move_delay_s=0.5)
    safety = layer(robot, watchdog_timeout_s=10.0)
    results = {}
    first = threading.Thread(target=lambda: results.update(first=safety.move(1.0, 0.0)))
    first.start()
    while not safety._move_lock.locked():  # the first move is inside the robot call
        time.sleep(0.001)
    second = threading.Thread(target=lambda: results.update(second=safety.move(1.0, 0.0)))
    second.start()  # waits behind the first
    time.sleep(0.15)
    safety.stop(source="console")
    first.join()
    second.join()
    assert results["second"] is None  # issued before the stop, still waiting: dropped
    assert robot.kinds() == ["stop", "move", "stop"]  # the move that slipped through was stopped again
    assert safety.move(1.0, 0.0) is not None  # moves issued after the stop are normal moves


def test_bad_input_and_config_are_named():
    safety = layer()
    with pytest.raises(ValueError, match="policy: move needs finite values"):
        safety.move(float("nan"), 0.0, source="policy")
    with pytest.raises(ValueError, match="watchdog_timeout_s"):
        SafetyConfig(watchdog_timeout_s=0.0)
    with pytest.raises(ValueError, match="advance_limits_mm"):
        SafetyConfig(advance_limits_mm=(1.0, -1.0))


def test_context_manager_stops_and_disconnects():
    robot = RecordingRobot()
    with layer(robot) as safety:
        safety.move(0.5, 0.0)
    assert robot.kinds() == ["connect", "move", "stop", "disconnect"]


def test_operator_actions_pass_through_to_the_robot():
    class LockedRobot(RecordingRobot):
        def unlock(self):
            self.calls.append(("unlock",))

        def set_origin(self):
            self.calls.append(("set_origin",))

    robot = LockedRobot()
    safety = layer(robot)
    safety.emergency_stop()
    safety.unlock(source="console")
    assert safety.estop_latched  # unlocking the robot does not release the safety latch
    safety.set_origin(source="console")
    assert robot.kinds()[-2:] == ["unlock", "set_origin"]
    layer(RecordingRobot()).unlock()  # robots without a lock: nothing to do
