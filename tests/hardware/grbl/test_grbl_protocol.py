"""GRBL 1.1 line classification, status/setting parsing, jog encoding and the robot configuration."""

import pytest

from hardware.grbl.config import GrblConfig, settings_close
from hardware.grbl.protocol import (
    GrblSettingsMismatch,
    LineKind,
    banner_version,
    classify_line,
    encode_line,
    jog_line,
    parse_setting,
    parse_status,
    setting_line,
)


@pytest.mark.parametrize(
    ("text", "kind", "code"),
    [
        ("ok", LineKind.OK, None),
        ("ok\r", LineKind.OK, None),
        ("error:15", LineKind.ERROR, 15),
        ("error:x", LineKind.ERROR, None),
        ("ALARM:3", LineKind.ALARM, 3),
        ("<Idle|MPos:0.000,0.000,0.000|FS:0,0>", LineKind.STATUS, None),
        ("[MSG:'$H'|'$X' to unlock]", LineKind.MESSAGE, None),
        ("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]", LineKind.FEEDBACK, None),
        ("Grbl 1.1h ['$' for help]", LineKind.BANNER, None),
        ("$100=100.000", LineKind.SETTING, None),
        ("ok ok", LineKind.OTHER, None),
        ("\x00\xffgarbage<", LineKind.OTHER, None),
        ("<Idle|MPos:0.0", LineKind.OTHER, None),
    ],
)
def test_classify_line(text, kind, code):
    line = classify_line(text)
    assert line.kind is kind
    assert line.code == code


def test_banner_version():
    assert banner_version("Grbl 1.1h ['$' for help]") == "1.1h"
    assert banner_version("Grbl 0.9j ['$' for help]") == "0.9j"
    assert banner_version("Marlin 2.0") is None


def test_parse_status_reads_fields_by_name():
    status = parse_status("<Jog|MPos:1.500,-30.000,0.000|Bf:13,100|FS:600,0|Ov:100,100,100|Pn:X>")
    assert status.state == "Jog"
    assert status.mpos == (1.5, -30.0, 0.0)
    assert status.planner_blocks_free == 13 and status.rx_bytes_free == 100
    assert status.feed_rate == 600.0
    assert status.pins == "X"
    assert status.fields["Ov"] == "100,100,100"  # unknown fields are kept, not fatal
    assert status.machine_position() == (1.5, -30.0, 0.0)


def test_parse_status_field_order_and_substate():
    status = parse_status("<Hold:1|FS:0,0|WCO:1.000,2.000,0.000|WPos:0.500,0.500,0.000>")
    assert status.state == "Hold" and status.substate == 1
    assert status.mpos is None
    assert status.machine_position() == (1.5, 2.5, 0.0)


def test_parse_status_wpos_uses_last_wco():
    status = parse_status("<Idle|WPos:1.000,1.000,0.000|FS:0,0>")
    assert status.machine_position() is None
    assert status.machine_position((1.0, -1.0, 0.0)) == (2.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "text",
    [
        "<Idle|MPos:1.0,2",  # truncated
        "<Idel|MPos:0,0,0>",  # unknown state
        "<Idle|MPos:0.0,abc,0.0>",  # bad number
        "<Idle|MPos0.0,0.0,0.0>",  # field without a colon
        "<Idle|Bf:15>",  # Bf needs two numbers
        "Idle|MPos:0,0,0",
        "",
    ],
)
def test_parse_status_rejects_garbled(text):
    assert parse_status(text) is None


def test_parse_setting():
    assert parse_setting("$100=100.000") == (100, 100.0)
    assert parse_setting("$1=255") == (1, 255.0)
    assert parse_setting("$101=2.222 (y, step/mm)") == (101, 2.222)
    assert parse_setting("$N0=") is None
    assert parse_setting("ok") is None


def test_jog_line_exact_text():
    assert jog_line("X", 0.5, 600.0) == "$J=G91 G21 X0.500 F600"
    assert jog_line("Y", -3.0, 3600.0) == "$J=G91 G21 Y-3.000 F3600"
    assert jog_line("X", -0.0001, 90.5) == "$J=G91 G21 X0.000 F90.5"
    with pytest.raises(ValueError, match="axis"):
        jog_line("A", 1.0, 100.0)
    with pytest.raises(ValueError, match="feed"):
        jog_line("X", 1.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        jog_line("X", float("nan"), 100.0)


def test_setting_line():
    assert setting_line(1, 255.0) == "$1=255"
    assert setting_line(101, 800 / 360) == "$101=2.222"


def test_encode_line_guards():
    assert encode_line("$$") == b"$$\n"
    with pytest.raises(ValueError, match="80"):
        encode_line("G4 P" + "0" * 80)
    with pytest.raises(ValueError, match="one GRBL line"):
        encode_line("$$\n$$")
    with pytest.raises(ValueError, match="realtime"):
        encode_line("$J=G91 X1 F100 ?")


def test_config_reference_values_and_stopping_distance():
    config = GrblConfig()
    settings = config.recommended_settings()
    assert settings[100] == 100.0  # 100,000 steps per metre
    assert settings[101] == pytest.approx(800 / 360)  # 800 steps per revolution
    assert config.stopping_distance_mm() < 0.5
    assert config.stopping_distance_deg() < 2.0
    keys = list(settings)
    assert keys.index(22) < keys.index(20)  # homing before soft limits, or GRBL answers error:10


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="accel_mm_s2"):
        GrblConfig(accel_mm_s2=0.0)
    with pytest.raises(ValueError, match="advance_limits_mm"):
        GrblConfig(advance_limits_mm=(10.0, 20.0))
    with pytest.raises(ValueError, match="jog_feed_mm_min"):
        GrblConfig(jog_feed_mm_min=5000.0)
    with pytest.raises(ValueError, match="chunk"):
        GrblConfig(jog_chunk_mm=2.0, max_queued_mm=1.0)


def test_config_check_reports_each_mismatch():
    config = GrblConfig()
    good = {number: round(value, 3) for number, value in config.recommended_settings().items()}
    config.check(good)  # GRBL's 3-decimal rounding of 800/360 is accepted
    bad = dict(good)
    bad[100] = 250.0
    del bad[121]
    with pytest.raises(GrblSettingsMismatch, match=r"\$100=250.000 \(expected 100.000\).*\$121 missing"):
        config.check(bad)
    assert settings_close(2.222, 800 / 360)
    assert not settings_close(2.5, 800 / 360)
