"""The "Robot" folder (GRBL only): Set origin (wire at the access), Unlock ($X, after a confirming second
click) and Reconnect (re-open the serial port). Only the controlling browser may use them."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from console.robot_faults import UNLOCK_CONFIRM_S

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession

UNLOCK_ASK = f"**Unlock sends `$X`**: check the robot, then click Unlock again within {UNLOCK_CONFIRM_S:.0f} s."


def add_robot_widgets(gui, config) -> dict:
    """The folder's widgets as ClientWidgets fields (all None without --robot grbl)."""
    if config.robot != "grbl":
        return {}
    with gui.add_folder("Robot", order=25) as robot_folder:
        set_origin = gui.add_button("Set origin (wire at the access)", color="gray",
                                    hint="the wire is at the access: this is 0 mm, 0 deg (position known)")
        robot_unlock = gui.add_button("Unlock", color="gray", hint="GRBL alarm: send $X (asks to confirm)")
        robot_reconnect = gui.add_button("Reconnect", color="gray",
                                         hint="re-open the serial port (after a lost cable): position unknown")
        robot_note = gui.add_markdown("")
    return dict(robot_folder=robot_folder, set_origin=set_origin, robot_unlock=robot_unlock,
                robot_reconnect=robot_reconnect, robot_note=robot_note)


def connect_robot_callbacks(app: ConsoleApp, session: ClientSession, controlled) -> None:
    """`controlled` wraps a callback so that only the controlling browser gets through."""
    w = session.widgets
    if w.set_origin is None:
        return
    w.set_origin.on_click(controlled(lambda _event: app.robot_action("set_origin")))
    w.robot_reconnect.on_click(controlled(lambda _event: app.robot_action("reconnect")))

    @w.robot_unlock.on_click
    @controlled
    def _(_event) -> None:
        now = time.monotonic()
        if now - w.robot_unlock_armed_s > UNLOCK_CONFIRM_S:
            w.robot_unlock_armed_s = now  # the first click only asks
            w.robot_note.content = UNLOCK_ASK
            return
        w.robot_unlock_armed_s = 0.0
        w.robot_note.content = ""
        app.robot_action("unlock")
