"""The GRBL driver's stops and faults (alarms, resets, lost or silent boards) against the fake GRBL 1.1 board on a
real pseudo-terminal."""

import threading
import time

import pytest
from grbl_helpers import FAST, eventually, jog_lines

from hardware.grbl.config import GrblConfig
from hardware.grbl.driver import GrblRobot
from hardware.grbl.fake import FakeGrbl
from hardware.grbl.fake_board import configured_settings
from hardware.grbl.protocol import GrblError
from hardware.robot import RobotFault


def test_stop_cancels_the_jog_without_reset(fake, robot):
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog" and fake.mpos[0] > 0.5)
    robot.stop()
    assert fake.state == "Idle" and not fake.moving
    stopped_at = fake.mpos[0]
    assert 0.5 < stopped_at < 0.5 + robot.config.max_queued_mm + 2.0
    assert b"\x85" in fake.received_realtime()
    assert fake.received.count(b"\x18") == 1  # only the reset at connect
    assert robot.status().alarm is None
    time.sleep(0.2)
    assert fake.mpos[0] == stopped_at  # nothing was left queued
    robot.move(0.5, 0.0)  # and the robot still works
    robot.wait_idle(timeout=5.0)
    assert fake.mpos[0] == pytest.approx(stopped_at + 0.5, abs=1e-3)


def test_stop_resends_cancel_for_lines_still_in_the_rx_buffer(fake):
    # A slow board: jog lines wait in its RX buffer, get planned after the first 0x85, and must be cancelled too.
    config = GrblConfig(jog_chunk_mm=0.1, max_queued_mm=2.0, **FAST)
    fake.reply_delay_s = 0.05
    with GrblRobot(fake.port, config) as robot:
        robot.move(10.0, 0.0)
        eventually(lambda: fake.state == "Jog" and len(fake._rx) > 0)
        robot.stop()
        assert fake.state == "Idle" and not fake.moving and not fake._rx
        assert fake.received_realtime().count(b"\x85") >= 2
        stopped_at = fake.mpos[0]
        time.sleep(0.3)
        assert fake.mpos[0] == stopped_at
        assert fake.received.count(b"\x18") == 1


def test_stop_escalates_to_soft_reset_when_cancel_is_ignored(fake):
    # One long jog queued (large chunks) on a board that ignores 0x85: only a soft reset can stop it.
    config = GrblConfig(stop_timeout_s=0.3, jog_chunk_mm=10.0, max_queued_mm=10.0, **FAST)
    with GrblRobot(fake.port, config) as robot:
        fake.ignore_jog_cancel = True
        robot.move(20.0, 0.0)
        eventually(lambda: fake.state == "Jog")
        robot.stop()
        assert fake.received.count(b"\x18") == 2  # connect + escalation
        assert not fake.moving
        status = robot.status()
        assert "ALARM:3" in status.alarm and status.position_known is False
        with pytest.raises(RobotFault, match="alarm"):
            robot.move(1.0, 0.0)
        assert "$X" not in fake.received_lines()  # never unlocked behind the operator's back
        robot.unlock()
        assert fake.received_lines()[-1] == "$X"
        assert robot.status().alarm is None
        robot.move(0.5, 0.0)
        robot.wait_idle(timeout=5.0)


def test_alarm_is_reported_and_blocks_motion_until_unlock(fake, robot):
    fake.trigger_alarm(1)
    eventually(lambda: robot.status().alarm is not None)
    assert robot.status().alarm.startswith("ALARM:1 (Hard limit")
    with pytest.raises(GrblError, match="ALARM:1"):
        robot.move(1.0, 0.0)
    time.sleep(0.3)  # a few status polls later the alarm is still latched: GRBL still says Alarm
    assert robot.status().state == "Alarm" and robot.status().alarm is not None
    assert "$X" not in fake.received_lines()
    resets = fake.received.count(b"\x18")
    robot.unlock()  # a hard limit is a critical alarm: reset first, then $X
    assert fake.received.count(b"\x18") == resets + 1 and fake.received_lines()[-1] == "$X"
    assert robot.status().alarm is None and robot.status().state == "Idle"


def test_non_critical_alarm_unlocks_without_reset(fake, robot):
    fake.trigger_alarm(9)  # homing fail: plain Alarm state
    eventually(lambda: robot.status().alarm is not None)
    resets = fake.received.count(b"\x18")
    robot.unlock()
    assert fake.received.count(b"\x18") == resets
    assert robot.status().alarm is None


