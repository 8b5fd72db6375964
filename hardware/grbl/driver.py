"""GRBL 1.1 serial driver: the real guidewire robot behind the `Robot` interface.

Threads: a reader thread splits what GRBL sends into replies (`ok` / `error:N`, matched in order to the
lines sent) and push messages (`<status>`, `ALARM:N`, `[MSG:...]`, banners); a control thread polls `?`
and feeds a move to GRBL as short one-axis jogs (`$J=G91 G21 X.. F..`), only while the distance already
queued in GRBL is small, so that a stop (0x85, escalated to 0x18) takes effect within about a millimetre.
Character counting keeps at most 126 bytes outstanding in GRBL's 128-byte RX buffer.

Safety rules: every (re)connect and every unsolicited banner makes the position unknown; `$X` is sent only
by `unlock()`; host-side travel limits apply around the origin (or, while the position is unknown, around
where the robot was when it was last reset); a lost serial line or a silent board becomes a reported
fault, never a hang.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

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
    LineKind,
    banner_version,
    classify_line,
    describe_alarm,
    describe_error,
    encode_line,
    jog_line,
    parse_setting,
    parse_status,
    setting_line,
)
from hardware.robot import Robot, RobotStatus

AXES = ("X", "Y")  # 0 = translation (mm), 1 = rotation (deg)
STATUS_TIMEOUT_S = 1.0  # no status report for this long while connected = the board is not answering


@dataclass
class _Pending:
    """One line sent to GRBL and waiting for its `ok` / `error:N`."""

    line: str
    nbytes: int
    jog: tuple[int, float] | None = None  # (axis, distance) for jog lines
    done: threading.Event = field(default_factory=threading.Event)
    reply: str | None = None  # "ok", "error:N", "reset", "disconnected"
    code: int | None = None
    collected: list[str] = field(default_factory=list)  # `$N=..`, `[...]` lines that came before the reply


class GrblRobot(Robot):
    """A GRBL 1.1 board on a serial port. Thread-safe; `stop()` and `emergency_stop()` never wait on moves."""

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

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self._connected = False
        self._fault: str | None = None
        self._alarm: str | None = None
        self._outstanding: collections.deque[_Pending] = collections.deque()
        self._outstanding_bytes = 0
        self._host_queue: collections.deque[tuple[int, float]] = collections.deque()
        self._grbl_status: GrblStatus | None = None
        self._status_seq = 0
        self._status_time = 0.0
        self._last_wco: tuple[float, ...] | None = None
        self._mpos: list[float] | None = None
        self._planned: list[float] | None = None  # where GRBL ends up once everything sent has run
        self._origin: list[float] | None = None
        self._position_known = False
        self._banner_seq = 0
        self._expect_reset = False
        self._needs_reset = False  # "[MSG:Reset to continue]": a critical alarm that only 0x18 clears
        self._ok_count = 0
        self._status_seq_at_reply = 0  # status count when the last ok/error arrived
        self._stop_depth = 0  # stops in progress (the watchdog and the operator may stop at once)
        self._garbled = 0
        self.banner: str | None = None
        self.settings: dict[int, float] = {}
        self.last_error: str | None = None
        self.messages: collections.deque[str] = collections.deque(maxlen=50)

    def _event(self, text: str) -> None:
        self.events.append(f"{time.strftime('%H:%M:%S')} {text}")

    @property
    def _stopping(self) -> bool:
        return self._stop_depth > 0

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
        control = threading.Thread(target=self._control_loop, name=f"grbl-ctl {self.port}", daemon=True)
        self._threads.append(control)
        control.start()
        self._event(f"connected to {self.banner} on {self.port}; position unknown")

    def disconnect(self) -> None:
        """Stop motion (best effort), stop the threads, close the port. Safe to call twice."""
        if self._serial is None:
            return
        if self._connected and self._fault is None and self._motion_pending():
            try:
                self.stop()
            except GrblError:
                pass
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
    ) -> _Pending:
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
            pending = _Pending(line, len(data), jog=jog)
            self._outstanding.append(pending)
            self._outstanding_bytes += len(data)
            self._write(data)
        return pending

    def _wait_reply(self, pending: _Pending, timeout: float | None = None) -> _Pending:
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

    # ------------------------------------------------------------------ reading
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
                self._host_queue.clear()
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
                    self._event(f"GRBL says {text}")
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
            if pending.jog is not None and self._planned is not None:
                axis, distance = pending.jog
                self._planned[axis] -= distance  # that jog will not run
                self._host_queue.clear()  # do not keep pushing into a limit or a locked state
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
            if self._planned is None:
                self._planned = list(self._mpos)
            if self._origin is None:
                self._origin = list(self._mpos)  # session reference while the position is unknown
        if status.state not in ("Idle", "Jog", "Run") and self._host_queue:
            # Hold, door, alarm...: drop the rest of the move rather than resume it later by surprise.
            self._host_queue.clear()
            self._event(f"GRBL in {status.state}: queued motion dropped")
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
        self._host_queue.clear()
        self._position_known = False
        self._origin = None  # re-referenced at the next status report
        self._planned = None
        if not solicited:
            self._event("GRBL reset unexpectedly (unsolicited banner): position unknown, motion cleared")

    def _fail_outstanding(self, reason: str) -> None:
        while self._outstanding:
            pending = self._outstanding.popleft()
            pending.reply = reason
            pending.done.set()
        self._outstanding_bytes = 0

    def _on_serial_lost(self, error: object) -> None:
        with self._changed:
            if self._fault is not None:
                return
            self._fault = f"serial connection lost on {self.port}: {error}"
            self._host_queue.clear()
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
            self._event(self._fault)
            self._host_queue.clear()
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

    def _motion_pending(self) -> bool:
        status = self._grbl_status
        jogs_outstanding = any(p.jog is not None for p in self._outstanding)
        return (
            bool(self._host_queue)
            or jogs_outstanding
            or (status is not None and status.state in ("Jog", "Run"))
        )

    # ------------------------------------------------------------------ control thread
    def _control_loop(self) -> None:
        next_poll = 0.0
        while self._running:
            now = time.monotonic()
            moving = self._motion_pending()
            if now >= next_poll:
                if not self._write_realtime(STATUS_QUERY):
                    return
                next_poll = now + (
                    self.config.poll_interval_s if moving else self.config.idle_poll_interval_s
                )
            if (
                self._status_time
                and now - self._status_time > STATUS_TIMEOUT_S + self.config.idle_poll_interval_s
            ):
                self._fail_silent(f"no status report for {now - self._status_time:.1f} s")
                return
            try:
                self._feed_jogs()
            except GrblError:
                pass  # the fault or error is recorded; the loop ends when the port is gone
            with self._changed:
                if self._running:
                    self._changed.wait(min(0.02, max(0.0, next_poll - time.monotonic())))

    def _queued_fraction(self) -> float:
        """How full GRBL's queue is, as a fraction of the allowed queued distance (both axes together)."""
        if self._planned is None or self._mpos is None:
            return math.inf
        return (
            abs(self._planned[0] - self._mpos[0]) / self.config.max_queued_mm
            + abs(self._planned[1] - self._mpos[1]) / self.config.max_queued_deg
        )

    def _stopped_short(self) -> bool:
        """GRBL went Idle before reaching the target (a feed hold or jog cancel on the board, a lost step
        count): drop the rest of the move instead of carrying on by surprise."""
        if self._planned is None or self._mpos is None:
            return False
        tolerances = (0.5 / self.config.steps_per_mm + 0.01, 0.5 / self.config.steps_per_deg + 0.01)
        if all(abs(p - m) <= t for p, m, t in zip(self._planned, self._mpos, tolerances, strict=True)):
            return False
        self._host_queue.clear()
        self._planned = list(self._mpos)
        self._event(
            "motion ended short of its target (hold or jog cancel on the board?): rest of the move dropped"
        )
        return True

    def _feed_jogs(self) -> None:
        with self._changed:
            while self._host_queue and not self._stopping and self._alarm is None and self._fault is None:
                status = self._grbl_status
                if status is None or status.state not in ("Idle", "Jog"):
                    return
                if status.state == "Idle" and self._settled() and self._stopped_short():
                    return
                axis, distance = self._host_queue[0]
                limit = self.config.max_queued_mm if axis == 0 else self.config.max_queued_deg
                if self._queued_fraction() + abs(distance) / limit > 1.0 + 1e-9:
                    return
                feed = self.config.jog_feed_mm_min if axis == 0 else self.config.jog_feed_deg_min
                line = jog_line(AXES[axis], distance, feed)
                if self._outstanding_bytes + len(line) + 1 > MAX_OUTSTANDING_BYTES:
                    return
                self._host_queue.popleft()
                self._planned[axis] += distance
                self._send_line(line, jog=(axis, distance))

    # ------------------------------------------------------------------ Robot interface
    def status(self) -> RobotStatus:
        with self._lock:
            grbl = self._grbl_status
            if self._fault is not None or not self._connected:
                state = "Disconnected"
            else:
                state = grbl.state if grbl is not None else "Unknown"
            known = self._position_known and self._mpos is not None and self._origin is not None
            advance = self._mpos[0] - self._origin[0] if known else None
            rotate = self._mpos[1] - self._origin[1] if known else None
            return RobotStatus(
                connected=self._connected and self._fault is None,
                state=state,
                advance_mm=advance,
                rotate_deg=rotate,
                alarm=self._fault or self._alarm,
                position_known=known,
            )

    def machine_position(self) -> tuple[float, float] | None:
        """GRBL's machine position (X mm, Y deg), whether or not it is referenced."""
        with self._lock:
            return None if self._mpos is None else (self._mpos[0], self._mpos[1])

    def move(self, advance_mm: float, rotate_deg: float) -> None:
        """Queue a relative move, clamped to the host travel limits; returns at once."""
        if not (math.isfinite(advance_mm) and math.isfinite(rotate_deg)):
            raise ValueError(
                f"move needs finite values, got advance_mm={advance_mm}, rotate_deg={rotate_deg}"
            )
        with self._changed:
            self._raise_if_dead()
            if self._alarm is not None:
                raise GrblError(f"{self.port}: robot in alarm: {self._alarm}; check it, then unlock()")
            if self._stopping:
                self._event("move dropped: a stop is in progress")
                return
            if self._planned is None or self._origin is None:
                raise GrblError(f"{self.port}: no position report from GRBL yet")
            end = list(self._planned)
            backlog = [0.0, 0.0]
            for axis, distance in self._host_queue:
                end[axis] += distance
                backlog[axis] += abs(distance)
            # Bound what waits on the host: a command source that floods moves cannot bank a long run-on.
            allowed = (
                max(0.0, self.config.max_backlog_mm - backlog[0]),
                max(0.0, self.config.max_backlog_deg - backlog[1]),
            )
            requested = tuple(
                math.copysign(min(abs(v), a), v)
                for v, a in zip((advance_mm, rotate_deg), allowed, strict=True)
            )
            if requested != (advance_mm, rotate_deg):
                self._event(f"move cut to {requested} to keep the host backlog within bounds")
            chunks_per_axis = []
            for axis, (limits, chunk) in enumerate(
                (
                    (self.config.advance_limits_mm, self.config.jog_chunk_mm),
                    (self.config.rotate_limits_deg, self.config.jog_chunk_deg),
                )
            ):
                low = self._origin[axis] + limits[0]
                high = self._origin[axis] + limits[1]
                target = min(max(end[axis] + requested[axis], low), high)
                distance = target - end[axis]
                if (requested[axis] > 0 and distance < 0) or (requested[axis] < 0 and distance > 0):
                    distance = 0.0  # already outside the window: only moves back towards it are allowed
                if abs(distance - requested[axis]) > 1e-9:
                    self._event(f"move on {AXES[axis]} clamped to the host travel limit ({distance:+.3f})")
                count = math.ceil(abs(distance) / chunk - 1e-9) if abs(distance) > 1e-6 else 0
                chunks_per_axis.append([distance / count] * count if count else [])
            # Interleave the axes so a combined move advances and rotates together.
            for index in range(max(len(chunks) for chunks in chunks_per_axis)):
                for axis, chunks in enumerate(chunks_per_axis):
                    if index < len(chunks):
                        self._host_queue.append((axis, chunks[index]))
            self._changed.notify_all()

    @contextlib.contextmanager
    def _stopping_motion(self, what: str, *, replan: bool):
        """Around a stop: counts it as in progress (no new motion is sent meanwhile), drops the host queue,
        logs a GrblError instead of raising it (a stop never raises: the fault is in status()), and at the
        end, with `replan`, takes the machine position as where GRBL ends up."""
        with self._lock:
            self._stop_depth += 1
        self._host_queue.clear()
        try:
            yield
        except GrblError as error:
            self._event(f"{what}: {error}")
        finally:
            with self._changed:
                if replan and self._mpos is not None and self._planned is not None:
                    self._planned = list(self._mpos)
                self._stop_depth -= 1
                self._changed.notify_all()

    def stop(self) -> None:
        """Cancel all motion: drop the host queue, jog-cancel (0x85) until GRBL leaves Jog, else soft reset."""
        with self._stopping_motion("stop", replan=True):
            if self._serial is None or self._fault is not None:
                return
            if not self._write_realtime(JOG_CANCEL):
                return
            self._wait_jog_cancelled()

    def _wait_jog_cancelled(self) -> None:
        deadline = time.monotonic() + self.config.stop_timeout_s
        with self._lock:
            oks = self._ok_count
            seq = self._status_seq
        self._write_realtime(STATUS_QUERY)
        last_query = time.monotonic()
        while True:
            with self._changed:
                self._changed.wait(0.01)
                if self._fault is not None:
                    return
                resend = False
                if self._ok_count != oks:  # a queued jog line was just planned: cancel it too
                    oks = self._ok_count
                    resend = True
                fresh = self._status_seq != seq
                state = self._grbl_status.state if self._grbl_status else None
                if fresh:
                    seq = self._status_seq
                    if state == "Jog":
                        resend = True
                    elif self._settled():
                        return  # out of Jog with nothing left in GRBL's buffer
            if resend:
                self._write_realtime(JOG_CANCEL)
            now = time.monotonic()
            if now > deadline:
                self._event(
                    f"jog cancel did not stop GRBL within {self.config.stop_timeout_s:.1f} s: soft reset"
                )
                self._reset_and_wait_banner(self.config.banner_timeout_s, raise_on_timeout=False)
                return
            if fresh or now - last_query > 0.05:
                self._write_realtime(STATUS_QUERY)
                last_query = now

    def emergency_stop(self) -> None:
        """Soft reset (0x18) at once: GRBL halts the steppers; position is lost (ALARM:3 if it was moving)."""
        with self._stopping_motion("emergency stop", replan=False):  # an error: the port is gone
            if self._serial is None or self._fault is not None:
                return
            self._event("emergency stop: soft reset")
            self._reset_and_wait_banner(min(self.config.banner_timeout_s, 2.0), raise_on_timeout=False)

    # ------------------------------------------------------------------ operator actions
    def unlock(self) -> None:
        """Send `$X` (kill alarm lock), after a soft reset if GRBL asked for one. Only on an explicit operator
        action: the position stays unknown."""
        self._event("operator unlock ($X)")
        if self._needs_reset:  # a critical alarm (hard/soft limit) answers nothing until a soft reset
            self._event("critical alarm: soft reset before unlocking")
            self._reset_and_wait_banner(self.config.banner_timeout_s, raise_on_timeout=True)
        self.send_command("$X")
        with self._changed:
            self._alarm = None
            self._planned = list(self._mpos) if self._mpos is not None else None
        self._request_status(self.config.reply_timeout_s)

    def set_origin(self) -> None:
        """Declare the current position as the origin (0 mm, 0 deg): the position becomes known."""
        self.wait_idle(timeout=5.0)
        with self._lock:
            self._raise_if_dead()
            self._origin = list(self._mpos)
            self._position_known = True
            self._event(f"origin set at machine X{self._mpos[0]:.3f} Y{self._mpos[1]:.3f}")

    def wait_idle(self, timeout: float) -> RobotStatus:
        """Block until everything queued has run and GRBL reports Idle; raise on timeout, alarm or fault."""
        deadline = time.monotonic() + timeout
        while True:
            status = self._request_status(
                min(self.config.reply_timeout_s, max(0.1, deadline - time.monotonic()))
            )
            with self._lock:
                if self._alarm is not None:
                    raise GrblError(f"{self.port}: robot in alarm: {self._alarm}")
                if status.state == "Idle" and not self._host_queue and self._settled():
                    return self.status()
            if time.monotonic() > deadline:
                raise GrblTimeout(f"{self.port}: robot still {status.state} after {timeout:.1f} s")
            time.sleep(0.02)
