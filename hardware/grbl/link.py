"""GRBL 1.1 over a serial port: the link under the guidewire robot's driver (hardware/grbl/driver.py).

`GrblLink` opens the port (exclusively), resets GRBL and reads its banner, `$$` and first status; it sends
lines with character counting (at most 126 bytes outstanding in GRBL's 128-byte RX buffer) and waits for
their replies, which its reader thread matches to them (hardware/grbl/receiver.py). Every (re)connect and
every banner makes the position unknown; a lost serial line or a silent board becomes a reported fault,
never a hang.
"""

from __future__ import annotations

import collections
import errno
import os
import threading
import time
from collections.abc import Callable

from hardware.grbl.config import GrblConfig
from hardware.grbl.protocol import (
    BAUD_RATE,
    JOG_CANCEL,
    MAX_OUTSTANDING_BYTES,
    SOFT_RESET,
    STATUS_QUERY,
    GrblCommandError,
    GrblError,
    GrblResetDuringCommand,
    GrblStatus,
    GrblTimeout,
    banner_version,
    encode_line,
    parse_setting,
    setting_line,
)
from hardware.grbl.receiver import GrblReceiver, PendingLine


class GrblLink(GrblReceiver):
    """A GRBL 1.1 board on a serial port: lines sent and answered, status reports, alarms, resets, faults.
    Thread-safe: `_lock` (and `_changed`, a condition on it) guards the state."""

    def __init__(
        self,
        port: str,
        config: GrblConfig | None = None,
        *,
        check_settings: bool = True,
        serial_factory: Callable[..., object] | None = None,
    ):
        self.port = port
        self.config = config or GrblConfig()
        self.check_settings = check_settings
        self._serial_factory = serial_factory
        self._serial = None
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._write_lock = threading.Lock()
        self._running = False
        self._threads: list[threading.Thread] = []
        self._reset_state()
        self.events: collections.deque[str] = collections.deque(maxlen=200)  # human-readable log
        # What the operator must be told (GRBL's [MSG:...], resets, lost position), numbered: (seq, text).
        self.notices: collections.deque[tuple[int, str]] = collections.deque(maxlen=50)
        self._notice_seq = 0

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self._connected = False
        self._fault: str | None = None
        self._alarm: str | None = None
        self._outstanding: collections.deque[PendingLine] = collections.deque()
        self._outstanding_bytes = 0
        self._grbl_status: GrblStatus | None = None
        self._status_seq = 0
        self._status_time = 0.0
        self._last_wco: tuple[float, ...] | None = None
        self._mpos: list[float] | None = None
        self._banner_seq = 0
        self._expect_reset = False
        self._needs_reset = False  # "[MSG:Reset to continue]": a critical alarm that only 0x18 clears
        self._ok_count = 0
        self._status_seq_at_reply = 0  # status count when the last ok/error arrived
        self._garbled = 0
        self.banner: str | None = None
        self.settings: dict[int, float] = {}
        self.last_error: str | None = None
        self.messages: collections.deque[str] = collections.deque(maxlen=50)

    def _event(self, text: str) -> None:
        self.events.append(f"{time.strftime('%H:%M:%S')} {text}")

    def _notice(self, text: str) -> None:
        """An event the operator must see (the console shows `notices` as warnings)."""
        self._event(text)
        with self._lock:
            self._notice_seq += 1
            self.notices.append((self._notice_seq, text))

    def notices_after(self, seq: int) -> list[tuple[int, str]]:
        """The notices newer than `seq` (0: all kept)."""
        with self._lock:
            return [(number, text) for number, text in self.notices if number > seq]

    @property
    def grbl_status(self) -> GrblStatus | None:
        """The last status report GRBL sent."""
        return self._grbl_status

    @property
    def garbled_lines(self) -> int:
        return self._garbled

    # ------------------------------------------------------------------ connect / disconnect
    def connect(self) -> None:
        """Open the port, reset GRBL, wait for the banner, read (and check) `$$`, read the first status."""
        if self._serial is not None:
            self.disconnect()
        factory = self._serial_factory
        if factory is None:
            import serial

            factory = serial.serial_for_url
        try:
            # exclusive: a second program on the same robot would interleave commands
            port = factory(self.port, baudrate=BAUD_RATE, timeout=0.05, write_timeout=1.0, exclusive=True)
        except (OSError, ValueError) as error:
            code = getattr(error, "errno", None)
            if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
                reason = "in use by another program"
            else:
                reason = os.strerror(code) if isinstance(code, int) and code > 0 else str(error)
            raise GrblError(f"cannot open serial port {self.port}: {reason}") from error
        try:
            port.reset_input_buffer()
        except OSError:
            pass
        with self._lock:
            self._reset_state()
            self._serial = port
            self._connected = True
            self._running = True
        reader = threading.Thread(target=self._read_loop, name=f"grbl-rx {self.port}", daemon=True)
        self._threads = [reader]
        reader.start()
        try:
            self._reset_and_wait_banner(self.config.banner_timeout_s, raise_on_timeout=True)
            version = banner_version(self.banner or "")
            if not version or not version.startswith("1.1"):
                raise GrblError(
                    f"{self.port}: unsupported firmware {self.banner!r}; this driver needs GRBL 1.1"
                )
            self.settings = self._read_settings_retrying()
            if self.check_settings:
                self.config.check(self.settings)
            self._request_status(self.config.reply_timeout_s)
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        """Stop the threads, close the port. Safe to call twice."""
        if self._serial is None:
            return
        with self._lock:
            self._running = False
            self._connected = False
            self._fail_outstanding("disconnected")
            self._changed.notify_all()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads = []
        port, self._serial = self._serial, None
        try:
            port.close()
        except Exception:  # noqa: BLE001 - closing a dead port must not raise
            pass

    def _read_settings_retrying(self) -> dict[int, float]:
        # Opening the port resets an Uno; our own 0x18 may land after GRBL started and reset it again.
        try:
            return self.read_settings()
        except GrblResetDuringCommand:
            return self.read_settings()

    # ------------------------------------------------------------------ writing
    def _write(self, data: bytes) -> None:
        port = self._serial
        if port is None:
            raise GrblError(f"{self.port}: not connected")
        with self._write_lock:
            try:
                port.write(data)
                return
            except Exception as error:  # noqa: BLE001 - pyserial raises several types on a dead port
                failure = error
        self._on_serial_lost(failure)  # outside the write lock: it tries to write a stop
        raise GrblError(f"{self.port}: serial write failed: {failure}") from failure

    def _write_realtime(self, data: bytes) -> bool:
        """Send a realtime byte; never takes the state lock. False if the port is gone."""
        try:
            self._write(data)
            return True
        except GrblError:
            return False

    def _send_line(
        self, line: str, *, jog: tuple[int, float] | None = None, timeout: float | None = None
    ) -> PendingLine:
        """Queue a line with character counting (waits for buffer room); returns its pending reply."""
        data = encode_line(line)
        timeout = self.config.reply_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                self._raise_if_dead()
                if self._outstanding_bytes + len(data) <= MAX_OUTSTANDING_BYTES:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise GrblTimeout(f"{self.port}: GRBL receive buffer stayed full for {timeout:.1f} s")
                self._changed.wait(left)
            pending = PendingLine(line, len(data), jog=jog)
            self._outstanding.append(pending)
            self._outstanding_bytes += len(data)
            self._write(data)
        return pending

    def _wait_reply(self, pending: PendingLine, timeout: float | None = None) -> PendingLine:
        timeout = self.config.reply_timeout_s if timeout is None else timeout
        if not pending.done.wait(timeout):
            self._fail_silent(f"no reply to {pending.line!r} within {timeout:.1f} s")
            raise GrblTimeout(f"{self.port}: no reply to {pending.line!r} within {timeout:.1f} s")
        if pending.reply == "reset":
            raise GrblResetDuringCommand(f"{self.port}: GRBL reset before answering {pending.line!r}")
        if pending.reply == "disconnected":
            raise GrblError(
                f"{self.port}: connection lost before GRBL answered {pending.line!r}: {self._fault}"
            )
        if pending.reply != "ok":
            raise GrblCommandError(pending.line, pending.code)
        return pending

    def send_command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send one line, wait for `ok`; returns the `$N=`/`[...]` lines GRBL sent before it."""
        return self._wait_reply(self._send_line(line, timeout=timeout), timeout).collected

    def read_settings(self) -> dict[int, float]:
        """`$$` -> {number: value}."""
        settings = {}
        for text in self.send_command("$$"):
            parsed = parse_setting(text)
            if parsed is not None:
                settings[parsed[0]] = parsed[1]
        if not settings:
            raise GrblError(f"{self.port}: GRBL answered `$$` with no settings")
        return settings

    def write_setting(self, number: int, value: float) -> None:
        """Write one `$N=value` and wait for its `ok` (GRBL writes EEPROM; one setting at a time)."""
        self.send_command(setting_line(number, value), timeout=max(self.config.reply_timeout_s, 5.0))
        self.settings[number] = float(value)

    # ------------------------------------------------------------------ faults
    def _faulted(self) -> None:
        """Called under the lock the moment a fault is set, so that whoever reads the state after it sees
        everything that goes with the fault (the driver: the position is lost)."""

    def _on_serial_lost(self, error: object) -> None:
        with self._changed:
            if self._fault is not None:
                return
            self._fault = f"serial connection lost on {self.port}: {error}"
            self._faulted()
            self._drop_queued_motion()
            self._event(self._fault)
            self._connected = False
            self._running = False
            self._fail_outstanding("disconnected")
            self._changed.notify_all()
        # Try to stop whatever is queued, in case only the reading side died.
        port = self._serial
        if port is not None:
            for byte in (JOG_CANCEL, SOFT_RESET):
                try:
                    with self._write_lock:
                        port.write(byte)
                except Exception:  # noqa: BLE001 - the port is gone; the fault is already reported
                    break

    def _fail_silent(self, reason: str) -> None:
        """The board stopped answering while the port is open: stop it (best effort) and report a fault."""
        with self._changed:
            if self._fault is not None:
                return
            self._fault = f"GRBL on {self.port} is not answering: {reason}"
            self._faulted()
            self._event(self._fault)
            self._drop_queued_motion()
            self._connected = False
            self._fail_outstanding("disconnected")
            self._changed.notify_all()
        self._write_realtime(JOG_CANCEL)
        self._write_realtime(SOFT_RESET)

    def _raise_if_dead(self) -> None:
        if self._fault is not None:
            raise GrblError(f"{self._fault} (reconnect to continue)")
        if not self._connected or self._serial is None:
            raise GrblError(f"{self.port}: not connected")

    # ------------------------------------------------------------------ waiting helpers
    def _reset_and_wait_banner(self, timeout: float, *, raise_on_timeout: bool) -> bool:
        with self._lock:
            seq = self._banner_seq
            self._expect_reset = True
        self._write(SOFT_RESET)
        deadline = time.monotonic() + timeout
        with self._changed:
            while self._banner_seq == seq:
                left = deadline - time.monotonic()
                if left <= 0 or self._fault is not None:
                    self._expect_reset = False
                    if raise_on_timeout:
                        heard = (
                            "nothing" if self._garbled == 0 else f"{self._garbled} lines that are not GRBL"
                        )
                        raise GrblTimeout(
                            f"no GRBL banner from {self.port} within {timeout:.1f} s after reset (heard {heard}); "
                            f"is a GRBL 1.1 board connected at {BAUD_RATE} baud?"
                        )
                    return False
                self._changed.wait(left)
        return True

    def _request_status(self, timeout: float) -> GrblStatus:
        """Send `?` and wait for a report newer than the request."""
        with self._lock:
            seq = self._status_seq
        self._write(STATUS_QUERY)
        deadline = time.monotonic() + timeout
        with self._changed:
            while self._status_seq == seq:
                self._raise_if_dead()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise GrblTimeout(f"{self.port}: no status report within {timeout:.1f} s")
                self._changed.wait(left)
            return self._grbl_status

    def _settled(self) -> bool:
        """Every line answered, and the latest status report came after the last answer (so it is current)."""
        return not self._outstanding and self._status_seq > self._status_seq_at_reply

