"""What the control loop drives: a plant (the simulator or the real robot) and what it reports per tick.

A plant has `tick(action, source) -> TickResult` (one control tick; action (2,) in [-1, 1] or None to hold
still), `start_frames(publish, shutdown, request=None)`, `stop_now() -> bool` (from the stop watcher thread:
True when the robot is already stopped), `stop()`, `close()`, `new_episode(seed, target, wire)`, and the
attributes `lockstep` (policy moves answer the previous step's frame), `steps` and optionally
`default_rate_hz`. tests/console/console_standins.py has a toy one.
"""

from __future__ import annotations

from dataclasses import dataclass

from console.messages import FrameMsg


@dataclass
class TickResult:
    """What a plant reports after one tick."""

    connected: bool
    state: str
    advance_mm: float | None
    rotate_deg: float | None
    position_known: bool = True
    alarm: str | None = None
    frame: FrameMsg | None = None
    target: str | None = None
    distance_to_target_mm: float | None = None
    tip_force_n: float | None = None
    episode_done: bool = False
    episode_success: bool = False
    warning: str | None = None
    notes: tuple[str, ...] = ()  # more for the operator's warnings (GRBL messages, robot notices)
    latch: str | None = None  # latch STOP with this message (a robot reset or lost cable: position unknown)
    position_lost: str | None = None  # why the position is unknown until the origin is set (None: not lost)


class SafetyPlant:
    """What both plants share: a robot behind hardware.safety's layer, whose new events become warnings."""

    robot = None  # hardware.safety.SafetyLayer
    _safety_seen_s = -1e18

    def _tick_result(self, status, warning: str | None, **fields) -> TickResult:
        """The tick's result from the robot's status; without a warning of its own, the newest safety note."""
        notes, self._safety_seen_s = safety_warnings(self.robot, self._safety_seen_s)
        return TickResult(connected=status.connected, alarm=status.alarm,
                          warning=warning or (notes[-1] if notes else None), **fields)


def safety_warnings(layer, since_s: float) -> tuple[list[str], float]:
    """Travel-limit / watchdog / dropped-move events of a hardware.safety.SafetyLayer newer than `since_s`."""
    events = [e for e in list(getattr(layer, "events", [])) if e.time_s > since_s]
    texts = [f"safety layer: {e.kind} ({e.source}): {e.detail}" for e in events
             if e.kind in ("limit", "watchdog", "dropped")]
    return texts, max([since_s] + [e.time_s for e in events])
