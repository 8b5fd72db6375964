"""The safety layer between every command source (joystick, console buttons, policy) and a robot.

`SafetyLayer(robot)` is itself a `Robot`, so the console hands it out instead of the real one. It
- clamps each command to the per-step maxima (2 mm, 15 deg) and, where the position is known, to the
  travel window;
- rate-limits with a token bucket per axis (sustained speed, bursts of at most one full step);
- runs a watchdog: when moves stop arriving for `watchdog_timeout_s` while the robot was commanded to
  move, it stops the robot (sources that mean "hold still" call `heartbeat()` or send zero moves);
- latches an emergency stop until `reset_emergency_stop()` is called explicitly.
A stop always wins: a move that races a stop is dropped, or stopped again right after.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP, MoveCommand, Robot, RobotStatus


@dataclass(frozen=True)
class SafetyConfig:
    """Limits enforced on every command, whatever its source. Validated on creation."""

    max_advance_mm_per_command: float = MAX_ADVANCE_MM_PER_STEP  # one command moves at most this far
    max_rotate_deg_per_command: float = MAX_ROTATE_DEG_PER_STEP
    max_advance_speed_mm_s: float = 10.0  # sustained translation speed (token-bucket refill)
    max_rotate_speed_deg_s: float = 90.0  # sustained rotation speed
    advance_limits_mm: tuple[float, float] = (-300.0, 300.0)  # travel window (when the position is known)
    rotate_limits_deg: tuple[float, float] = (-720.0, 720.0)
    watchdog_timeout_s: float = 1.0  # stop the robot when no command arrives for this long while moving
    watchdog_check_s: float = 0.05  # how often the watchdog thread looks

    def __post_init__(self) -> None:
        for name in (
            "max_advance_mm_per_command",
            "max_rotate_deg_per_command",
            "max_advance_speed_mm_s",
            "max_rotate_speed_deg_s",
            "watchdog_timeout_s",
            "watchdog_check_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SafetyConfig.{name} must be a positive number, got {value}")
        for name in ("advance_limits_mm", "rotate_limits_deg"):
            low, high = getattr(self, name)
            if not low < high:
                raise ValueError(
                    f"SafetyConfig.{name} must be (low, high) with low < high, got {(low, high)}"
                )


@dataclass(frozen=True)
class SafetyEvent:
    time_s: float  # clock time of the event
    kind: str  # clamped, rate_limited, limit, dropped, watchdog, stop, estop, estop_reset, unlock, set_origin,
    # reconnect
    source: str  # who sent the command ("joystick", "console", "policy", ...)
    detail: str


class SafetyLayer(Robot):
    """Wraps a robot; thread-safe. `move()` returns the command actually forwarded (None if dropped)."""

    def __init__(
        self,
        robot: Robot,
        config: SafetyConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        watchdog_thread: bool = True,
    ):
        self.robot = robot
        self.config = config or SafetyConfig()
        self._clock = clock
        self._lock = threading.Lock()  # state
        self._move_lock = threading.Lock()  # serialises forwarding to the robot
        self._generation = 0  # bumped by every stop; moves from an older generation are dropped
        self._forwarded = 0
        self._estop = False
        self._estop_reason: str | None = None
        self._tokens = [self.config.max_advance_mm_per_command, self.config.max_rotate_deg_per_command]
        self._token_time = clock()
        self._last_command_time = clock()
        self._armed = False  # the robot was told to move since the last stop
        self.events: collections.deque[SafetyEvent] = collections.deque(maxlen=500)
        self._closing = threading.Event()
        self._watchdog: threading.Thread | None = None
        if watchdog_thread:
            self._watchdog = threading.Thread(target=self._watchdog_loop, name="safety-watchdog", daemon=True)
            self._watchdog.start()

    # ------------------------------------------------------------------ state
    @property
    def estop_latched(self) -> bool:
        return self._estop

    def _record(self, kind: str, source: str, detail: str) -> None:
        self.events.append(SafetyEvent(self._clock(), kind, source, detail))

    def status(self) -> RobotStatus:
        status = self.robot.status()
        if self._estop and status.alarm is None:
            from dataclasses import replace

            status = replace(status, alarm=f"emergency stop latched ({self._estop_reason})")
        return status

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> None:
        self.robot.connect()

    def disconnect(self) -> None:
        self.close()
        self.robot.disconnect()

    def close(self) -> None:
        """Stop the watchdog thread (the robot stays connected)."""
        self._closing.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=2.0)

    # ------------------------------------------------------------------ commands
    def move(self, advance_mm: float, rotate_deg: float, source: str = "unknown") -> MoveCommand | None:  # type: ignore[override]
        """Check, clamp and rate-limit one relative move, then forward it. None when nothing was forwarded."""
        if not (math.isfinite(advance_mm) and math.isfinite(rotate_deg)):
            raise ValueError(f"{source}: move needs finite values, got ({advance_mm}, {rotate_deg})")
        generation = self._generation
        with self._move_lock:
            with self._lock:
                now = self._clock()
                self._last_command_time = now
                if self._estop:
                    self._record("dropped", source, "emergency stop latched")
                    return None
                if generation != self._generation:
                    self._record("dropped", source, "a stop arrived while this move waited")
                    return None
                command = self._limit(advance_mm, rotate_deg, source, now)
                if command is None:
                    return None
                self._armed = True
            self.robot.move(command.advance_mm, command.rotate_deg)
            self._forwarded += 1
            return command

    def move_action(self, action, source: str = "unknown") -> MoveCommand | None:  # type: ignore[override]
        command = MoveCommand.from_action(action)
        return self.move(command.advance_mm, command.rotate_deg, source=source)

    def _limit(self, advance_mm: float, rotate_deg: float, source: str, now: float) -> MoveCommand | None:
        cfg = self.config
        requested = (advance_mm, rotate_deg)
        # 1. per-command maxima
        advance = max(-cfg.max_advance_mm_per_command, min(cfg.max_advance_mm_per_command, advance_mm))
        rotate = max(-cfg.max_rotate_deg_per_command, min(cfg.max_rotate_deg_per_command, rotate_deg))
        if (advance, rotate) != requested:
            self._record(
                "clamped", source, f"({advance_mm:+.3f} mm, {rotate_deg:+.3f} deg) -> per-command maximum"
            )
        # 2. travel window (only where the robot knows where it is)
        status = self.robot.status()
        if status.position_known and status.advance_mm is not None and status.rotate_deg is not None:
            limited = (
                _clamp_into(status.advance_mm, advance, cfg.advance_limits_mm),
                _clamp_into(status.rotate_deg, rotate, cfg.rotate_limits_deg),
            )
            if limited != (advance, rotate):
                self._record("limit", source, f"travel limit: ({advance:+.3f}, {rotate:+.3f}) -> {limited}")
                advance, rotate = limited
        # 3. rate limit: token buckets refilled at the sustained speed, capped at one full command
        elapsed = max(0.0, now - self._token_time)
        self._token_time = now
        speeds = (cfg.max_advance_speed_mm_s, cfg.max_rotate_speed_deg_s)
        caps = (cfg.max_advance_mm_per_command, cfg.max_rotate_deg_per_command)
        wanted = [advance, rotate]
        for axis in range(2):
            self._tokens[axis] = min(caps[axis], self._tokens[axis] + speeds[axis] * elapsed)
            if abs(wanted[axis]) > self._tokens[axis]:
                allowed = math.copysign(self._tokens[axis], wanted[axis])
                self._record("rate_limited", source, f"axis {axis}: {wanted[axis]:+.3f} -> {allowed:+.3f}")
                wanted[axis] = allowed
            self._tokens[axis] -= abs(wanted[axis])
        if wanted[0] == 0.0 and wanted[1] == 0.0:
            return None  # nothing to do (a zero move is a heartbeat)
        return MoveCommand(wanted[0], wanted[1])

    def heartbeat(self, source: str = "unknown") -> None:
        """A source that is alive but commands no motion (keeps the watchdog quiet)."""
        with self._lock:
            self._last_command_time = self._clock()

    def stop(self, source: str = "operator") -> None:  # type: ignore[override]
        """Stop now. Never waits for a move in progress; a move that slipped past is stopped again."""
        self._generation += 1
        forwarded = self._forwarded
        self._record("stop", source, "stop")
        self._armed = False
        self.robot.stop()
        with self._move_lock:  # any in-flight move has finished; later ones see the new generation
            raced = self._forwarded != forwarded
        if raced:
            self.robot.stop()

    def emergency_stop(self, source: str = "operator") -> None:  # type: ignore[override]
        """Latch the emergency stop and stop the robot hard. Moves are refused until `reset_emergency_stop()`."""
        self._estop = True
        self._estop_reason = source
        self._generation += 1
        self._armed = False
        self._record("estop", source, "emergency stop")
        try:
            self.robot.emergency_stop()
        finally:
            with self._move_lock:
                pass  # an in-flight move finished; the latch refuses the next ones
            self.robot.stop()

    def reset_emergency_stop(self, source: str = "operator") -> None:
        """Explicit operator action: release the latch (the robot may still need its own unlock)."""
        with self._lock:
            self._estop = False
            self._estop_reason = None
            self._tokens = [self.config.max_advance_mm_per_command, self.config.max_rotate_deg_per_command]
            self._token_time = self._clock()
        self._record("estop_reset", source, "emergency stop released")

    # ------------------------------------------------------------------ operator actions on the robot
    def unlock(self, source: str = "operator") -> None:
        """Explicit operator action: clear the robot's own alarm lock (GRBL `$X`). The latch here stays."""
        self._record("unlock", source, "robot unlock requested")
        self._robot_action("unlock")

    def set_origin(self, source: str = "operator") -> None:
        """Explicit operator action: the robot's current position becomes 0 mm, 0 deg (position known)."""
        self._record("set_origin", source, "origin set")
        self._robot_action("set_origin")

    def reconnect(self, source: str = "operator") -> None:
        """Explicit operator action: re-open the robot's connection (after a lost cable); the position becomes
        unknown. The latch here stays."""
        self._record("reconnect", source, "robot reconnect requested")
        self._generation += 1  # a move that raced the reconnect is dropped
        self._armed = False
        self._robot_action("reconnect")

    def _robot_action(self, name: str) -> None:
        action = getattr(self.robot, name, None)
        if action is None:
            return  # this robot has no such lock (the simulator always knows its position)
        action()

    # ------------------------------------------------------------------ watchdog
    def check_watchdog(self) -> bool:
        """Stop the robot if it was moving and commands stopped arriving. True if it fired."""
        with self._lock:
            silent_s = self._clock() - self._last_command_time
            fire = self._armed and silent_s > self.config.watchdog_timeout_s
            if fire:
                self._armed = False
        if fire:
            self._record("watchdog", "watchdog", f"no command for {silent_s:.2f} s: stopping")
            self.stop(source="watchdog")
        return fire

    def _watchdog_loop(self) -> None:
        while not self._closing.wait(self.config.watchdog_check_s):
            try:
                self.check_watchdog()
            except Exception as error:  # noqa: BLE001 - the watchdog must keep running; the fault is recorded
                self._record("watchdog", "watchdog", f"stop failed: {error}")


def _clamp_into(position: float, delta: float, limits: tuple[float, float]) -> float:
    """Shorten `delta` so position + delta stays inside limits; moves back towards the window stay allowed."""
    low, high = limits
    target = position + delta
    if delta > 0 and target > high:
        return max(0.0, high - position)
    if delta < 0 and target < low:
        return min(0.0, low - position)
    return delta
