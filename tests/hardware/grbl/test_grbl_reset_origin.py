"""Board resets, power cycles, position jumps, alarms, a vanishing port and the origin: the GRBL driver on
the fake GRBL 1.1 board over a real pseudo-terminal (and `splineformer robot zero` as a real process)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from grbl_helpers import FAST, eventually, jog_lines

from hardware.grbl.config import GrblConfig
from hardware.grbl.driver import GrblRobot
from hardware.grbl.fake import FakeGrbl
from hardware.grbl.fake_board import BANNER
from hardware.grbl.protocol import JOG_CANCEL, GrblError

REPO = Path(__file__).resolve().parents[3]
SET_ORIGIN_LINE = "G10 L20 P1 X0 Y0"


def lost(robot):
    return robot.status().position_lost or ""


def test_connect_banners_are_not_position_losses(fake, robot):
    assert robot.position_losses == 0 and robot.position_lost is None
    robot.move(0.5, 0.0)  # moves are allowed after a first connect (position unknown, nothing lost)
    robot.wait_idle(timeout=5.0)
    assert robot.machine_position()[0] == pytest.approx(0.5, abs=1e-3)


def test_reset_mid_jog_is_latched_and_moves_refused_until_the_origin_is_set(fake, robot):
    robot.set_origin()
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog" and fake.mpos[0] > 0.5)
    fake.power_cycle()  # reset button / brown-out: back Idle at MPos 0, unsolicited banner
    eventually(lambda: "robot reset: position unknown" in lost(robot))
    status = robot.status()
    assert not status.position_known and status.advance_mm is None and robot.position_losses == 1
    assert any("robot reset: position unknown" in text for _, text in robot.notices_after(0))
    with pytest.raises(GrblError, match="set the origin before moving"):
        robot.move(1.0, 0.0)
    time.sleep(0.3)
    assert not fake.moving and fake.mpos[0] == 0.0  # nothing of the old move was sent after the reset
    robot.set_origin()  # the operator acknowledges: the wire is at the access
    assert robot.status().position_known and robot.status().position_lost is None
    robot.move(1.0, 0.0)
    robot.wait_idle(timeout=5.0)
    assert robot.status().advance_mm == pytest.approx(1.0, abs=1e-3)


def test_power_cycle_keeps_the_travel_window_where_the_operator_set_it(fake):
    config = GrblConfig(advance_limits_mm=(-5.0, 10.0), **FAST)
    with GrblRobot(fake.port, config) as robot:
        robot.move(3.0, 0.0)
        robot.wait_idle(timeout=5.0)
        robot.set_origin()  # origin at machine X 3
        robot.move(4.0, 0.0)
        robot.wait_idle(timeout=5.0)
        assert robot.travel_window()[0] == pytest.approx((-2.0, 13.0), abs=1e-3)
        fake.power_cycle()  # MPos back to 0 where the robot stands, 4 mm past the origin
        eventually(lambda: lost(robot) != "")
        eventually(lambda: robot.machine_position() == (0.0, 0.0))
        # Re-centred on where it stopped would be (-5, 10); the window stays 4 mm behind the robot.
        assert robot.travel_window()[0] == pytest.approx((-9.0, 6.0), abs=1e-3)


def test_unsolicited_banner_of_a_board_that_kept_its_position_keeps_the_window(fake, robot):
    robot.move(2.0, 0.0)
    robot.wait_idle(timeout=5.0)
    robot.set_origin()
    window = robot.travel_window()
    fake.push(f"\r\n{BANNER}\r\n")  # a soft reset by someone else: GRBL keeps MPos
    eventually(lambda: "unsolicited banner" in lost(robot))
    robot._request_status(1.0)
    assert robot.travel_window()[0] == pytest.approx(window[0]) and robot.travel_window()[1] == pytest.approx(window[1])


def test_position_jump_without_a_banner_is_detected_and_stops_the_board(fake, robot):
    robot.set_origin()
    robot.move(4.0, 0.0)
    robot.wait_idle(timeout=5.0)
    fake.clear_received()
    fake.power_cycle(send_banner=False)  # the banner lost on the line: only MPos 4 -> 0 shows the reset
    eventually(lambda: "position jumped" in lost(robot))
    assert lost(robot).startswith("robot reset: position unknown")
    assert "X 4.000 -> 0.000 mm" in lost(robot)
    # Written before the loss is reported; the fake board reads it off the pty a moment later.
    eventually(lambda: JOG_CANCEL in fake.received_realtime(), timeout=2.0, message="no jog cancel sent")
    assert not robot.status().position_known


def test_commanded_moves_back_and_forth_are_not_a_jump(fake, robot):
    robot.set_origin()
    for index in range(40):  # quick reversals, as a jogging operator would
        robot.move(0.5 if index % 2 == 0 else -0.5, 3.0 if index % 4 < 2 else -3.0)
        time.sleep(0.02)
    robot.wait_idle(timeout=10.0)
    assert robot.position_lost is None and robot.status().position_known
    assert len(jog_lines(fake)) > 10


def test_alarm_message_is_a_notice_and_unlock_sends_x(fake, robot):
    fake.trigger_alarm(1)  # hard limit: ALARM:1, then [MSG:Reset to continue]
    eventually(lambda: robot.status().alarm is not None)
    assert "ALARM:1" in robot.status().alarm
    eventually(lambda: any("[MSG:Reset to continue]" in text for _, text in robot.notices_after(0)))
    with pytest.raises(GrblError, match="alarm"):
        robot.move(1.0, 0.0)
    assert "$X" not in fake.received_lines()
    robot.unlock()  # the operator confirmed: soft reset (critical alarm), then $X
    assert "$X" in fake.received_lines() and fake.state == "Idle"
    assert robot.status().alarm is None
    assert robot.position_lost is None  # the host asked for that reset
    eventually(lambda: any("Caution: Unlocked" in text for _, text in robot.notices_after(0)))


def test_reconnect_after_the_port_vanished(tmp_path):
    with FakeGrbl(link=tmp_path / "ttyACM0") as board:
        robot = GrblRobot(board.port, GrblConfig(**FAST))
        robot.connect()
        try:
            robot.set_origin()
            robot.move(2.0, 0.0)
            robot.wait_idle(timeout=5.0)
            board.unplug()  # the USB cable is pulled: the device node disappears
            eventually(lambda: not robot.status().connected)
            assert robot.status().state == "Disconnected"
            assert lost(robot).startswith("robot connection lost: position unknown")
            with pytest.raises(GrblError, match="reconnect"):
                robot.move(1.0, 0.0)
            with pytest.raises(GrblError, match="cannot open serial port"):
                robot.reconnect()  # not back yet: one clear error, no hang
            board.replug()  # plugged back in: the Uno lost power, MPos 0
            robot.reconnect()
            status = robot.status()
            assert status.connected and status.alarm is None and not status.position_known
            assert "connection lost" in status.position_lost  # still to be acknowledged by setting the origin
            assert robot.travel_window()[0] == pytest.approx((-302.0, 298.0), abs=1e-3)  # kept, not re-centred
            robot.set_origin()
            robot.move(1.0, 0.0)
            robot.wait_idle(timeout=5.0)
            assert board.mpos[0] == pytest.approx(1.0, abs=1e-3)
        finally:
            robot.disconnect()


def test_reconnect_to_a_board_that_kept_its_position_keeps_the_window(fake, robot):
    robot.move(1.0, 0.0)
    robot.wait_idle(timeout=5.0)
    robot.set_origin()
    robot.move(2.0, 0.0)
    robot.wait_idle(timeout=5.0)
    window = robot.travel_window()
    robot.reconnect()
    assert robot.status().position_lost == "robot reconnected: position unknown"
    assert robot.travel_window()[0] == pytest.approx(window[0]) and robot.travel_window()[1] == pytest.approx(window[1])
    assert robot.position_losses == 1


def test_set_origin_writes_g54_on_the_board(fake, robot):
    robot.move(1.5, -6.0)
    robot.wait_idle(timeout=5.0)
    robot.set_origin()
    assert SET_ORIGIN_LINE in fake.received_lines()
    assert fake.wco[:2] == pytest.approx([1.5, -6.0], abs=1e-3)
    eventually(lambda: robot.work_position() is not None and robot.work_position() == pytest.approx((0.0, 0.0)))
    assert robot.status().advance_mm == pytest.approx(0.0) and robot.status().position_known


def test_set_origin_in_alarm_is_refused_with_the_reason(fake, robot):
    fake.trigger_alarm(3)
    eventually(lambda: robot.status().alarm is not None)
    with pytest.raises(GrblError, match="alarm"):
        robot.set_origin()
    assert SET_ORIGIN_LINE not in fake.received_lines() and not robot.status().position_known


def splineformer(*args, timeout=60):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "console.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


def test_robot_zero_cli_sets_the_origin_on_the_board(fake):
    fake.mpos = [12.5, -30.0, 0.0]
    result = splineformer("robot", "zero", "--port", fake.port, "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["origin_machine_mm"] == 12.5 and record["origin_machine_deg"] == -30.0
    assert record["position_known"] is True and record["work_advance_mm"] == pytest.approx(0.0)
    assert SET_ORIGIN_LINE in fake.received_lines() and "$X" not in fake.received_lines()
    assert fake.wco[:2] == pytest.approx([12.5, -30.0])
    status = json.loads(splineformer("robot", "status", "--port", fake.port, "--json").stdout)
    assert status["work_advance_mm"] == pytest.approx(0.0) and status["advance_mm"] == 12.5


def test_robot_zero_cli_refuses_in_alarm(fake):
    fake.state = "Alarm"
    result = splineformer("robot", "zero", "--port", fake.port)
    assert result.returncode != 0
    assert "robot in alarm" in result.stderr and SET_ORIGIN_LINE not in fake.received_lines()
