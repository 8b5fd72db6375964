"""The GRBL driver against the fake GRBL 1.1 board on a real pseudo-terminal, asserting the exact bytes sent."""

import time

import pytest
from grbl_helpers import FAST, jog_lines

from hardware.grbl.config import GrblConfig
from hardware.grbl.driver import GrblRobot
from hardware.grbl.fake import FakeGrbl
from hardware.grbl.fake_board import FACTORY_SETTINGS
from hardware.grbl.protocol import GrblError, GrblSettingsMismatch, GrblTimeout


def test_connect_resets_reads_settings_and_position_is_unknown(fake, robot):
    assert fake.received[:4] == b"\x18$$\n"
    assert robot.banner == "Grbl 1.1h ['$' for help]"
    assert robot.settings[100] == 100.0 and robot.settings[101] == 2.222
    status = robot.status()
    assert status.connected and status.state == "Idle"
    assert status.position_known is False and status.advance_mm is None and status.rotate_deg is None
    assert status.alarm is None
    assert fake.received_lines() == ["$$"]  # nothing else, and never $X


def test_wrong_settings_are_refused_with_the_setting_named(fake):
    fake.settings = dict(FACTORY_SETTINGS)
    robot = GrblRobot(fake.port, GrblConfig(**FAST))
    with pytest.raises(GrblSettingsMismatch, match=r"\$100=250.000 \(expected 100.000\)"):
        robot.connect()
    assert robot.status().connected is False
    unchecked = GrblRobot(fake.port, GrblConfig(**FAST), check_settings=False)
    unchecked.connect()
    assert unchecked.settings[100] == 250.0
    unchecked.disconnect()


@pytest.mark.parametrize(("responder", "heard"), [("silent", "heard nothing"), ("chatter", "not GRBL")])
def test_device_that_is_not_grbl_gives_a_clear_error(responder, heard):
    with FakeGrbl(responder=responder) as board:
        robot = GrblRobot(board.port, GrblConfig(banner_timeout_s=0.5))
        with pytest.raises(GrblTimeout, match=f"no GRBL banner.*{heard}"):
            robot.connect()


def test_missing_port_is_a_one_line_error():
    robot = GrblRobot("/dev/does-not-exist-grbl")
    with pytest.raises(GrblError, match="cannot open serial port /dev/does-not-exist-grbl"):
        robot.connect()


def test_move_is_sent_as_interleaved_one_axis_jogs(fake, robot):
    robot.move(1.2, 7.0)
    robot.wait_idle(timeout=10.0)
    assert jog_lines(fake) == [
        "$J=G91 G21 X0.400 F600",
        "$J=G91 G21 Y2.333 F3600",
        "$J=G91 G21 X0.400 F600",
        "$J=G91 G21 Y2.333 F3600",
        "$J=G91 G21 X0.400 F600",
        "$J=G91 G21 Y2.333 F3600",
    ]
    x, y = robot.machine_position()
    assert x == pytest.approx(1.2, abs=1e-3) and y == pytest.approx(7.0, abs=2e-3)
    assert fake.received_lines().count("$X") == 0


def test_move_action_scales_to_2_mm_and_15_deg(fake, robot):
    robot.move_action((1.0, -1.0))
    robot.wait_idle(timeout=10.0)
    x, y = robot.machine_position()
    assert x == pytest.approx(2.0, abs=1e-3) and y == pytest.approx(-15.0, abs=1e-3)


def test_character_counting_never_overflows_the_rx_buffer(fake):
    # Tiny chunks and a generous queue bound make the driver stream many lines; a slow board keeps them waiting.
    config = GrblConfig(jog_chunk_mm=0.05, max_queued_mm=50.0, max_queued_deg=50.0, **FAST)
    fake.reply_delay_s = 0.01
    with GrblRobot(fake.port, config) as robot:
        robot.move(4.0, 0.0)
        robot.wait_idle(timeout=20.0)
        assert robot.machine_position()[0] == pytest.approx(4.0, abs=1e-3)
    assert len(jog_lines(fake)) == 80
    assert not fake.rx_overflow
    assert 100 <= fake.max_rx_bytes <= 126  # the buffer was really used, and never past 126 bytes


