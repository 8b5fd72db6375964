"""A simulated robot: the `Robot` interface driving the simulator's guidewire.

`SimRobot(stepper)` takes any object with `step(action (2,) in [-1, 1]) -> (Observation, done, StepInfo)`
and an `inserted_mm` / `rotation_deg` readout (attribute or method), e.g. `hardware.sim.env.NavigationEnv`.
A move `(advance_mm, rotate_deg)` becomes normalised actions (2 mm, 15 deg per control step) split evenly
over as many control steps as needed; `move()` only queues them. Time advances one control step per
`tick()`: the console's control loop (or the simulator frame source) calls it at the control rate, and
`run_until_idle()` drains the queue for synchronous callers. When the episode ends (success, force,
time limit), queued motion is dropped and the state reads "Done" until `reset()`.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from typing import Any

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP, Robot, RobotFault, RobotStatus


def split_move(advance_mm: float, rotate_deg: float) -> list[tuple[float, float]]:
    """(advance_mm, rotate_deg) -> normalised actions, equal parts, each within [-1, 1]^2."""
    if not (math.isfinite(advance_mm) and math.isfinite(rotate_deg)):
        raise ValueError(f"move needs finite values, got advance_mm={advance_mm}, rotate_deg={rotate_deg}")
    a = advance_mm / MAX_ADVANCE_MM_PER_STEP
    r = rotate_deg / MAX_ROTATE_DEG_PER_STEP
    steps = math.ceil(max(abs(a), abs(r)) - 1e-9)
    if steps <= 0:
        return []
    return [(a / steps, r / steps)] * steps


def _read(obj: Any, name: str) -> float:
    value = getattr(obj, name)
    return float(value() if callable(value) else value)


class SimRobot(Robot):
    """Thread-safe simulated robot. `on_step` callbacks get (observation, done, info) after every tick."""

    def __init__(self, stepper: Any, *, step_when_idle: bool = True):
        if not callable(getattr(stepper, "step", None)):
            raise TypeError(f"SimRobot needs an object with step(action), got {type(stepper).__name__}")
        for name in ("inserted_mm", "rotation_deg"):
            if not hasattr(stepper, name):
                raise TypeError(f"SimRobot needs a {name} readout on {type(stepper).__name__}")
        self.stepper = stepper
        self.step_when_idle = step_when_idle  # idle ticks still advance the physics with a zero action
        self._lock = threading.RLock()
        self._queue: collections.deque[tuple[float, float]] = collections.deque()
        self._connected = False
        self._estop = False
        self._done = False
        self._fault: str | None = None
        self.last_step: tuple[Any, bool, Any] | None = None
        self.on_step: list[Callable[[Any, bool, Any], None]] = []

    # ------------------------------------------------------------------ Robot interface
    def connect(self) -> None:
        with self._lock:
            self._connected = True
            self._fault = None

    def disconnect(self) -> None:
        with self._lock:
            self._queue.clear()
            self._connected = False

    def status(self) -> RobotStatus:
        with self._lock:
            if not self._connected:
                state = "Disconnected"
            elif self._estop:
                state = "Alarm"
            elif self._done:
                state = "Done"
            else:
                state = "Jog" if self._queue else "Idle"
            alarm = self._fault or ("emergency stop (unlock to continue)" if self._estop else None)
            try:
                advance, rotate = _read(self.stepper, "inserted_mm"), _read(self.stepper, "rotation_deg")
            except Exception:  # noqa: BLE001 - e.g. the simulator before its first reset
                advance = rotate = None
            return RobotStatus(
                connected=self._connected,
                state=state,
                advance_mm=advance,
                rotate_deg=rotate,
                alarm=alarm,
                position_known=advance is not None,
            )

    @property
    def tip_force_n(self) -> float | None:
        """Tip contact force of the last control step (None before the first)."""
        info = self.last_step[2] if self.last_step else None
        return None if info is None else float(getattr(info, "tip_force_n", 0.0))

    @property
    def pending_steps(self) -> int:
        return len(self._queue)

    def move(self, advance_mm: float, rotate_deg: float) -> None:
        actions = split_move(advance_mm, rotate_deg)
        with self._lock:
            self._check_ready()
            if self._done:
                return  # the episode is over; the owner resets it
            self._queue.extend(actions)

    def stop(self) -> None:
        self._queue.clear()  # deque.clear is atomic: a stop never waits for a tick in progress

    def emergency_stop(self) -> None:
        self._estop = True
        self._queue.clear()

    def unlock(self) -> None:
        """Operator action after an emergency stop (as `$X` on the real robot)."""
        with self._lock:
            self._estop = False

    def _check_ready(self) -> None:
        if not self._connected:
            raise RobotFault("simulated robot: not connected")
        if self._fault is not None:
            raise RobotFault(f"simulated robot: {self._fault}")
        if self._estop:
            raise RobotFault("simulated robot: emergency stop latched; unlock() to continue")

    # ------------------------------------------------------------------ time
    def tick(self) -> tuple[Any, bool, Any] | None:
        """Run one control step with the next queued action (zero when idle). None if nothing was stepped."""
        with self._lock:
            if not self._connected or self._done or self._fault is not None:
                return None
            if self._queue and not self._estop:
                action = self._queue.popleft()
            elif self.step_when_idle:
                action = (0.0, 0.0)
            else:
                return None
            try:
                result = self.stepper.step(action)
            except Exception as error:
                self._fault = f"simulator step failed: {error}"
                self._queue.clear()
                raise RobotFault(self._fault) from error
            observation, done, info = result
            self.last_step = (observation, bool(done), info)
            if done:
                self._done = True
                self._queue.clear()
        for callback in list(self.on_step):
            callback(observation, bool(done), info)
        return self.last_step

    def run_until_idle(self, max_steps: int = 10_000) -> int:
        """Tick until the queue is empty (or the episode ends); returns the number of steps run."""
        steps = 0
        while self._queue and steps < max_steps:
            if self.tick() is None:
                break
            steps += 1
        return steps

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        """Reset the simulator (passes through to `stepper.reset`) and clear the done state and queue."""
        with self._lock:
            self._queue.clear()
            self._done = False
            self._fault = None
            self.last_step = None
            reset = getattr(self.stepper, "reset", None)
            return reset(*args, **kwargs) if callable(reset) else None
