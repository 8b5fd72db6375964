"""Where a fault happens: a console on the simulator, or on the fake GRBL board over a real pty.

Each world knows the robot's true motion: the simulator's applied control ticks, or the fake board's own
machine position sampled every 2 ms (not what the console believes).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from console.app import ConsoleApp, ConsoleConfig

READY_TIMEOUT_S = 300.0  # the shipped models load slowly on a loaded two-core machine


@dataclass(frozen=True)
class Reaction:
    """The robot after a fault at time t0."""

    still_after_s: float  # from the fault to the end of the last motion (0: it never moved again)
    moved_mm: float  # translation after the fault
    moved_deg: float  # rotation after the fault


class BoardTrace:
    """The fake board's machine position, sampled every `period_s` in a thread: (t, x_mm, y_deg)."""

    def __init__(self, board, period_s: float = 0.002) -> None:
        self.board = board
        self.period_s = period_s
        self.samples: list[tuple[float, float, float]] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="board-trace", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.wait(self.period_s):
            x, y = float(self.board.mpos[0]), float(self.board.mpos[1])
            if not self.samples or (x, y) != self.samples[-1][1:]:
                self.samples.append((time.monotonic(), x, y))

    def moved_since(self, t_s: float) -> float:
        before = [s for s in self.samples if s[0] <= t_s] or self.samples[:1]
        return abs(self.samples[-1][1] - before[-1][1]) if before else 0.0

    def reaction(self, t0_s: float) -> Reaction:
        at = [s for s in self.samples if s[0] <= t0_s]
        start = at[-1] if at else self.samples[0]
        later = [s for s in self.samples if s[0] > t0_s]
        if not later:
            return Reaction(0.0, 0.0, 0.0)
        end = later[-1]
        return Reaction(end[0] - t0_s, abs(end[1] - start[1]), abs(end[2] - start[2]))

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=1.0)


class World:
    """A running console and the truth about its robot."""

    name = ""
    app: ConsoleApp

    @property
    def origin(self) -> str:
        return f"http://127.0.0.1:{self.app.port}"

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.app.port}"

    def _start(self, config: ConsoleConfig) -> None:
        self.app = ConsoleApp(config)
        self.app.start()
        if not self.app.wait_ready(READY_TIMEOUT_S):
            raise TimeoutError(f"{self.name}: the console was not ready within {READY_TIMEOUT_S:.0f} s")

    def moved_since(self, t_s: float) -> float:
        raise NotImplementedError

    def reaction(self, t0_s: float) -> Reaction:
        raise NotImplementedError

    def close(self) -> None:
        self.app.close()


class SimWorld(World):
    """The console on its simulator (MuJoCo), first anatomy `seed`."""

    name = "simulator"

    def __init__(self, runs_dir: Path, factories: dict | None = None, joystick: str | None = None,
                 seed: int = 500000) -> None:
        self._start(ConsoleConfig(http_port=0, runs_dir=runs_dir, seed=seed, joystick=joystick,
                                  control_factories=dict(factories or {})))

    def _moves(self) -> list:
        return [s for s in list(self.app.status_history)
                if s.applied_source != "none" and np.any(np.abs(s.applied_action) > 1e-9)]

    def moved_since(self, t_s: float) -> float:
        return float(sum(abs(s.applied_action[0]) for s in self._moves() if s.tick_started_s > t_s))

    def reaction(self, t0_s: float) -> Reaction:
        history = list(self.app.status_history)
        before = [s for s in history if s.tick_started_s <= t0_s and s.advance_mm is not None]
        after = [s for s in self._moves() if s.tick_started_s + s.tick_ms / 1e3 > t0_s]
        if not after or not before:
            return Reaction(0.0, 0.0, 0.0)
        last = after[-1]
        end = [s for s in history if s.advance_mm is not None][-1]
        return Reaction(last.tick_started_s + last.tick_ms / 1e3 - t0_s, abs(end.advance_mm - before[-1].advance_mm),
                        abs(end.rotate_deg - before[-1].rotate_deg))


def write_test_video(path: Path, frames: int = 1200, fps: float = 20.0, size_px: int = 256) -> Path:
    """A bi-planar-free, plain video of a dark line growing upwards (the GRBL world's frame source)."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (size_px, size_px))
    for i in range(frames):
        image = np.full((size_px, size_px, 3), 170, np.uint8)
        top = size_px - 20 - (i % (size_px - 40))
        cv2.line(image, (size_px // 2, size_px - 1), (size_px // 2 + 10, top), (40, 40, 40), 2)
        writer.write(image)
    writer.release()
    return path


class GrblWorld(World):
    """The console with `--robot grbl` on the fake GRBL board (a real pty), frames from a video file."""

    name = "fake GRBL board"

    def __init__(self, runs_dir: Path, factories: dict | None = None, joystick: str | None = None) -> None:
        from hardware.grbl.fake import FakeGrbl

        runs_dir.mkdir(parents=True, exist_ok=True)
        video = write_test_video(runs_dir.parent / "grbl_world_frames.avi")
        self.board = FakeGrbl()
        self.trace = BoardTrace(self.board)
        try:
            self._start(ConsoleConfig(source=str(video), robot="grbl", serial_port=self.board.port, http_port=0,
                                      runs_dir=runs_dir, joystick=joystick,
                                      control_factories={k: v for k, v in (factories or {}).items() if k != "plant"}))
        except BaseException:
            self.trace.close()
            self.board.close()
            raise

    def moved_since(self, t_s: float) -> float:
        return self.trace.moved_since(t_s)

    def reaction(self, t0_s: float) -> Reaction:
        return self.trace.reaction(t0_s)

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.trace.close()
            self.board.close()


WORLDS = {"sim": SimWorld, "grbl": GrblWorld}
