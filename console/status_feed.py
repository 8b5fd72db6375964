"""The console's status thread: the control process's ControlStatus stream and both workers' events.

A robot that is lost or in alarm, or a simulator episode that ended, stops motion (a mode fault); a worker's
error stops the robot and latches STOP.
"""

from __future__ import annotations

import queue
from typing import TYPE_CHECKING

from console.messages import ControlStatus, StopAck, WorkerEvent

if TYPE_CHECKING:
    from console.app import ConsoleApp


def run(app: ConsoleApp) -> None:
    status_q = app.channels.status
    event_queues = (app.channels.events, app.inference_channels.events)
    while not app._stopping.is_set():
        for q in event_queues:
            while True:
                try:
                    event = q.get_nowait()
                except queue.Empty:
                    break
                except (EOFError, OSError):
                    return
                apply_event(app, event)
        try:
            statuses = [status_q.get(timeout=0.02)]
            while True:  # take everything waiting: the GUI must never lag behind the robot
                try:
                    statuses.append(status_q.get_nowait())
                except queue.Empty:
                    break
        except queue.Empty:
            continue
        except (EOFError, OSError):
            return
        for status in statuses:
            apply_status(app, status)


def apply_status(app: ConsoleApp, status: ControlStatus) -> None:
    previous = app.latest_status
    app.latest_status = status
    app.status_history.append(status)
    if status.applied_source != "none":
        app.moves_applied[status.applied_source] += 1
        if app.recorder is not None:
            app.recorder.record_tick(app.frames_processed, status)
    if not status.connected and (previous is None or previous.connected):
        app.modes.fault(f"robot lost: {status.state}{' ' + status.alarm if status.alarm else ''}")
        app._warn(f"robot not connected ({status.state})")
    if status.alarm and (previous is None or previous.alarm != status.alarm):
        app.modes.fault(f"robot alarm {status.alarm}")
        app._warn(f"robot alarm {status.alarm}")
    if status.warning:
        app._warn(status.warning)
    if status.episode_done and (previous is None or not previous.episode_done):
        outcome = "target reached" if status.episode_success else "episode ended"
        app.modes.fault(f"simulator: {outcome}")


def apply_event(app: ConsoleApp, event) -> None:
    """A StopAck from the control process, or a WorkerEvent (ready, error, stop, source_ended, warning, info)."""
    if isinstance(event, StopAck):
        app.timings.stop_acknowledged(event)
        return
    if not isinstance(event, WorkerEvent):
        return
    if event.kind == "ready":
        app.workers_ready[event.worker] = True
        if event.worker == "inference":
            app.policy_available = "policy" in event.message
    elif event.kind == "error":
        app._worker_failed(event.message)
    elif event.kind == "stop":  # the control process latched STOP itself (robot reset, lost cable)
        app.press_stop(event.message)
        app._warn(event.message)
    elif event.kind == "source_ended":
        app.source_note = event.message
        app.modes.fault(event.message)
        app._warn(event.message)
    elif event.kind == "warning":
        app._warn(event.message)
    elif event.kind == "info":
        if event.message.startswith("source"):
            app.source_note = event.message
        if event.message.startswith("new episode"):
            app._warn(event.message)
