"""Where each frame's time went and how fast STOP reached the robot: filled by the console, read by its
status panel and by benchmarks/console.py. Times are monotonic unless a name says `wall`."""

from __future__ import annotations

import time
from collections import deque

from console.messages import FrameMsg, InferenceResult, StopAck

# The parts of frame -> web server, in the order of each FrameTimings.frame_path_ms entry.
PATH_PARTS = ("wait_for_model", "model", "policy", "to_gui", "gui")
WALL_CLOCK_FRAMES = 2000  # frame_wall_s / frame_shown_wall_s keep about this many frames (oldest dropped)


class FrameTimings:
    """Recent timings of processed frames and STOPs (bounded: old entries drop out)."""

    def __init__(self) -> None:
        self.fps = 0.0  # processed frames per second over the last 30 frames
        self._received_s: deque = deque(maxlen=30)  # when the GUI got each of the last results
        self.model_latency_ms: deque = deque(maxlen=200)  # shape model on all planes, per frame
        self.result_gap_ms: deque = deque(maxlen=2000)  # between processed frames (what the stale check sees)
        self.display_latency_ms: deque = deque(maxlen=200)  # acquired -> handed to viser, per shown frame
        # Per shown frame, ms: acquired -> model start, model, policy, model end -> GUI thread, GUI (autonomy
        # step, overlay, JPEG, hand-over to viser); the names are PATH_PARTS.
        self.frame_path_ms: deque = deque(maxlen=400)
        self.frame_wall_s: dict[int, float] = {}  # frame_id -> wall-clock acquisition time
        self.frame_shown_wall_s: dict[int, float] = {}  # frame_id -> wall-clock time handed to viser
        self.stop_latency_ms: deque = deque(maxlen=50)  # STOP pressed -> the control process latched it
        # The live path (console.live_feed), apart from the model's: per live frame handed to viser.
        self.live_latency_ms: deque = deque(maxlen=400)  # acquired -> handed to viser
        self.live_frame_wall_s: dict[int, float] = {}  # frame_id -> wall-clock acquisition time
        self.live_shown_wall_s: dict[int, float] = {}  # frame_id -> wall-clock time handed to viser
        self._last_live_id: int | None = None
        self.stop_acks: deque = deque(maxlen=100)  # StopAck from the control process

    def result_received(self, result: InferenceResult, received_s: float, previous_s: float | None) -> None:
        """A result reached the GUI at `received_s`; the one before it at `previous_s` (None: the first)."""
        if previous_s is not None:
            self.result_gap_ms.append((received_s - previous_s) * 1e3)
        self.model_latency_ms.append(result.model_latency_ms)
        self.frame_wall_s[result.frame.frame_id] = time.time() - (received_s - result.frame.acquired_s)
        _drop_oldest(self.frame_wall_s)
        self._received_s.append(received_s)
        if len(self._received_s) >= 2:
            span_s = self._received_s[-1] - self._received_s[0]
            self.fps = (len(self._received_s) - 1) / span_s if span_s > 0 else 0.0

    def frame_shown(self, result: InferenceResult, received_s: float, shown_s: float) -> float:
        """The result's frame was handed to viser at `shown_s`; returns acquired -> shown in ms."""
        display_ms = (shown_s - result.frame.acquired_s) * 1e3
        self.display_latency_ms.append(display_ms)
        started_s = result.done_s - (result.model_latency_ms + result.policy_latency_ms) / 1e3
        self.frame_path_ms.append(((started_s - result.frame.acquired_s) * 1e3, result.model_latency_ms,
                                   result.policy_latency_ms, (received_s - result.done_s) * 1e3,
                                   (shown_s - received_s) * 1e3))
        self.frame_shown_wall_s[result.frame.frame_id] = time.time()
        _drop_oldest(self.frame_shown_wall_s)
        return display_ms

    def live_shown(self, frame: FrameMsg, shown_s: float) -> None:
        """A live frame was handed to viser at `shown_s` (console.live_feed)."""
        if frame.frame_id == self._last_live_id:
            return  # drawn again with a newer overlay: its latency was counted
        self._last_live_id = frame.frame_id
        self.live_latency_ms.append((shown_s - frame.acquired_s) * 1e3)
        now_wall_s = time.time()
        self.live_frame_wall_s[frame.frame_id] = now_wall_s - (shown_s - frame.acquired_s)
        self.live_shown_wall_s[frame.frame_id] = now_wall_s
        _drop_oldest(self.live_frame_wall_s)
        _drop_oldest(self.live_shown_wall_s)

    def stop_acknowledged(self, ack: StopAck) -> None:
        self.stop_acks.append(ack)
        self.stop_latency_ms.append((ack.seen_s - ack.event_set_s) * 1e3)

    def clear_frame_stats(self) -> None:
        """Forget the frame latencies so far (a benchmark starts measuring)."""
        for values in (self.display_latency_ms, self.model_latency_ms, self.frame_path_ms, self.result_gap_ms,
                       self.live_latency_ms):
            values.clear()


def _drop_oldest(by_frame: dict[int, float]) -> None:
    if len(by_frame) > WALL_CLOCK_FRAMES:
        for key in sorted(by_frame)[:WALL_CLOCK_FRAMES // 2]:
            del by_frame[key]
