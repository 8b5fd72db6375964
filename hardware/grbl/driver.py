"""GRBL 1.1 serial driver: the real guidewire robot behind the `Robot` interface.

On the serial link (hardware/grbl/link.py: replies, status reports, character counting, faults) a control
thread polls `?` and feeds a move to GRBL as short one-axis jogs (`$J=G91 G21 X.. F..`), only while the
distance already queued in GRBL is small, so that a stop (0x85, escalated to 0x18) takes effect within about
a millimetre.

Safety rules: every (re)connect and every reset makes the position unknown; `$X` is sent only by `unlock()`;
host-side travel limits apply around the origin. A reset the host did not ask for (an unsolicited banner: power
cycle, brown-out, reset button), a position jump the commanded moves do not explain, a lost serial line and a
reconnect are position losses: `position_lost` says which, and `move()` refuses until `set_origin()`.

The origin lives on the host and on the board: `set_origin()` sends `G10 L20 P1 X0 Y0` (GRBL's G54 work
offset, kept in EEPROM) so the board's work position agrees, and checks the reported WCO. Across resets and
reconnects the host keeps the origin where the operator set it, carried by the last known position relative
to it (a reset puts MPos back at 0 wherever the robot stopped): the travel window never re-centres on the spot
where the robot stopped. A lost serial line or a silent board becomes a reported fault, never a hang.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time

from hardware.grbl.link import GrblLink
from hardware.grbl.protocol import (
    JOG_CANCEL,
    MAX_OUTSTANDING_BYTES,
    STATUS_QUERY,
    GrblCommandError,
    GrblError,
    GrblTimeout,
    jog_line,
)
from hardware.robot import Robot, RobotStatus

AXES = ("X", "Y")  # 0 = translation (mm), 1 = rotation (deg)
STATUS_TIMEOUT_S = 1.0  # no status report for this long while connected = the board is not answering


class GrblRobot(GrblLink, Robot):
    """A GRBL 1.1 board on a serial port. Thread-safe; `stop()` and `emergency_stop()` never wait on moves."""

    def __init__(self, *args, **kwargs) -> None:
        # Kept across resets and reconnects (not in _reset_state):
        self._carry: list[float] | None = None  # machine position minus origin at the last report
        self.position_lost: str | None = None  # why the position was lost; cleared by set_origin()
        self.position_losses = 0  # how many times it was lost (a new one: the console latches STOP)
        self._ever_connected = False
        self._connecting = False
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        super()._reset_state()
        self._host_queue: collections.deque[tuple[int, float]] = collections.deque()
        self._planned: list[float] | None = None  # where GRBL ends up once everything sent has run
        self._origin: list[float] | None = None  # machine position of the origin (travel window centre)
        self._reported: list[float] | None = None  # the previous machine position report
        self._position_known = False
        self._stop_depth = 0  # stops in progress (the watchdog and the operator may stop at once)

    @property
    def _stopping(self) -> bool:
        return self._stop_depth > 0

    # ------------------------------------------------------------------ connect / disconnect
    def connect(self) -> None:
        """Connect the link (hardware/grbl/link.py), then start the control thread. A connect after an earlier
        one is a position loss (an Uno resets when its port opens)."""
        reconnecting = self._ever_connected
        self._connecting = True  # banners during connect are ours (or the port opening's reset)
        try:
            super().connect()
        finally:
            self._connecting = False
        self._ever_connected = True
        if reconnecting and self.position_lost is None:
            self._lose_position("robot reconnected: position unknown")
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
        super().disconnect()

    # ------------------------------------------------------------------ what the link reports
    def _drop_queued_motion(self) -> None:
        self._host_queue.clear()

    def _on_refused_jog(self, axis: int, distance: float) -> None:
        if self._planned is not None:
            self._planned[axis] -= distance  # that jog will not run
            self._host_queue.clear()  # do not keep pushing into a limit or a locked state

    def _on_machine_position(self) -> None:
        mpos = self._mpos
        if self._origin is None:
            # First report after a (re)connect or reset: the origin stays where it was relative to the robot
            # (the reset moved MPos, not the robot); on the very first connect, the window centres here.
            carry = self._carry or [0.0, 0.0]
            self._origin = [m - c for m, c in zip(mpos, carry, strict=True)]
        elif self._reported is not None and self._planned is not None:
            jump = self._unexplained_jump(self._reported, mpos)
            if jump:
                self._origin = [m - c for m, c in zip(mpos, self._carry, strict=True)]
                self._planned = list(mpos)
                self._write_realtime(JOG_CANCEL)  # whatever GRBL still runs, stop it: before the loss is reported
                self._lose_position(f"robot reset: position unknown (position jumped without a command: {jump})")
        if self._planned is None:
            self._planned = list(mpos)
        self._reported = list(mpos)
        self._carry = [m - o for m, o in zip(mpos, self._origin, strict=True)]

    def _unexplained_jump(self, previous: list[float], now: list[float]) -> str:
        """'' when `now` lies on the commanded path from `previous` (towards where the sent jogs end, give or
        take what GRBL may still hold queued); else which axis left it, and how far."""
        slack = (
            self.config.max_queued_mm + self.config.position_jump_mm,
            self.config.max_queued_deg + self.config.position_jump_deg,
        )
        for axis, unit in enumerate(("mm", "deg")):
            low = min(previous[axis], self._planned[axis]) - slack[axis]
            high = max(previous[axis], self._planned[axis]) + slack[axis]
            if not low <= now[axis] <= high:
                return f"{AXES[axis]} {previous[axis]:.3f} -> {now[axis]:.3f} {unit}"
        return ""

    def _lose_position(self, reason: str) -> None:
        """The position is lost: moves are refused until set_origin(); the console latches STOP on it."""
        with self._changed:
            self._host_queue.clear()
            self._position_known = False
            self.position_lost = reason
            self.position_losses += 1
            self._changed.notify_all()
        self._notice(reason)

    def _faulted(self) -> None:
        self._lose_position(f"robot connection lost: position unknown ({self._fault})")

    def _on_board_state(self, state: str) -> None:
        if state not in ("Idle", "Jog", "Run") and self._host_queue:
            # Hold, door, alarm...: drop the rest of the move rather than resume it later by surprise.
            self._host_queue.clear()
            self._event(f"GRBL in {state}: queued motion dropped")

    def _on_reset(self, solicited: bool) -> None:
        self._host_queue.clear()
        self._position_known = False
        self._origin = None  # re-referenced at the next status report (carried: the window stays put)
        self._planned = None
        self._reported = None
        if not solicited and not self._connecting:
            self._lose_position("robot reset: position unknown (GRBL restarted by itself: unsolicited banner)")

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
                position_lost=self.position_lost,
            )

    def machine_position(self) -> tuple[float, float] | None:
        """GRBL's machine position (X mm, Y deg), whether or not it is referenced."""
        with self._lock:
            return None if self._mpos is None else (self._mpos[0], self._mpos[1])

    def work_position(self) -> tuple[float, float] | None:
        """GRBL's work position (MPos - WCO: relative to the board's G54 origin), None before a WCO report."""
        with self._lock:
            if self._mpos is None or self._last_wco is None or len(self._last_wco) < 2:
                return None
            return (self._mpos[0] - self._last_wco[0], self._mpos[1] - self._last_wco[1])

    def travel_window(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """The host travel window in machine coordinates: ((low, high) mm on X, (low, high) deg on Y)."""
        with self._lock:
            if self._origin is None:
                return None
            return tuple(
                (self._origin[axis] + limits[0], self._origin[axis] + limits[1])
                for axis, limits in enumerate((self.config.advance_limits_mm, self.config.rotate_limits_deg))
            )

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
            if self.position_lost is not None:
                raise GrblError(f"{self.port}: {self.position_lost}: set the origin before moving")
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
        """Declare the current position the origin (0 mm, 0 deg; the wire at the access): on the board as
        G54 (`G10 L20 P1 X0 Y0`, checked against the reported WCO) and on the host; the position becomes known
        and a position loss is acknowledged. Waits for the robot to be Idle; raises in alarm or on a fault."""
        self.wait_idle(timeout=5.0)
        try:
            self.send_command("G10 L20 P1 X0 Y0")
        except GrblCommandError as error:
            raise GrblError(f"{self.port}: GRBL would not set the origin: {error}") from error
        self._request_status(self.config.reply_timeout_s)
        with self._changed:
            self._raise_if_dead()
            wco = self._last_wco
            if wco is not None and any(abs(wco[axis] - self._mpos[axis]) > 0.01 for axis in range(2)):
                raise GrblError(
                    f"{self.port}: the board's work offset WCO {wco[:2]} does not match the position "
                    f"{tuple(self._mpos)} after G10 L20 (a G92 offset active? clear it with G92.1)"
                )
            self._origin = list(self._mpos)
            self._carry = [0.0, 0.0]
            self._planned = list(self._mpos)
            self._position_known = True
            self.position_lost = None
        self._notice(f"origin set (wire at the access) at machine X{self._mpos[0]:.3f} Y{self._mpos[1]:.3f}")

    def reconnect(self) -> None:
        """Close the port (if open) and open it again (after a lost cable): the position becomes unknown."""
        self.disconnect()
        self.connect()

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
