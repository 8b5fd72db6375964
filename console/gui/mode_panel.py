"""The mode banner, this browser's role, and which buttons it may press (refreshed on every mode change)."""

from __future__ import annotations

import html
from typing import TYPE_CHECKING

from console.modes import Mode

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.gui.widgets import ClientWidgets
    from console.sessions import ClientSession

MODE_COLOURS = {"IDLE": "#8a94a6", "TELEOP": "#2f9e44", "AUTONOMOUS": "#1c7ed6", "STOPPED": "#e03131"}


def mode_html(mode: str, reason: str) -> str:
    """The coloured mode banner (its `#sf-mode` element's data-mode is what the browser tests read)."""
    colour = MODE_COLOURS.get(mode, "#888")
    return (f'<div id="sf-mode" data-mode="{mode}" style="padding:8px 12px;border-radius:6px;background:{colour};'
            f'color:white;font-family:sans-serif"><div style="font-size:22px;font-weight:700">{mode}</div>'
            f'<div style="font-size:12px;opacity:0.9">{html.escape(reason)}</div></div>')


def set_visible(widgets: ClientWidgets, visible: bool) -> None:
    """Show or hide everything a locked browser must not see."""
    for widget in widgets.shown_when_unlocked():
        widget.visible = visible


def refresh_mode(app: ConsoleApp, session: ClientSession) -> None:
    w = session.widgets
    if w is None:
        return  # the page is still being built
    mode = app.modes.mode
    w.mode.content = mode_html(mode.value, app.modes.reason)
    controls = app.browsers.may_control(session)
    if not session.authenticated:
        role = "Locked: enter the passcode."
    elif controls:
        role = "**This browser holds control.**"
    elif app.browsers.controller_id is None:
        role = "Nobody holds control."
    else:
        role = "**View only**: another browser holds control."
    w.role.content = role
    w.take_control.visible = session.authenticated and app.browsers.controller_id is None
    w.release_control.visible = controls
    for widget in w.controls():
        widget.disabled = not controls
    w.reset_stop.disabled = not controls or mode is not Mode.STOPPED
    w.stop.disabled = not session.authenticated
