"""The console's results thread: each InferenceResult from the inference worker, in order.

Per result: remember it, time it, let the policy drive (in AUTONOMOUS), hand it to the live view for its
overlay (console.live_feed: the live frames themselves come apart, at the source's rate), record it.
"""

from __future__ import annotations

import contextlib
import queue
import time
from typing import TYPE_CHECKING

from console.autonomy import PolicyAnswer
from console.inference_worker import PolicyPoke
from console.messages import InferenceResult
from console.modes import Mode
from console.recorder import FrameRecord

if TYPE_CHECKING:
    from console.app import ConsoleApp


def run(app: ConsoleApp) -> None:
    results = app.inference_channels.results
    while not app._stopping.is_set():
        try:
            result = results.get(timeout=0.1)
        except queue.Empty:
            continue
        except (EOFError, OSError):
            return
        try:
            apply_result(app, result)
        except Exception as error:  # noqa: BLE001 - show it, keep the console alive
            app._warn(f"display failed: {error}")


def apply_result(app: ConsoleApp, result: InferenceResult) -> None:
    received_s = time.monotonic()
    app.latest_result = result
    app.timings.result_received(result, received_s, previous_s=app.last_result_s)
    app.last_result_s = received_s
    if result.policy_ran:
        app.last_policy = PolicyAnswer(result.policy_action, result.policy_note, result.policy_latency_ms,
                                       result.frame.step_index, result.frame.frame_id, result.policy_rule)
    app.frames_dropped += result.dropped_frames
    if not app.planes or set(app.planes) != set(result.frame.images):
        app.planes = tuple(sorted(result.frame.images, key=lambda p: (p != "ap", p)))
    app.frame_marks_seen(result.frame)  # --roadmap fits the planes; --marks simulator: a new anatomy's roadmap
    autonomy_step(app, result, received_s)
    command = app.take_last_command()
    app.live_feed.result_arrived(result, received_s)
    live = app.timings.live_latency_ms
    display_ms = live[-1] if live else None  # what the operator sees now: the newest live frame's latency
    if app.recorder is not None:
        status = app.latest_status
        action, source = command if command is not None else ((0.0, 0.0), "none")
        app.recorder.record_frame(FrameRecord(
            index=app.frames_processed, wall_time_s=time.time(), result=result, action=action,
            action_source=source, robot_advance_mm=status.advance_mm if status else None,
            robot_rotate_deg=status.rotate_deg if status else None,
            robot_state=status.state if status else "Unknown", display_latency_ms=display_ms,
        ))
    if result.error:
        app._warn(result.error)
    app.frames_processed += 1


def autonomy_step(app: ConsoleApp, result: InferenceResult, received_s: float) -> None:
    """In AUTONOMOUS: forward the policy's action, or hold still / stop on a bad frame."""
    if app.modes.mode is not Mode.AUTONOMOUS:
        return
    verdict = app.autonomy.judge_frame(result, received_s - result.frame.acquired_s)
    if verdict.fault:
        app.modes.autonomy_fault(verdict.fault)
    elif verdict.poke:
        with contextlib.suppress(queue.Full):
            app.inference_channels.commands.put_nowait(PolicyPoke())
    elif verdict.drive:
        with app.modes.holding(Mode.AUTONOMOUS) as driving:
            if driving:  # autonomy may have ended while this frame was checked
                app._send_move(result.policy_action, "policy", result.frame.frame_id, result.frame.step_index)
