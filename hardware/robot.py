"""The one interface every guidewire robot implements: the GRBL driver and the simulated robot alike.

Units: translation in millimetres (positive = advance into the patient), rotation in degrees.
A normalised action `a in [-1, 1]^2` means `(a[0] * MAX_ADVANCE_MM_PER_STEP, a[1] * MAX_ROTATE_DEG_PER_STEP)`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

MAX_ADVANCE_MM_PER_STEP = 2.0
MAX_ROTATE_DEG_PER_STEP = 15.0


class RobotFault(OSError):
    """A robot cannot do what was asked: not connected, lost connection, alarm, emergency stop latched."""


@dataclass(frozen=True)
class RobotStatus:
    connected: bool
    state: str  # "Idle", "Jog", "Run", "Hold", "Alarm", "Door", "Disconnected", "Unknown", ...
    advance_mm: float | None  # None while the position is unknown (after a reset or reconnect)
    rotate_deg: float | None
    alarm: str | None = None  # e.g. "ALARM:2" or a host-side fault; None when there is none
    position_known: bool = True
    position_lost: str | None = None  # why the position was lost (reset, jump, lost cable); None once the origin is set


@dataclass(frozen=True)
class MoveCommand:
    """A relative move. One control step of the policy or of teleoperation."""

    advance_mm: float
    rotate_deg: float

    @staticmethod
    def from_action(action: tuple[float, float] | list[float]) -> MoveCommand:
        """Scale a normalised action in [-1, 1]^2 to robot units (values outside are clamped)."""
        a0 = max(-1.0, min(1.0, float(action[0])))
        a1 = max(-1.0, min(1.0, float(action[1])))
        return MoveCommand(a0 * MAX_ADVANCE_MM_PER_STEP, a1 * MAX_ROTATE_DEG_PER_STEP)


class Robot(abc.ABC):
    """A 2-DoF guidewire robot. Use as a context manager: leaving the block stops and disconnects."""

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    @abc.abstractmethod
    def status(self) -> RobotStatus: ...

    @abc.abstractmethod
    def move(self, advance_mm: float, rotate_deg: float) -> None:
        """Start a relative move; returns without waiting for it to finish."""

    def move_action(self, action: tuple[float, float] | list[float]) -> None:
        command = MoveCommand.from_action(action)
        self.move(command.advance_mm, command.rotate_deg)

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop motion as soon as possible (cancel queued moves)."""

    @abc.abstractmethod
    def emergency_stop(self) -> None:
        """Stop hard, whatever it costs (e.g. a soft reset that loses the position)."""

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.stop()
        finally:
            self.disconnect()
