"""The console's supervisor thread, every 50 ms: a dead or hung worker (its heartbeat too old) latches STOP;
while the policy drives, no fresh frame or a lost robot stops it; in TELEOP a stale frame holds the robot
still; a controlling browser that stops answering its keepalive pings stops motion and halts the robot
(console.liveness); four times a second the status widgets are refreshed."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from console.liveness import watch_controller, watch_teleop_frames, watch_workers
from console.modes import Mode

if TYPE_CHECKING:
    from console.app import ConsoleApp

CHECK_EVERY_S = 0.05
STATUS_WIDGETS_EVERY_S = 0.25


def _guarded(app: ConsoleApp, step) -> None:
    """One check; a failing one is shown and the others (dead workers above all) keep running."""
    try:
        step(app)
    except Exception as error:  # noqa: BLE001
        app._warn(f"supervisor: {step.__name__} failed: {type(error).__name__}: {error}")


def run(app: ConsoleApp) -> None:
    widgets_refreshed_s = 0.0
    while not app._stopping.wait(CHECK_EVERY_S):
        for death in app.workers.deaths():
            if not app._stopping.is_set():
                app._worker_failed(f"{death}: robot stopped")
        for step in (watch_workers, watch_controller, watch_teleop_frames):
            if not app._stopping.is_set():
                _guarded(app, step)
        if app.modes.mode is Mode.AUTONOMOUS:
            age_s = None if app.last_result_s is None else time.monotonic() - app.last_result_s
            for fault in app.autonomy.between_frames(age_s, app._robot_connected()):
                app.modes.autonomy_fault(fault)
        now = time.monotonic()
        if now - widgets_refreshed_s >= STATUS_WIDGETS_EVERY_S:
            widgets_refreshed_s = now
            app.refresh_status_widgets()
