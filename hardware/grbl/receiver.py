"""What GRBL sends, applied to the link's state: the reader thread of `GrblLink` (hardware/grbl/link.py).

The reader splits the bytes into lines; replies (`ok` / `error:N`) are matched in order to the lines sent
(`PendingLine`), and push messages (`<status>`, `ALARM:N`, `[MSG:...]`, banners) update what is known of
the board. `GrblReceiver` is a mixin: `GrblLink` owns the state, the port and the lock (every handler runs
with `_changed` held), and the motion layer (hardware/grbl/driver.py) overrides the hooks at the end.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from hardware.grbl.protocol import (
    LineKind,
    classify_line,
    describe_alarm,
    describe_error,
    parse_status,
)


@dataclass
class PendingLine:
    """One line sent to GRBL and waiting for its `ok` / `error:N`."""

    line: str
    nbytes: int
    jog: tuple[int, float] | None = None  # (axis, distance) for jog lines
    done: threading.Event = field(default_factory=threading.Event)
    reply: str | None = None  # "ok", "error:N", "reset", "disconnected"
    code: int | None = None
    collected: list[str] = field(default_factory=list)  # `$N=..`, `[...]` lines that came before the reply


class GrblReceiver:
    """The reader thread's side of `GrblLink`: turns GRBL's lines into replies and state."""

    def _read_loop(self) -> None:
        buffer = bytearray()
        while self._running:
            port = self._serial
            if port is None:
                return
            try:
                waiting = port.in_waiting
                data = port.read(waiting or 1)
            except Exception as error:  # noqa: BLE001 - SerialException, OSError, TypeError on a closed port
                if self._running:
                    self._on_serial_lost(error)
                return
            if not data:
                continue
            buffer.extend(data)
            while True:
                newline = buffer.find(b"\n")
                if newline < 0:
                    break
                raw = bytes(buffer[:newline])
                del buffer[: newline + 1]
                self._handle_line(raw.decode("ascii", "replace").strip())
            if len(buffer) > 1024:  # no newline in a kilobyte: not GRBL, drop it
                buffer.clear()
                self._garbled += 1

    def _handle_line(self, text: str) -> None:
        if not text:
            return
        line = classify_line(text)
        with self._changed:
            if line.kind in (LineKind.OK, LineKind.ERROR):
                self._on_reply(line.kind is LineKind.OK, line.code, text)
            elif line.kind is LineKind.STATUS:
                self._on_status(text)
            elif line.kind is LineKind.ALARM:
                self._alarm = describe_alarm(line.code)
                self._drop_queued_motion()
                self._event(f"GRBL alarm {self._alarm}")
            elif line.kind is LineKind.BANNER:
                self._on_banner(text)
            elif line.kind in (LineKind.SETTING, LineKind.FEEDBACK, LineKind.MESSAGE):
                if self._outstanding:
                    self._outstanding[0].collected.append(text)
                if line.kind is LineKind.MESSAGE:
                    self.messages.append(text)
                    if "Reset to continue" in text:
                        self._needs_reset = True
                    self._notice(f"GRBL says {text}")
            else:
                self._garbled += 1
            self._changed.notify_all()

    def _on_reply(self, ok: bool, code: int | None, text: str) -> None:
        if not self._outstanding:
            self._event(f"unexpected reply {text!r} (nothing outstanding)")
            return
        pending = self._outstanding.popleft()
        self._outstanding_bytes -= pending.nbytes
        self._ok_count += 1
        self._status_seq_at_reply = self._status_seq
        pending.reply = "ok" if ok else text
        pending.code = code
        if not ok:
            self.last_error = f"{pending.line!r}: {describe_error(code)}"
            self._event(f"GRBL refused {self.last_error}")
            if pending.jog is not None:
                self._on_refused_jog(*pending.jog)
        pending.done.set()

    def _on_status(self, text: str) -> None:
        status = parse_status(text)
        if status is None:
            self._garbled += 1
            return
        if status.wco is not None:
            self._last_wco = status.wco
        position = status.machine_position(self._last_wco)
        self._grbl_status = status
        self._status_seq += 1
        self._status_time = time.monotonic()
        if position is not None and len(position) >= 2:
            self._mpos = [position[0], position[1]]
            self._on_machine_position()
        self._on_board_state(status.state)
        if status.state == "Alarm":
            if self._alarm is None:
                self._alarm = "Alarm state (GRBL is locked: check the robot, then unlock)"
        elif self._alarm is not None:
            self._alarm = None

    def _on_banner(self, text: str) -> None:
        solicited = self._expect_reset
        self._expect_reset = False
        self._needs_reset = False
        self.banner = text
        self._banner_seq += 1
        self._fail_outstanding("reset")  # a reset discards GRBL's buffers
        if not solicited:
            self._event("GRBL reset unexpectedly (unsolicited banner): position unknown, motion cleared")
        self._on_reset(solicited)

    def _fail_outstanding(self, reason: str) -> None:
        while self._outstanding:
            pending = self._outstanding.popleft()
            pending.reply = reason
            pending.done.set()
        self._outstanding_bytes = 0

    # ------------------------------------------------------------------ hooks for the motion layer
    def _drop_queued_motion(self) -> None:
        """An alarm, a lost line or a silent board: forget motion that waits on the host."""

    def _on_refused_jog(self, axis: int, distance: float) -> None:
        """GRBL answered a jog line (axis 0 = X mm, 1 = Y deg) with an error: that jog will not run."""

    def _on_machine_position(self) -> None:
        """A status report carried the machine position (now in `_mpos`)."""

    def _on_board_state(self, state: str) -> None:
        """A status report's state ("Idle", "Jog", "Hold", "Alarm", ...)."""

    def _on_reset(self, solicited: bool) -> None:
        """GRBL reset (a banner): its buffers are gone and the position is unknown. `solicited`: the host
        asked for it (a 0x18 it sent)."""
