"""When the operator's robot actions may run, and what a lost robot position blocks (GUI side; GRBL only).

The control process detects the faults (console/control/grbl_plant.py); here are the console's rules:
Set origin, Unlock and Reconnect never run while the robot moves, and Reset stop waits for the origin after a
position loss (a reset, a position jump, a lost cable or a reconnect).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from console.messages import ControlStatus
from console.modes import Mode

if TYPE_CHECKING:
    from console.app import ConsoleApp

ACTION_LABELS = {"set_origin": "Set origin", "unlock": "Unlock", "reconnect": "Reconnect"}
UNLOCK_CONFIRM_S = 5.0  # the second click on Unlock must come within this long of the first


def origin_needed(status: ControlStatus | None) -> str:
    """Why Reset stop must wait for the origin ('' when it need not)."""
    if status is None or not status.position_lost:
        return ""
    return f"{status.position_lost}: put the wire at the access and press Set origin first"


def why_refused(app: ConsoleApp, name: str) -> str:
    """Why robot action `name` may not run now ('' when it may)."""
    label = ACTION_LABELS.get(name)
    if label is None:
        return f"unknown robot action {name!r}"
    if app.config.robot != "grbl":
        return f"{label} needs --robot grbl"
    status = app.latest_status
    if app.modes.mode is Mode.AUTONOMOUS:
        return f"{label} refused: the policy is driving (press IDLE first)"
    if status is not None and (status.state in ("Jog", "Run") or status.applied_source != "none"):
        return f"{label} refused: the robot is moving"
    if name != "reconnect" and (status is None or not status.connected):
        return f"{label} refused: robot not connected (press Reconnect)"
    return ""
