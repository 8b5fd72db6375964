"""`splineformer robot ...` run as a real process against the fake GRBL board on a pty."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hardware.grbl.config import GrblConfig
from hardware.grbl.fake import FakeGrbl
from hardware.grbl.fake_board import FACTORY_SETTINGS

REPO = Path(__file__).resolve().parents[3]


def splineformer(*args, timeout=60):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "console.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        env=env,
    )


@pytest.fixture
def fake():
    with FakeGrbl() as board:
        yield board


def test_status_text_shows_banner_settings_and_state(fake):
    result = splineformer("robot", "status", "--port", fake.port)
    assert result.returncode == 0, result.stderr
    assert "Grbl 1.1h" in result.stdout
    assert "state     Idle" in result.stdout
    assert "$100 =        100  X steps/mm (translation)" in result.stdout
    assert "settings match the reference build" in result.stdout


def test_status_json(fake):
    fake.mpos = [12.5, -30.0, 0.0]
    result = splineformer("robot", "status", "--port", fake.port, "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["state"] == "Idle"
    assert record["advance_mm"] == 12.5 and record["rotate_deg"] == -30.0
    assert record["alarm"] is None and record["position_known"] is False
    assert record["settings"]["$101"] == 2.222 and record["settings_ok"] is True
    assert fake.received[:1] == b"\x18" and "$X" not in fake.received_lines()


def test_status_reports_an_alarm(fake):
    fake.state = "Alarm"
    record = json.loads(splineformer("robot", "status", "--port", fake.port, "--json").stdout)
    assert record["state"] == "Alarm" and "Alarm" in record["alarm"]


def test_jog_moves_and_waits_until_idle(fake):
    result = splineformer(
        "robot", "jog", "--port", fake.port, "--advance-mm", "1.5", "--rotate-deg", "-6", "--json"
    )
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["state"] == "Idle"
    assert record["moved_advance_mm"] == pytest.approx(1.5, abs=1e-3)
    assert record["moved_rotate_deg"] == pytest.approx(-6.0, abs=1e-3)
    assert fake.mpos[:2] == pytest.approx([1.5, -6.0], abs=1e-3) and not fake.moving
    assert [line for line in fake.received_lines() if line.startswith("$J=")] == [
        "$J=G91 G21 X0.500 F600",
        "$J=G91 G21 Y-3.000 F3600",
        "$J=G91 G21 X0.500 F600",
        "$J=G91 G21 Y-3.000 F3600",
        "$J=G91 G21 X0.500 F600",
    ]


def test_long_jog_runs_to_the_end(fake):
    result = splineformer("robot", "jog", "--port", fake.port, "--advance-mm", "-6", "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["moved_advance_mm"] == pytest.approx(-6.0, abs=1e-3)
    assert fake.mpos[0] == pytest.approx(-6.0, abs=1e-3)


def test_jog_in_alarm_needs_an_explicit_unlock(fake):
    fake.state = "Alarm"
    refused = splineformer("robot", "jog", "--port", fake.port, "--advance-mm", "1")
    assert refused.returncode == 2
    assert "alarm" in refused.stderr and "--unlock" in refused.stderr
    assert "$X" not in fake.received_lines() and fake.mpos[0] == 0.0
    unlocked = splineformer("robot", "jog", "--port", fake.port, "--advance-mm", "1", "--unlock")
    assert unlocked.returncode == 0, unlocked.stderr
    assert fake.received_lines().count("$X") == 1
    assert fake.mpos[0] == pytest.approx(1.0, abs=1e-3)


def test_jog_refuses_a_board_with_wrong_units(fake):
    fake.settings = dict(FACTORY_SETTINGS)
    result = splineformer("robot", "jog", "--port", fake.port, "--advance-mm", "1")
    assert result.returncode == 2
    assert "$100=250.000 (expected 100.000)" in result.stderr and "robot configure" in result.stderr
    assert fake.mpos[0] == 0.0


def test_configure_writes_settings_one_at_a_time(fake):
    fake.settings = dict(FACTORY_SETTINGS)
    dry = splineformer("robot", "configure", "--port", fake.port, "--dry-run")
    assert dry.returncode == 0 and "would write $100=100" in dry.stdout
    assert fake.settings[100] == 250.0
    fake.clear_received()
    result = splineformer("robot", "configure", "--port", fake.port)
    assert result.returncode == 0, result.stderr
    written = [line for line in fake.received_lines() if line.startswith("$") and "=" in line]
    assert "$100=100" in written and "$101=2.222" in written and "$120=200" in written
    assert fake.max_rx_bytes <= max(len(line) + 1 for line in written)  # never two lines in flight
    assert GrblConfig().mismatches(fake.settings) == []
    assert "now matches the reference build" in result.stdout
    again = splineformer("robot", "configure", "--port", fake.port)
    assert "already in place" in again.stdout


def test_missing_port_is_one_clear_line():
    result = splineformer("robot", "status", "--port", "/dev/no-such-grbl")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines == [
        "splineformer robot: error: cannot open serial port /dev/no-such-grbl: No such file or directory"
    ]


def test_silent_device_is_one_clear_line():
    with FakeGrbl(responder="silent") as board:
        result = splineformer("robot", "status", "--port", board.port, "--connect-timeout-s", "1", timeout=30)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    assert "no GRBL banner" in result.stderr