def test_unsolicited_banner_makes_position_unknown_and_drops_motion(fake, robot):
    robot.set_origin()
    robot.move(0.5, 0.0)
    robot.wait_idle(timeout=5.0)
    assert robot.status().position_known and robot.status().advance_mm == pytest.approx(0.5, abs=1e-3)
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog")
    fake.power_cycle()
    eventually(lambda: not robot.status().position_known)
    status = robot.status()
    assert status.advance_mm is None and status.rotate_deg is None
    assert any("unsolicited banner" in event for event in robot.events)
    time.sleep(0.3)
    assert not fake.moving  # the rest of the move was not sent after the reset
    assert "$X" not in fake.received_lines()


def test_soft_limit_error_15_is_reported_and_stops_feeding(fake):
    settings = configured_settings()
    settings.update({22: 1, 20: 1, 130: 2.0})
    fake.settings = settings
    fake.state = "Alarm"  # homing enabled: boots locked
    config = GrblConfig(grbl_soft_limits=True, max_travel_mm=2.0, **FAST)
    with GrblRobot(fake.port, config) as robot:
        assert robot.status().alarm is not None and robot.status().state == "Alarm"
        robot.unlock()
        robot.move(1.0, 0.0)  # machine space is [-2, 0]: +X is past the soft limit
        eventually(lambda: robot.last_error is not None)
        assert "error:15" in robot.last_error
        robot.wait_idle(timeout=5.0)
        sent = jog_lines(fake)
        assert 1 <= len(sent) <= 2  # at most what the pacing had queued; the rest of the move was dropped
        assert fake.mpos[0] == 0.0
        robot.move(-1.0, 0.0)
        robot.wait_idle(timeout=5.0)
        assert robot.machine_position()[0] == pytest.approx(-1.0, abs=1e-3)


def test_serial_loss_mid_move_is_a_fault_not_a_hang(fake, robot):
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog")
    fake.disconnect()
    eventually(lambda: not robot.status().connected)
    status = robot.status()
    assert status.state == "Disconnected" and "serial connection lost" in status.alarm
    with pytest.raises(RobotFault, match="reconnect"):
        robot.move(1.0, 0.0)
    robot.stop()  # returns at once on a dead port
    robot.emergency_stop()
    robot.disconnect()
    with FakeGrbl() as replacement:  # the cable is plugged back in (a new device node)
        robot.port = replacement.port
        robot.connect()
        assert robot.status().connected and robot.status().alarm is None
        assert robot.status().position_known is False
        robot.disconnect()


def test_board_that_stops_answering_becomes_a_fault(fake, robot):
    fake.responder = "silent"
    eventually(lambda: robot.status().alarm is not None, timeout=5.0)
    assert "not answering" in robot.status().alarm
    assert not robot.status().connected


def test_reconnect_to_the_same_board_resets_and_forgets_the_position(fake, robot):
    robot.set_origin()
    assert robot.status().position_known
    robot.disconnect()
    robot.connect()
    assert robot.status().position_known is False
    assert fake.received.count(b"\x18") == 2


def test_garbled_lines_are_counted_and_ignored(fake, robot):
    fake.push(b"<Idle|MPos:1.0,2\r\n<Jgo|MPos:0,0,0>\r\n\xff\xfe\r\n")
    eventually(lambda: robot.garbled_lines >= 3)
    robot.move(0.5, 0.0)
    robot.wait_idle(timeout=5.0)
    assert robot.machine_position()[0] == pytest.approx(0.5, abs=1e-3)


def test_emergency_stop_resets_at_once(fake, robot):
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog")
    robot.emergency_stop()
    assert not fake.moving
    assert fake.received.count(b"\x18") == 2
    eventually(lambda: robot.status().alarm is not None)
    assert "ALARM:3" in robot.status().alarm
    assert robot.status().position_known is False


def test_hold_on_the_board_drops_the_rest_of_the_move(fake, robot):
    robot.move(20.0, 0.0)
    eventually(lambda: fake.state == "Jog" and fake.mpos[0] > 0.5)
    fake.feed_hold()  # the hold button on the CNC shield: GRBL cancels the jog
    eventually(lambda: any("short of its target" in event for event in robot.events))
    robot.wait_idle(timeout=5.0)
    stopped_at = fake.mpos[0]
    assert stopped_at < 5.0
    time.sleep(0.3)
    assert fake.mpos[0] == stopped_at and not fake.moving


def test_write_failure_is_a_fault_not_a_deadlock(fake, robot):
    def broken_write(data):
        raise OSError(5, "Input/output error")

    robot._serial.write = broken_write
    robot.move(1.0, 0.0)  # the control thread's next write fails
    eventually(lambda: robot._fault is not None, timeout=5.0)
    results = []
    probe = threading.Thread(target=lambda: results.append(robot.status()), daemon=True)
    probe.start()
    probe.join(timeout=5.0)
    assert results, "status() blocked: the driver deadlocked on a failed write"
    assert results[0].state == "Disconnected" and "Input/output error" in results[0].alarm
    robot.stop()
    robot.emergency_stop()  # neither raises on a dead port