def test_queued_distance_stays_small_during_a_long_move(fake, robot):
    robot.move(4.0, 0.0)
    worst = 0.0
    while robot._motion_pending() or not jog_lines(fake):
        worst = max(worst, fake.queued_distance(0))
        time.sleep(0.005)
    robot.wait_idle(timeout=10.0)
    assert robot.machine_position()[0] == pytest.approx(4.0, abs=1e-3)
    assert 0.0 < worst <= robot.config.max_queued_mm + 1e-6


def test_second_program_on_the_same_port_is_refused(fake, robot):
    other = GrblRobot(fake.port, GrblConfig(**FAST))
    with pytest.raises(GrblError, match="cannot open serial port .*: in use by another program"):
        other.connect()
    assert robot.status().connected


def test_host_travel_limits_clamp_moves(fake):
    config = GrblConfig(advance_limits_mm=(-1.0, 1.5), rotate_limits_deg=(-10.0, 10.0), **FAST)
    with GrblRobot(fake.port, config) as robot:
        robot.move(5.0, 25.0)
        robot.wait_idle(timeout=10.0)
        assert robot.machine_position() == pytest.approx((1.5, 10.0), abs=1e-3)
        sent = len(jog_lines(fake))
        robot.move(1.0, 1.0)  # already at both limits: nothing is sent
        robot.wait_idle(timeout=5.0)
        assert len(jog_lines(fake)) == sent
        robot.move(-5.0, -30.0)
        robot.wait_idle(timeout=10.0)
        assert robot.machine_position() == pytest.approx((-1.0, -10.0), abs=1e-3)


def test_wpos_reports_are_converted_with_wco(fake):
    fake.settings[10] = 0  # report WPos + WCO instead of MPos
    with GrblRobot(fake.port, GrblConfig(**FAST)) as robot:
        robot.move(0.5, 3.0)
        robot.wait_idle(timeout=5.0)
        assert robot.machine_position() == pytest.approx((0.5, 3.0), abs=1e-3)


def test_set_origin_makes_position_known(fake, robot):
    robot.move(0.5, 0.0)
    robot.wait_idle(timeout=5.0)
    robot.set_origin()
    robot.move(1.0, -3.0)
    robot.wait_idle(timeout=5.0)
    status = robot.status()
    assert status.position_known
    assert status.advance_mm == pytest.approx(1.0, abs=1e-3) and status.rotate_deg == pytest.approx(
        -3.0, abs=1e-3
    )


def test_host_backlog_is_bounded(fake, robot):
    for _ in range(10):  # a flood of moves: only max_backlog_mm may wait on the host
        robot.move(2.0, 0.0)
    robot.wait_idle(timeout=10.0)
    x = robot.machine_position()[0]
    assert robot.config.max_backlog_mm <= x <= robot.config.max_backlog_mm + robot.config.max_queued_mm + 1e-6
    assert any("backlog" in event for event in robot.events)


def test_second_banner_during_settings_read_is_retried():
    # Opening a real Uno's port resets it; our 0x18 can then reset GRBL again while `$$` is on its way.
    class DoubleBootGrbl(FakeGrbl):
        booted_twice = False

        def _system_command(self, line):
            if line == "$$" and not self.booted_twice:
                self.booted_twice = True
                self.power_cycle()  # discards the line, like a real reset
                return "reset"
            return super()._system_command(line)

        def _write_line(self, text):
            if text != "reset":
                super()._write_line(text)

    with DoubleBootGrbl() as board:
        with GrblRobot(board.port, GrblConfig(**FAST)) as robot:
            assert robot.settings[100] == 100.0
            assert board.received_lines() == ["$$", "$$"]
            assert robot.status().connected
