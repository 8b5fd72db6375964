"""A fake GRBL 1.1 board's firmware, without the wire: bytes in, bytes out (the pty is hardware/grbl/fake.py).

It answers like GRBL 1.1h on an Uno: banner on soft reset (0x18), `ok` / `error:N` per line, `$$` settings
and `$N=value`, `$X`, `$H`, `$I`, `$G`, `?` status with MPos, jogs (`$J=`) simulated in time with
acceleration (states Idle/Jog; hardware/grbl/fake_motion.py), error:8 when not Idle/Jog, error:15 past soft
limits, 0x85 jog cancel (ignored unless in Jog; queued RX lines still run afterwards, as on the real board),
`!` / `~`, alarms, a 15-block planner and a 128-byte RX buffer (overflow is recorded), and the G54 work
offset set with `G10 L20 P1` (kept across resets and power cycles, as GRBL keeps it in EEPROM; reported as
`WCO:` right after it changes and in every tenth report, as GRBL does).
"""

from __future__ import annotations

import re
import threading
import time

from hardware.grbl.config import GrblConfig
from hardware.grbl.fake_motion import FakeMotion
from hardware.grbl.protocol import (
    CYCLE_RESUME,
    FEED_HOLD,
    JOG_CANCEL,
    MAX_LINE_CHARS,
    PLANNER_BLOCKS,
    REALTIME_BYTES,
    RX_BUFFER_BYTES,
    SOFT_RESET,
    STATUS_QUERY,
    format_number,
)

BANNER = "Grbl 1.1h ['$' for help]"

# GRBL 1.1h defaults (as shipped), so a fresh fake board looks unconfigured.
FACTORY_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0, 110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0, 130: 200.0, 131: 200.0, 132: 200.0,
}  # fmt: skip

_INTEGER_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
_WORD_RE = re.compile(r"([A-Z])\s*(-?\d+(?:\.\d*)?|-?\.\d+)")


def configured_settings(config: GrblConfig | None = None) -> dict[int, float]:
    """Factory settings with the recommended ones for `config` applied (a board after `robot configure`)."""
    settings = dict(FACTORY_SETTINGS)
    for number, value in (config or GrblConfig()).recommended_settings().items():
        settings[number] = round(value, 3)
    return settings


