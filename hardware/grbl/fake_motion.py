"""The fake GRBL board's planner and steppers (hardware/grbl/fake_board.py): jogs run in time.

Each jog is a straight block; blocks run one after another with trapezoidal speed (GRBL's `$110..` max rates
and `$120..` accelerations), without stopping between blocks in the same direction. A jog cancel (or a feed
hold during a jog) decelerates the current block to a stop and drops the rest.
"""

from __future__ import annotations

import collections
import math
import threading


class JogBlock:
    """One planned jog: a straight move of `delta` (3,) at `feed_per_min` (units/min)."""

    def __init__(self, delta: tuple[float, float, float], feed_per_min: float):
        self.delta = delta
        self.length = math.sqrt(sum(d * d for d in delta))
        self.unit = tuple(d / self.length for d in delta) if self.length > 0 else (0.0, 0.0, 0.0)
        self.feed_per_s = feed_per_min / 60.0
        self.done = 0.0  # distance travelled along the block


class FakeMotion:
    """A mixin of the fake board: the planner (`_planner`, at most 15 blocks) and the machine position
    `mpos` (3,). Reads the board's `settings` and `tick_s`; a jog that runs out sets the board's `state`
    from Jog back to Idle. Callers hold `_lock`."""

    settings: dict[int, float]
    tick_s: float
    state: str
    _lock: threading.RLock

    def _init_motion(self) -> None:
        self.mpos = [0.0, 0.0, 0.0]
        self._planner: collections.deque[JogBlock] = collections.deque()
        self._speed = 0.0  # along the current block, units/s
        self._cancelling = False

    @property
    def moving(self) -> bool:
        with self._lock:
            return bool(self._planner)

    def _planned_distance(self, axis: int) -> float:
        """Distance on `axis` still to run in the planner."""
        return sum(abs(b.unit[axis]) * (b.length - b.done) for b in self._planner)

    def _plan_jog(self, target: dict[int, float], *, relative: bool, scale: float, feed: float) -> str:
        """Append the jog to `target` {axis: value} (mm, or inches with scale 25.4): GRBL's reply."""
        start = [
            self.mpos[axis] + sum(b.unit[axis] * (b.length - b.done) for b in self._planner)
            for axis in range(3)
        ]
        end = list(start)
        for axis, value in target.items():
            end[axis] = start[axis] + value * scale if relative else value * scale
        if self.settings.get(20):
            for axis in range(3):
                travel = float(self.settings.get(130 + axis, 200.0))
                if not (-travel - 1e-9 <= end[axis] <= 1e-9):
                    return "error:15"
        delta = (end[0] - start[0], end[1] - start[1], end[2] - start[2])
        block = JogBlock(delta, feed * scale)
        if block.length > 1e-9:
            self._planner.append(block)
            self.state = "Jog"
        return "ok"

    def _advance(self, dt: float) -> None:
        """Run the planner for `dt` seconds."""
        while dt > 0 and self._planner:
            block = self._planner[0]
            accel = self._block_accel(block)
            cruise = self._block_speed(block)
            # Distance left before a stop is needed: this block plus following blocks in the same direction.
            ahead = block.length - block.done
            if not self._cancelling:
                for following in list(self._planner)[1:]:
                    if following.unit != block.unit:
                        break
                    ahead += following.length
            if self._speed * self._speed / (2.0 * accel) >= ahead - 1e-9:
                self._speed = max(self._speed - accel * dt, accel * self.tick_s)
            else:
                self._speed = min(self._speed + accel * dt, cruise)
            step = self._speed * dt
            left = block.length - block.done
            if step >= left:
                used = left / self._speed if self._speed > 0 else dt
                self._move(block, left)
                self._planner.popleft()
                if not self._planner or self._planner[0].unit != block.unit:
                    self._speed = 0.0
                dt -= used
            else:
                self._move(block, step)
                dt = 0.0
        if not self._planner:
            self._speed = 0.0
            if self._cancelling or self.state == "Jog":
                self._cancelling = False
                if self.state == "Jog":
                    self.state = "Idle"

    def _move(self, block: JogBlock, distance: float) -> None:
        block.done += distance
        for axis in range(3):
            self.mpos[axis] += block.unit[axis] * distance

    def _halt(self) -> None:
        self._planner.clear()
        self._speed = 0.0
        self._cancelling = False
        if self.state in ("Jog", "Run"):
            self.state = "Idle"

    def _begin_cancel(self) -> None:
        """Decelerate the current block to a stop and drop the rest of the planner."""
        self._cancelling = True
        if self._planner:
            current = self._planner[0]
            self._planner.clear()
            self._planner.append(current)
            accel = self._block_accel(current)
            stopping = self._speed * self._speed / (2.0 * accel)
            current.length = min(current.length, current.done + stopping)

    def _axis_limit(self, unit: tuple[float, ...], base: int, default: float) -> float:
        limit = math.inf
        for axis, component in enumerate(unit):
            if abs(component) > 1e-12:
                limit = min(limit, float(self.settings.get(base + axis, default)) / abs(component))
        return limit if math.isfinite(limit) else default

    def _block_accel(self, block: JogBlock) -> float:
        return self._axis_limit(block.unit, 120, 10.0)

    def _block_speed(self, block: JogBlock) -> float:
        return min(block.feed_per_s, self._axis_limit(block.unit, 110, 500.0) / 60.0)
