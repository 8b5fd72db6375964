"""The queues and shared flags the control process shares with the GUI and the inference worker."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
from dataclasses import dataclass

from console.live_frames import SCREEN_MAX_PX
from console.signals import Heartbeat, SharedFlag, StopSignal, WakeFlag


@dataclass
class ControlChannels:
    """Everything the control process shares with the others (all picklable for spawn)."""

    commands: object  # mp.Queue of MoveRequest / CancelMoves / NewEpisode / ResetStop / Shutdown (bounded)
    status: object  # mp.Queue of ControlStatus (bounded, oldest dropped)
    events: object  # mp.Queue of StopAck / WorkerEvent (bounded, never dropped while there is room)
    frames: object  # mp.Queue of FrameMsg to the inference worker (bounded, oldest dropped)
    stop_event: object  # console.signals.StopSignal: STOP requested (latched until the GUI clears it)
    stop_time: object  # RawValue("d"): monotonic time STOP was requested (= stop_event.set_time)
    shutdown: object  # console.signals.SharedFlag: leave the loop
    position: object  # RawArray("d", 3): advance_mm, rotate_deg, known (read by the inference worker)
    frame_request: object = None  # console.signals.WakeFlag: the model wants the next frame (frames_on_demand)
    heartbeat: object = None  # console.signals.Heartbeat: stamped by the control loop every tick (console.liveness)
    display_frames: object = None  # mp.Queue of LiveFrame to the GUI: every frame, for the screen (latest only)
    screen_px: object = None  # RawValue("i"): a plane's longer side as the browsers show it (live_frames.screen_copy)


def worker_queue(ctx, maxsize: int):
    """A bounded mp.Queue whose creator never waits at exit to flush it.

    A process exits only after its queues' feeder threads have written everything put; a frame larger than the
    pipe's buffer, put on a queue whose reader is gone, holds the exit forever (CI's pytest hung after its summary
    on such a queue). The creator is the GUI or a test: what it had not sent when it exits has no one to read it.
    Each worker gets its own copy on spawn, which flushes at exit unless console.signals.run_worker cancels it
    (LATEST_ONLY_QUEUES): its events, the last of them saying why it stopped, still arrive."""
    q = ctx.Queue(maxsize=maxsize)
    q.cancel_join_thread()
    return q


def make_channels(ctx=None, frame_queue_size: int = 2) -> ControlChannels:
    ctx = ctx or mp.get_context("spawn")
    stop = StopSignal(ctx)
    return ControlChannels(
        commands=worker_queue(ctx, 64),
        status=worker_queue(ctx, 32),
        events=worker_queue(ctx, 256),
        frames=worker_queue(ctx, frame_queue_size),
        stop_event=stop,
        stop_time=stop.set_time,
        shutdown=SharedFlag(ctx),
        position=ctx.RawArray("d", 3),
        frame_request=WakeFlag(ctx),
        heartbeat=Heartbeat(ctx),
        display_frames=worker_queue(ctx, 2),
        screen_px=ctx.RawValue("i", SCREEN_MAX_PX),
    )


def put_latest(q: mp.Queue, item) -> bool:
    """Put without blocking; when the queue is full drop its oldest item (stale frames go first)."""
    for _ in range(3):
        try:
            q.put_nowait(item)
            return True
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                q.get_nowait()
    return False


def put_nowait(q: mp.Queue, item) -> None:
    """Put without blocking; when the queue is full the item is dropped."""
    with contextlib.suppress(queue.Full):
        q.put_nowait(item)