class FakeGrblBoard(FakeMotion):
    """GRBL 1.1's state machine. `_receive(bytes)` takes what the client sent, `_tick(dt)` runs the board for
    `dt` seconds, and what it answers goes to `_write`, which the transport (`FakeGrbl`) implements.

    responder: "grbl" (normal), "silent" (records but never answers), "chatter" (answers with text that
    is not GRBL) - the last two for the "device that never answers like GRBL" error path.
    """

    def __init__(
        self,
        settings: dict[int, float] | None = None,
        *,
        responder: str = "grbl",
        status_mask: int | None = None,
        tick_s: float = 0.004,
    ):
        if responder not in ("grbl", "silent", "chatter"):
            raise ValueError(f"responder must be grbl, silent or chatter, got {responder!r}")
        self.responder = responder
        self.settings = dict(settings if settings is not None else configured_settings())
        if status_mask is not None:
            self.settings[10] = status_mask
        self.tick_s = tick_s
        self.max_rx_bytes = 0  # the most unprocessed line bytes ever waiting in the RX buffer
        self.rx_overflow = False  # True if the client ever exceeded the 128-byte RX buffer
        self.resets = 0
        # Time to parse each line (a slow board): lines wait in the RX buffer meanwhile.
        self.reply_delay_s = 0.0
        self._next_line_time = 0.0
        self.ignore_jog_cancel = False  # a board that never honours 0x85 (to test the reset escalation)
        self._lock = threading.RLock()
        self._rx = bytearray()  # unprocessed line bytes (the RX buffer)
        self.state = "Alarm" if self.settings.get(22) else "Idle"
        self.substate: int | None = None
        self._init_motion()
        self._pending_sync = False  # a G4 waits for the planner to empty before its `ok`
        self._critical = False  # critical alarm: lines wait unanswered until a soft reset
        self.wco = [0.0, 0.0, 0.0]  # G54 work coordinate offset (machine position of work zero)
        self._wco_reports_due = 0  # status reports until WCO is sent again (0: in the next one)

    # ----------------------------------------------------------------- what happens to the board
    def feed_hold(self) -> None:
        """The feed-hold pin on the CNC shield is pressed (same as a `!` byte)."""
        with self._lock:
            self._realtime(FEED_HOLD[0])

    def trigger_alarm(self, code: int = 1) -> None:
        """An alarm: motion halts at once, state Alarm, `ALARM:N` pushed. Hard and soft limits (1, 2) are
        critical, as in GRBL 1.1: nothing but status and reset is served until a soft reset."""
        with self._lock:
            self._halt()
            self.state = "Alarm"
            self._write_line(f"ALARM:{code}")
            if code in (1, 2):
                self._critical = True
                self._write_line("[MSG:Reset to continue]")

    def _power_up(self) -> None:
        """The state after power returns (under the lock): nothing moving, MPos 0, Idle (Alarm with homing)."""
        self._halt()
        self._rx.clear()
        self._pending_sync = False
        self._critical = False
        self.mpos = [0.0, 0.0, 0.0]
        self.state = "Alarm" if self.settings.get(22) else "Idle"
        self.substate = None
        self.resets += 1
        self._wco_reports_due = 0

    def power_cycle(self, *, send_banner: bool = True) -> None:
        """The board resets by itself (brown-out, reset button, DTR): motion halts at once, it comes back Idle
        (Alarm with homing) at MPos 0 and says its banner unprompted. `send_banner=False`: the banner is lost
        on the line (only the position jump shows the reset). The G54 offset survives (EEPROM)."""
        with self._lock:
            self._power_up()
            if send_banner:
                self._write(b"\r\n" + BANNER.encode() + b"\r\n")
                if self.state == "Alarm":
                    self._write_line("[MSG:'$H'|'$X' to unlock]")

    # ----------------------------------------------------------------- what the board reports
    def queued_distance(self, axis: int) -> float:
        """Distance on `axis` still to run: what is left in the planner plus jog lines waiting in the RX buffer."""
        with self._lock:
            planned = self._planned_distance(axis)
            waiting = 0.0
            letter = "XYZ"[axis]
            for raw in bytes(self._rx).decode("ascii", "replace").split("\n"):
                for name, number in _WORD_RE.findall(raw.upper().replace(" ", "")):
                    if name == letter and raw.upper().startswith("$J="):
                        waiting += abs(float(number))
            return planned + waiting

    def status_line(self) -> str:
        with self._lock:
            state = self.state if self.substate is None else f"{self.state}:{self.substate}"
            mask = int(self.settings.get(10, 1))
            if mask & 1:
                parts = [state, "MPos:" + ",".join(format_number(value) for value in self.mpos)]
            else:
                work = [m - o for m, o in zip(self.mpos, self.wco, strict=True)]
                parts = [state, "WPos:" + ",".join(format_number(value) for value in work)]
            if mask & 2:
                free_rx = max(0, RX_BUFFER_BYTES - len(self._rx))
                parts.append(f"Bf:{PLANNER_BLOCKS - len(self._planner)},{free_rx}")
            speed = self._speed * 60.0
            parts.append(f"FS:{speed:.0f},0")
            if not mask & 1 or self._wco_reports_due <= 0:
                parts.append("WCO:" + ",".join(format_number(value) for value in self.wco))
                self._wco_reports_due = 10
            self._wco_reports_due -= 1
            return "<" + "|".join(parts) + ">"

    # ----------------------------------------------------------------- bytes in and out
    def _write(self, data: bytes) -> None:
        """Send bytes to the client (the transport's job)."""
        raise NotImplementedError

    def _write_line(self, text: str) -> None:
        self._write(text.encode("ascii") + b"\r\n")

    def _receive(self, data: bytes) -> None:
        """Bytes from the client: realtime bytes act at once, the rest wait in the RX buffer."""
        for byte in data:
            if byte in REALTIME_BYTES:
                self._realtime(byte)
            else:
                self._rx.append(byte)
        self.max_rx_bytes = max(self.max_rx_bytes, len(self._rx))
        if len(self._rx) > RX_BUFFER_BYTES:
            self.rx_overflow = True

    def _tick(self, dt: float) -> None:
        """Run motion for `dt` seconds, then the lines that can run."""
        self._advance(dt)
        self._process_lines()

    def _realtime(self, byte: int) -> None:
        if self.responder == "chatter":
            self._write_line(f"unknown command 0x{byte:02x}")
        if self.responder != "grbl":
            return
        if byte == STATUS_QUERY[0]:
            self._write_line(self.status_line())
        elif byte == SOFT_RESET[0]:
            self._soft_reset()
        elif byte == JOG_CANCEL[0]:
            if self.state == "Jog" and not self.ignore_jog_cancel:
                self._begin_cancel()
        elif byte == FEED_HOLD[0]:
            if self.state == "Jog":
                self._begin_cancel()  # a feed hold during a jog cancels the jog
            elif self.state in ("Idle", "Run"):
                self.state, self.substate = "Hold", 0
                self._planner.clear()
                self._speed = 0.0
        elif byte == CYCLE_RESUME[0]:
            if self.state == "Hold":
                self.state, self.substate = "Idle", None

    def _soft_reset(self) -> None:
        in_motion = bool(self._planner)
        self._halt()
        self._rx.clear()
        self._pending_sync = False
        self._critical = False
        self.resets += 1
        self._wco_reports_due = 0
        if in_motion:
            self._write_line("ALARM:3")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"  # homing-enabled boards start in Alarm only at power-up
        self.substate = None
        self._write(b"\r\n" + BANNER.encode() + b"\r\n")
        if self.state == "Alarm":
            self._write_line("[MSG:'$H'|'$X' to unlock]")

    # ----------------------------------------------------------------- line processing
    def _process_lines(self) -> None:
        if self._critical:
            return
        if self._pending_sync:
            if self._planner:
                return
            self._pending_sync = False
            self._reply_ok()
        while not self._cancelling:
            newline = self._rx.find(b"\n")
            if newline < 0:
                return
            if self.reply_delay_s and time.monotonic() < self._next_line_time:
                return
            self._next_line_time = time.monotonic() + self.reply_delay_s
            line = self._rx[:newline].decode("ascii", "replace").strip().replace(" ", "").upper()
            raw = self._rx[:newline].decode("ascii", "replace").strip()
            if line.startswith("$J=") and len(self._planner) >= PLANNER_BLOCKS:
                return  # planner full: the line waits in the RX buffer (this is what character counting sees)
            del self._rx[: newline + 1]
            if self.responder == "silent":
                continue
            if self.responder == "chatter":
                self._write_line("echo: " + raw)
                continue
            if len(raw) > MAX_LINE_CHARS:
                self._write_line("error:11")
                continue
            reply = self._execute(line)
            if reply == "sync":
                self._pending_sync = True
                return
            if reply == "ok":
                self._reply_ok()
            else:
                self._write_line(reply)

    def _reply_ok(self) -> None:
        self._write_line("ok")

    def _execute(self, line: str) -> str:
        if not line:
            return "ok"
        if line.startswith("$"):
            return self._system_command(line)
        if self.state in ("Alarm", "Jog"):
            return "error:9"
        words = _WORD_RE.findall(line)
        if words and words[0] == ("G", "4"):
            return "sync"
        if words[:3] == [("G", "10"), ("L", "20"), ("P", "1")]:
            return self._set_work_offset(words[3:])
        return "error:20"

    def _set_work_offset(self, words: list[tuple[str, str]]) -> str:
        """`G10 L20 P1 X.. Y..`: the named axes' current work position becomes the given value (G54)."""
        if not words or any(letter not in "XYZ" for letter, _ in words):
            return "error:20"
        for letter, number in words:
            axis = "XYZ".index(letter)
            self.wco[axis] = self.mpos[axis] - float(number)
        self._wco_reports_due = 0
        return "ok"

    def _system_command(self, line: str) -> str:
        idle_or_alarm = self.state in ("Idle", "Alarm")
        if line == "$$":
            if not idle_or_alarm:
                return "error:8"
            for number in sorted(self.settings):
                value = self.settings[number]
                text = str(int(value)) if number in _INTEGER_SETTINGS else format_number(value)
                self._write_line(f"${number}={text}")
            return "ok"
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._write_line("[MSG:Caution: Unlocked]")
            return "ok"
        if line == "$H":
            if not self.settings.get(22):
                return "error:5"
            if not idle_or_alarm:
                return "error:8"
            pull_off = float(self.settings.get(27, 1.0))
            self.mpos = [-pull_off, -pull_off, -pull_off]
            self.state = "Idle"
            return "ok"
        if line == "$I":
            self._write_line("[VER:1.1h.20190825:]")
            self._write_line("[OPT:V,15,128]")
            return "ok"
        if line == "$G":
            self._write_line("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]")
            return "ok"
        if line.startswith("$J="):
            return self._jog(line[3:])
        match = re.fullmatch(r"\$(\d+)=(-?\d+(?:\.\d*)?)", line)
        if match:
            if not idle_or_alarm:
                return "error:8"
            number, value = int(match.group(1)), float(match.group(2))
            if number not in FACTORY_SETTINGS:
                return "error:3"
            if value < 0:
                return "error:4"
            if number == 20 and value and not self.settings.get(22):
                return "error:10"
            self.settings[number] = value
            if number == 22 and not value:
                self.settings[20] = 0  # GRBL forces soft limits off without homing
            return "ok"
        return "error:3"

    def _jog(self, body: str) -> str:
        if self.state not in ("Idle", "Jog"):
            return "error:8"
        words = _WORD_RE.findall(body)
        if "".join(letter + number for letter, number in words) != body:
            return "error:2"  # stray characters
        relative, scale, machine = False, 1.0, False
        target: dict[int, float] = {}
        feed = None
        for letter, number in words:
            value = float(number)
            if letter == "G":
                if value == 91:
                    relative = True
                elif value == 90:
                    relative = False
                elif value == 21:
                    scale = 1.0
                elif value == 20:
                    scale = 25.4
                elif value == 53:
                    machine = True
                else:
                    return "error:16"
            elif letter in "XYZ":
                target["XYZ".index(letter)] = value
            elif letter == "F":
                feed = value
            else:
                return "error:16"
        del machine  # no work offsets in the fake: machine and work coordinates coincide
        if feed is None or feed <= 0:
            return "error:22"
        if not target:
            return "error:26"
        return self._plan_jog(target, relative=relative, scale=scale, feed=feed)

