"""GRBL 1.1 wire protocol: classify the lines GRBL sends, parse status reports and settings, encode jogs.

Pure functions and small frozen dataclasses, no I/O: the serial driver (`hardware.grbl.driver`), the fake device
(`hardware.grbl.fake`) and the CLI share them. Facts from docs/design.md and the GRBL 1.1 interface docs.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import Enum

from hardware.robot import RobotFault

BAUD_RATE = 115200
RX_BUFFER_BYTES = 128  # GRBL's serial receive buffer on an Uno
MAX_OUTSTANDING_BYTES = 126  # character counting: keep two bytes of slack in the 128-byte buffer
MAX_LINE_CHARS = 80  # GRBL's line buffer; longer lines are rejected (error:14 family)
PLANNER_BLOCKS = 15  # Uno planner buffer: what is queued still runs after the host goes quiet

# Realtime bytes: acted on as soon as GRBL receives them, never queued, never answered with `ok`.
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_RESUME = b"~"
SOFT_RESET = b"\x18"
JOG_CANCEL = b"\x85"
REALTIME_BYTES = frozenset({STATUS_QUERY[0], FEED_HOLD[0], CYCLE_RESUME[0], SOFT_RESET[0], JOG_CANCEL[0]})

TRANSLATION_AXIS = "X"  # millimetres
ROTATION_AXIS = "Y"  # degrees, configured as "millimetres" in GRBL ($101 = steps per degree)

ERROR_TEXT = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel. Command ignored.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    22: "Feed rate has not yet been set or is undefined.",
}

ALARM_TEXT = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off.",
    9: "Homing fail. Could not find limit switch within search distance.",
}

SETTING_NAMES = {
    0: "step pulse (us)",
    1: "step idle delay (ms, 255 = keep motors energised)",
    2: "step port invert mask",
    3: "direction port invert mask",
    4: "step enable invert",
    5: "limit pins invert",
    6: "probe pin invert",
    10: "status report mask (1 = MPos, 2 = buffer)",
    11: "junction deviation (mm)",
    12: "arc tolerance (mm)",
    13: "report inches",
    20: "soft limits",
    21: "hard limits",
    22: "homing cycle",
    23: "homing direction invert mask",
    24: "homing feed (mm/min)",
    25: "homing seek (mm/min)",
    26: "homing debounce (ms)",
    27: "homing pull-off (mm)",
    30: "max spindle speed (rpm)",
    31: "min spindle speed (rpm)",
    32: "laser mode",
    100: "X steps/mm (translation)",
    101: "Y steps/deg (rotation)",
    102: "Z steps/mm (unused)",
    110: "X max rate (mm/min)",
    111: "Y max rate (deg/min)",
    112: "Z max rate (mm/min)",
    120: "X acceleration (mm/s^2)",
    121: "Y acceleration (deg/s^2)",
    122: "Z acceleration (mm/s^2)",
    130: "X max travel (mm)",
    131: "Y max travel (deg)",
    132: "Z max travel (mm)",
}

_BANNER_RE = re.compile(r"^Grbl\s+(\d+\.\d+[a-z]?)\b")
_SETTING_RE = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d*)?)\s*(?:\(.*\))?$")
_NUMBER_RE = re.compile(r"^-?\d+(?:\.\d*)?$")


class GrblError(RobotFault):
    """The GRBL robot failed: no answer, a lost connection, a refused command. One clear line."""


class GrblTimeout(GrblError):
    """GRBL did not answer in time."""


class GrblCommandError(GrblError):
    """GRBL answered `error:N` to a line."""

    def __init__(self, line: str, code: int | None):
        super().__init__(f"GRBL refused {line!r}: {describe_error(code)}")
        self.line = line
        self.code = code


class GrblResetDuringCommand(GrblError):
    """GRBL reset (banner) before it answered a line; the line was discarded."""


class GrblSettingsMismatch(ValueError):
    """The `$$` settings on the board differ from the configured hardware (wrong units would move wrongly)."""


class LineKind(Enum):
    OK = "ok"
    ERROR = "error"
    STATUS = "status"  # <Idle|MPos:...>
    ALARM = "alarm"  # ALARM:N
    MESSAGE = "message"  # [MSG:...]
    FEEDBACK = "feedback"  # [GC:...], [VER:...], [OPT:...], other [...]
    BANNER = "banner"  # Grbl 1.1h ['$' for help]
    SETTING = "setting"  # $N=value
    OTHER = "other"  # anything else, garbled lines included


@dataclass(frozen=True)
class GrblLine:
    kind: LineKind
    text: str
    code: int | None = None  # error or alarm number


def classify_line(text: str) -> GrblLine:
    """What one line from GRBL is. Tolerant: garbage becomes OTHER, never an exception."""
    line = text.strip()
    if line == "ok":
        return GrblLine(LineKind.OK, line)
    if line.startswith("error:"):
        return GrblLine(LineKind.ERROR, line, _int_or_none(line[6:]))
    if line.startswith("ALARM:"):
        return GrblLine(LineKind.ALARM, line, _int_or_none(line[6:]))
    if line.startswith("<") and line.endswith(">"):
        return GrblLine(LineKind.STATUS, line)
    if line.startswith("[MSG:") and line.endswith("]"):
        return GrblLine(LineKind.MESSAGE, line)
    if line.startswith("[") and line.endswith("]"):
        return GrblLine(LineKind.FEEDBACK, line)
    if _BANNER_RE.match(line):
        return GrblLine(LineKind.BANNER, line)
    if _SETTING_RE.match(line):
        return GrblLine(LineKind.SETTING, line)
    return GrblLine(LineKind.OTHER, line)


def error_text(code: int | None) -> str:
    return ERROR_TEXT.get(code, "unknown error") if code is not None else "unknown error"


def alarm_text(code: int | None) -> str:
    return ALARM_TEXT.get(code, "unknown alarm") if code is not None else "unknown alarm"


def describe_error(code: int | None) -> str:
    return f"error:{code} ({error_text(code)})"


def describe_alarm(code: int | None) -> str:
    return f"ALARM:{code} ({alarm_text(code)})"


def banner_version(text: str) -> str | None:
    match = _BANNER_RE.match(text.strip())
    return match.group(1) if match else None


def _int_or_none(text: str) -> int | None:
    try:
        return int(text.strip())
    except ValueError:
        return None


def _floats(text: str) -> tuple[float, ...] | None:
    parts = text.split(",")
    if not parts or not all(_NUMBER_RE.match(part.strip()) for part in parts):
        return None
    return tuple(float(part) for part in parts)


@dataclass(frozen=True)
class GrblStatus:
    """One `<...>` status report, fields read by name. Positions are machine coordinates (X mm, Y deg)."""

    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    substate: int | None = None  # Hold:0, Door:1, ...
    mpos: tuple[float, ...] | None = None  # machine position, if reported or derived from WPos + WCO
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed_rate: float | None = None  # current feed, mm/min (deg/min on Y)
    planner_blocks_free: int | None = None  # Bf: first field
    rx_bytes_free: int | None = None  # Bf: second field
    pins: str | None = None
    fields: dict[str, str] = field(default_factory=dict)  # every field by name, unparsed

    def machine_position(self, wco: tuple[float, ...] | None = None) -> tuple[float, ...] | None:
        """MPos, or WPos + WCO (WCO from this report or the last one seen)."""
        if self.mpos is not None:
            return self.mpos
        offset = self.wco or wco
        if self.wpos is not None and offset is not None and len(offset) == len(self.wpos):
            return tuple(w + o for w, o in zip(self.wpos, offset, strict=True))
        return None


KNOWN_STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")


def parse_status(text: str) -> GrblStatus | None:
    """Parse `<State|Name:value|...>`. Returns None for garbled reports (unknown state, bad numbers)."""
    line = text.strip()
    if not (line.startswith("<") and line.endswith(">")):
        return None
    parts = line[1:-1].split("|")
    state_text = parts[0]
    state, _, sub = state_text.partition(":")
    if state not in KNOWN_STATES:
        return None
    substate = _int_or_none(sub) if sub else None
    fields: dict[str, str] = {}
    for part in parts[1:]:
        name, sep, value = part.partition(":")
        if not sep or not name:
            return None  # garbled field: distrust the whole report
        fields[name] = value
    mpos = wpos = wco = None
    feed = None
    planner_free = rx_free = None
    for name, value in fields.items():
        if name in ("MPos", "WPos", "WCO"):
            numbers = _floats(value)
            if numbers is None:
                return None
            if name == "MPos":
                mpos = numbers
            elif name == "WPos":
                wpos = numbers
            else:
                wco = numbers
        elif name in ("FS", "F"):
            numbers = _floats(value)
            if numbers is None:
                return None
            feed = numbers[0]
        elif name == "Bf":
            numbers = _floats(value)
            if numbers is None or len(numbers) != 2:
                return None
            planner_free, rx_free = int(numbers[0]), int(numbers[1])
    return GrblStatus(
        state=state,
        substate=substate,
        mpos=mpos,
        wpos=wpos,
        wco=wco,
        feed_rate=feed,
        planner_blocks_free=planner_free,
        rx_bytes_free=rx_free,
        pins=fields.get("Pn"),
        fields=fields,
    )


def parse_setting(text: str) -> tuple[int, float] | None:
    """`$100=100.000` -> (100, 100.0); None if the line is not a setting."""
    match = _SETTING_RE.match(text.strip())
    if not match:
        return None
    return int(match.group(1)), float(match.group(2))


def format_number(value: float) -> str:
    """GRBL number formatting: three decimals, no exponent, no negative zero."""
    text = f"{value:.3f}"
    return "0.000" if text == "-0.000" else text


def setting_line(number: int, value: float) -> str:
    """`$N=value` for writing one setting (integers without decimals)."""
    if float(value).is_integer():
        return f"${number}={int(value)}"
    return f"${number}={format_number(value)}"


def jog_line(axis: str, distance: float, feed_per_min: float) -> str:
    """One relative metric jog on one axis: `$J=G91 G21 X1.000 F600`."""
    if axis not in ("X", "Y", "Z"):
        raise ValueError(f"jog axis must be X, Y or Z, got {axis!r}")
    if not math.isfinite(distance):
        raise ValueError(f"jog distance must be finite, got {distance!r}")
    if not (math.isfinite(feed_per_min) and feed_per_min > 0):
        raise ValueError(f"jog feed must be positive, got {feed_per_min!r}")
    return (
        f"$J=G91 G21 {axis}{format_number(distance)} F{format_number(feed_per_min).rstrip('0').rstrip('.')}"
    )


def encode_line(line: str) -> bytes:
    """A command line as GRBL receives it: ASCII, no realtime bytes, <= 80 chars, newline-terminated."""
    if "\n" in line or "\r" in line:
        raise ValueError(f"one GRBL line at a time, got {line!r}")
    data = line.encode("ascii")
    if any(byte in REALTIME_BYTES for byte in data):  # GRBL would act on them at once, mid-line
        raise ValueError(f"GRBL line may not contain realtime characters: {line!r}")
    if len(data) > MAX_LINE_CHARS:
        raise ValueError(f"GRBL line longer than {MAX_LINE_CHARS} characters: {line!r}")
    return data + b"\n"
