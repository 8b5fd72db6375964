"""One browser's GUI put together: its widgets, their callbacks, and what it first shows."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

from console.gui.callbacks import connect_callbacks
from console.gui.mode_panel import refresh_mode, set_visible
from console.gui.status_panel import runs_html
from console.gui.widgets import add_widgets
from console.overlay import OverlayOptions

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession


def build_client_gui(app: ConsoleApp, session: ClientSession) -> None:
    """Make this browser's widgets (hidden until it is unlocked, when there is a passcode)."""
    session.widgets = add_widgets(session.client.gui, app.config, app.target, runs_html(app, session))
    connect_callbacks(app, session)
    session.overlay = OverlayOptions(display_size_px=app.config.display_size_px)
    with contextlib.suppress(Exception):
        session.client.scene.set_global_visibility(False)  # the viewport shows the live planes only
    set_visible(session.widgets, session.authenticated)
    refresh_mode(app, session)
