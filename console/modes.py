"""The console's mode machine: IDLE, TELEOP, AUTONOMOUS and a latched STOPPED, with explicit transitions.

Who may move the robot follows from the mode alone:
    IDLE        nobody (the robot is held still)
    TELEOP      the operator (joystick or on-screen jog buttons)
    AUTONOMOUS  the policy; any operator input switches to TELEOP at once (human override)
    STOPPED     nobody, until the operator presses "Reset stop" (emergency stop latch)

Faults during autonomy (stale frame, invalid or low-confidence prediction, lost robot, the controlling
browser leaving) drop to IDLE with the reason shown; a dead worker or STOP latches STOPPED.
Thread-safe: GUI callbacks, the joystick thread and the supervisor all call into one machine.
Listeners are called inside its lock, in order of the changes: they must only enqueue, never block.
"""

from __future__ import annotations

import contextlib
import enum
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass


class Mode(enum.Enum):
    IDLE = "IDLE"
    TELEOP = "TELEOP"
    AUTONOMOUS = "AUTONOMOUS"
    STOPPED = "STOPPED"


# Every transition the machine can make on request; anything else is refused.
ALLOWED_TRANSITIONS: dict[Mode, frozenset[Mode]] = {
    Mode.IDLE: frozenset({Mode.TELEOP, Mode.AUTONOMOUS, Mode.STOPPED}),
    Mode.TELEOP: frozenset({Mode.IDLE, Mode.AUTONOMOUS, Mode.STOPPED}),
    Mode.AUTONOMOUS: frozenset({Mode.IDLE, Mode.TELEOP, Mode.STOPPED}),
    Mode.STOPPED: frozenset({Mode.IDLE}),  # only through reset_stop()
}


@dataclass(frozen=True)
class Transition:
    """One mode change (or a refused request), as shown to the operator and recorded."""

    time_s: float  # time.time() of the change
    previous: Mode
    mode: Mode
    reason: str
    accepted: bool = True


class ModeMachine:
    """The single source of truth for who may move the robot."""

    def __init__(self, on_change: Callable[[Transition], None] | None = None) -> None:
        self._lock = threading.RLock()
        self._mode = Mode.IDLE
        self._reason = "started"
        self._listeners: list[Callable[[Transition], None]] = [on_change] if on_change else []

    # --- queries -------------------------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        with self._lock:
            return self._mode

    @property
    def reason(self) -> str:
        with self._lock:
            return self._reason

    def operator_may_move(self) -> bool:
        return self.mode is Mode.TELEOP

    def policy_may_move(self) -> bool:
        return self.mode is Mode.AUTONOMOUS

    @contextlib.contextmanager
    def holding(self, mode: Mode) -> Iterator[bool]:
        """Keep the mode from changing for the block; yields whether it is `mode`.

        Send a move inside the block: listeners run inside the same lock, so whatever they send when
        the mode ends goes after the move."""
        with self._lock:
            yield self._mode is mode

    def add_listener(self, listener: Callable[[Transition], None]) -> None:
        with self._lock:
            self._listeners.append(listener)

    # --- transitions ---------------------------------------------------------------------------------
    def _go(self, mode: Mode, reason: str) -> Transition:
        with self._lock:
            previous = self._mode
            if mode is previous:
                return Transition(time.time(), previous, mode, reason, accepted=True)
            if mode not in ALLOWED_TRANSITIONS[previous]:
                refused = Transition(time.time(), previous, previous, f"refused {mode.value}: {reason}", False)
                self._notify(refused)
                return refused
            self._mode = mode
            self._reason = reason
            transition = Transition(time.time(), previous, mode, reason)
            self._notify(transition)
            return transition

    def _notify(self, transition: Transition) -> None:
        for listener in list(self._listeners):
            listener(transition)

    def request_teleop(self, reason: str = "operator selected TELEOP") -> Transition:
        return self._go(Mode.TELEOP, reason)  # refused from STOPPED by ALLOWED_TRANSITIONS

    def request_autonomy(self, ready: bool = True, why_not: str = "") -> Transition:
        """Enter AUTONOMOUS if `ready` (fresh frame, valid prediction, robot connected, policy loaded)."""
        with self._lock:
            if not ready:
                refused = Transition(time.time(), self._mode, self._mode, f"refused AUTONOMOUS: {why_not}", False)
                self._notify(refused)
                return refused
            return self._go(Mode.AUTONOMOUS, "operator selected AUTONOMOUS")

    def request_idle(self, reason: str = "operator selected IDLE") -> Transition:
        with self._lock:
            if self._mode is Mode.STOPPED:  # a latched stop is left only through reset_stop()
                refused = Transition(time.time(), Mode.STOPPED, Mode.STOPPED, "refused IDLE: press Reset stop", False)
                self._notify(refused)
                return refused
            return self._go(Mode.IDLE, reason)

    def operator_input(self, source: str = "operator") -> Transition:
        """Joystick deflection or jog button. Overrides autonomy at once; starts TELEOP from IDLE."""
        with self._lock:
            if self._mode in (Mode.AUTONOMOUS, Mode.IDLE):
                verb = "override" if self._mode is Mode.AUTONOMOUS else "input"
                return self._go(Mode.TELEOP, f"human {verb}: {source}")
            return Transition(time.time(), self._mode, self._mode, f"{source} input", self._mode is Mode.TELEOP)

    def fault(self, reason: str) -> Transition:
        """Something makes motion unsafe but recoverable: AUTONOMOUS/TELEOP -> IDLE (robot held still)."""
        with self._lock:
            if self._mode in (Mode.AUTONOMOUS, Mode.TELEOP):
                return self._go(Mode.IDLE, reason)
            return Transition(time.time(), self._mode, self._mode, reason, accepted=False)

    def autonomy_fault(self, reason: str) -> Transition:
        """A fault that only matters while the policy drives (e.g. a low-confidence prediction)."""
        with self._lock:
            if self._mode is Mode.AUTONOMOUS:
                return self._go(Mode.IDLE, reason)
            return Transition(time.time(), self._mode, self._mode, reason, accepted=False)

    def stop(self, reason: str = "STOP pressed") -> Transition:
        """Emergency stop: latches until reset_stop()."""
        with self._lock:
            if self._mode is Mode.STOPPED:
                return Transition(time.time(), Mode.STOPPED, Mode.STOPPED, reason, accepted=True)
            return self._go(Mode.STOPPED, reason)

    def reset_stop(self, allowed: bool = True, why_not: str = "") -> Transition:
        """Leave the latched stop for IDLE (never straight into motion)."""
        with self._lock:
            if self._mode is not Mode.STOPPED:
                return Transition(time.time(), self._mode, self._mode, "no stop to reset", accepted=False)
            if not allowed:
                refused = Transition(time.time(), Mode.STOPPED, Mode.STOPPED, f"refused reset: {why_not}", False)
                self._notify(refused)
                return refused
            return self._go(Mode.IDLE, "stop reset by operator")
