"""The console's supervisor thread, every 50 ms: a dead worker stops the robot; while the policy drives,
no fresh frame or a lost robot stops it; four times a second the status widgets are refreshed."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from console.modes import Mode

if TYPE_CHECKING:
    from console.app import ConsoleApp

CHECK_EVERY_S = 0.05
STATUS_WIDGETS_EVERY_S = 0.25


def run(app: ConsoleApp) -> None:
    widgets_refreshed_s = 0.0
    while not app._stopping.wait(CHECK_EVERY_S):
        for death in app.workers.deaths():
            if not app._stopping.is_set():
                app._worker_failed(f"{death}: robot stopped")
        if app.modes.mode is Mode.AUTONOMOUS:
            age_s = None if app.last_result_s is None else time.monotonic() - app.last_result_s
            for fault in app.autonomy.between_frames(age_s, app._robot_connected()):
                app.modes.autonomy_fault(fault)
        now = time.monotonic()
        if now - widgets_refreshed_s >= STATUS_WIDGETS_EVERY_S:
            widgets_refreshed_s = now
            app.refresh_status_widgets()
