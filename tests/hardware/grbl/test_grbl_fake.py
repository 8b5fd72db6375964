"""The fake GRBL 1.1 board itself, driven with raw bytes over its pty (so the driver tests can trust it)."""

import time

import pytest
import serial

from hardware.grbl.fake import FakeGrbl
from hardware.grbl.fake_board import BANNER, FACTORY_SETTINGS


def read_until(port, predicate, timeout=3.0):
    """Read lines until `predicate(lines)` holds; returns the lines."""
    lines, buffer = [], b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        buffer += port.read(port.in_waiting or 1)
        while b"\n" in buffer:
            line, buffer = buffer.split(b"\n", 1)
            if line.strip():
                lines.append(line.decode().strip())
        if predicate(lines):
            return lines
    raise AssertionError(f"timed out; got {lines}")


def status(port):
    port.write(b"?")
    return read_until(port, lambda lines: any(line.startswith("<") for line in lines))[-1]


def wait_state(port, state, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = status(port)
        if line.startswith(f"<{state}"):
            return line
        time.sleep(0.02)
    raise AssertionError(f"never reached {state}")


@pytest.fixture
def fake_port():
    with FakeGrbl() as fake:
        port = serial.Serial(fake.port, 115200, timeout=0.05)
        try:
            yield fake, port
        finally:
            port.close()


def test_reset_gives_banner_and_records_bytes(fake_port):
    fake, port = fake_port
    port.write(b"\x18")
    assert BANNER in read_until(port, lambda lines: BANNER in lines)
    port.write(b"$I\n")
    lines = read_until(port, lambda lines: "ok" in lines)
    assert lines[0].startswith("[VER:1.1h")
    assert bytes(fake.received) == b"\x18$I\n"


def test_settings_read_and_write(fake_port):
    fake, port = fake_port
    port.write(b"$$\n")
    lines = read_until(port, lambda lines: "ok" in lines)
    assert "$100=100.000" in lines and "$1=255" in lines
    port.write(b"$100=80\n")
    assert read_until(port, lambda lines: lines)[0] == "ok"
    assert fake.settings[100] == 80.0
    port.write(b"$999=1\n")
    assert read_until(port, lambda lines: lines) == ["error:3"]
    port.write(b"$20=1\n")  # soft limits without homing
    assert read_until(port, lambda lines: lines) == ["error:10"]


def test_jog_runs_in_time_and_cancel_only_acts_in_jog(fake_port):
    fake, port = fake_port
    port.write(b"\x85")  # ignored while Idle
    assert status(port).startswith("<Idle|MPos:0.000,0.000,0.000")
    port.write(b"$J=G91 G21 X3.000 F600\n")
    assert read_until(port, lambda lines: lines) == ["ok"]
    assert status(port).startswith("<Jog|")
    while float(status(port).split("MPos:")[1].split(",")[0]) < 0.2:
        pass
    port.write(b"\x85")
    final = wait_state(port, "Idle")
    x = float(final.split("MPos:")[1].split(",")[0])
    assert 0.2 < x < 3.0  # cancelled with a deceleration, not at the end
    time.sleep(0.1)
    assert status(port).split("|")[:2] == final.split("|")[:2]  # same state and MPos (WCO comes every 10th)


def test_jog_errors(fake_port):
    fake, port = fake_port
    port.write(b"$J=G91 G21 X1.000\n")
    assert read_until(port, lambda lines: lines) == ["error:22"]  # F is required
    port.write(b"$J=G91 G21 M3 X1 F100\n")
    assert read_until(port, lambda lines: lines) == ["error:16"]
    port.write(b"!")
    assert status(port).startswith("<Hold:0|")
    port.write(b"$J=G91 G21 X1.000 F600\n")
    assert read_until(port, lambda lines: lines) == ["error:8"]  # not Idle or Jog
    port.write(b"~")
    assert status(port).startswith("<Idle|")


def test_soft_limits_homing_alarm_and_unlock():
    settings = dict(FACTORY_SETTINGS, **{})
    settings.update({22: 1, 20: 1, 130: 5.0})
    with FakeGrbl(settings) as fake:
        port = serial.Serial(fake.port, 115200, timeout=0.05)
        assert status(port).startswith("<Alarm|")
        port.write(b"$J=G91 G21 X-1.000 F100\n")
        assert read_until(port, lambda lines: lines) == ["error:8"]
        port.write(b"$X\n")
        assert read_until(port, lambda lines: "ok" in lines) == ["[MSG:Caution: Unlocked]", "ok"]
        port.write(b"$J=G91 G21 X1.000 F100\n")
        assert read_until(port, lambda lines: lines) == ["error:15"]  # machine space is [-5, 0]
        port.write(b"$J=G91 G21 X-6.000 F100\n")
        assert read_until(port, lambda lines: lines) == ["error:15"]
        port.close()


def test_reset_in_motion_raises_alarm_3(fake_port):
    fake, port = fake_port
    port.write(b"$J=G91 G21 X5.000 F600\n")
    read_until(port, lambda lines: lines)
    port.write(b"\x18")
    lines = read_until(port, lambda lines: any(line.startswith("[MSG") for line in lines))
    assert lines[:2] == ["ALARM:3", BANNER]
    assert status(port).startswith("<Alarm|")


def test_work_offset_is_set_with_g10_l20_and_reported_as_wco(fake_port):
    fake, port = fake_port
    fake.mpos = [4.0, -9.0, 0.0]
    port.write(b"G10 L20 P1 X0 Y0\n")
    assert read_until(port, lambda lines: lines) == ["ok"]
    assert "|WCO:4.000,-9.000,0.000" in status(port)  # right after the change
    assert "WCO:" not in status(port)  # then only every tenth report
    fake.power_cycle()  # G54 lives in EEPROM: kept
    assert fake.wco == [4.0, -9.0, 0.0]


def test_power_cycle_without_banner_and_replug_behind_a_stable_link(tmp_path):
    with FakeGrbl(link=tmp_path / "ttyACM0") as fake:
        assert fake.port == str(tmp_path / "ttyACM0")
        fake.mpos = [3.0, 0.0, 0.0]
        port = serial.Serial(fake.port, 115200, timeout=0.05)
        fake.power_cycle(send_banner=False)
        time.sleep(0.1)
        assert port.read(256) == b"" and fake.mpos == [0.0, 0.0, 0.0]
        fake.unplug()
        assert not (tmp_path / "ttyACM0").exists()
        with pytest.raises(serial.SerialException):
            for _ in range(50):
                port.read(1)
        port.close()
        fake.replug()
        port = serial.Serial(fake.port, 115200, timeout=0.05)
        port.write(b"\x18")
        assert BANNER in read_until(port, lambda lines: BANNER in lines)
        port.close()


def test_disconnect_kills_the_port(fake_port):
    fake, port = fake_port
    fake.disconnect()
    with pytest.raises(serial.SerialException):
        for _ in range(20):
            port.write(b"?")
            port.read(10)
