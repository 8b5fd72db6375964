"""What each widget does. Every callback checks this browser's rights, then asks ConsoleApp (which enqueues)."""

from __future__ import annotations

import contextlib
from dataclasses import replace
from typing import TYPE_CHECKING

from console.gui.marks_panel import connect_marks_callbacks
from console.gui.mode_panel import set_visible
from console.gui.robot_panel import connect_robot_callbacks

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession

JOG_HZ = 20.0  # hold-to-jog callback rate; one move request per callback


def _note(session: ClientSession, text: str) -> None:
    with contextlib.suppress(Exception):
        session.client.add_notification("SplineFormer", text, auto_close_seconds=3.0, color="yellow")


def connect_callbacks(app: ConsoleApp, session: ClientSession) -> None:
    w = session.widgets
    browsers = app.browsers

    if w.unlock is not None:
        @w.unlock.on_click
        def _(_event) -> None:
            attempt = browsers.unlock(session, w.passcode.value)  # console.passcode_guard: limits, lockout
            if attempt:
                w.unlock_folder.visible = False
                browsers.grant_if_free(session)
                set_visible(w, True)
                app.refresh_mode_widgets()
            else:
                w.unlock_note.content = f"**{attempt.message}** Nothing is enabled."
                w.passcode.value = ""

    def controlled(callback):
        """Wrap a callback: only the controlling, authenticated browser gets through."""

        def wrapper(event) -> None:
            if browsers.may_control(session):
                callback(event)
            else:
                browsers.refused(session, str(getattr(getattr(event, "target", None), "label", "a command")))
                _note(session, "view only: this browser does not hold control")

        return wrapper

    def on_stop(_event) -> None:
        if browsers.may_stop(session):
            app.press_stop("STOP pressed in the browser")
        else:
            browsers.refused(session, "STOP")

    w.stop.on_click(on_stop)
    connect_robot_callbacks(app, session, controlled)  # Set origin, Unlock ($X), Reconnect (GRBL only)
    connect_marks_callbacks(app, session, controlled)  # Undo, Clear, Save, Load (clicks: ConsoleApp)
    w.reset_stop.on_click(controlled(lambda _event: app.reset_stop()))
    w.take_control.on_click(lambda _event: app.take_control(session))
    w.release_control.on_click(lambda _event: app.release_control(session))
    w.teleop.on_click(controlled(lambda _event: app.modes.request_teleop()))
    w.autonomous.on_click(controlled(lambda _event: app.request_autonomy()))
    w.idle.on_click(controlled(lambda _event: app.modes.request_idle()))

    @w.target.on_update
    def _(_event) -> None:
        if browsers.may_control(session):
            app.set_target(w.target.value.lower())
        else:
            browsers.refused(session, "Target")
            with contextlib.suppress(Exception):
                w.target.value = app.target.upper()

    if w.new_episode is not None:
        w.new_episode.on_click(controlled(lambda _event: app.new_episode()))

    if w.joystick_reconnect is not None:
        @w.joystick_reconnect.on_click
        @controlled
        def _(_event) -> None:
            if app.joystick is not None:
                app.joystick.request_reconnect()

    def jog(direction: tuple[float, float]):
        def on_hold(_event) -> None:
            if not browsers.may_control(session):
                browsers.refused(session, "jog")
                return
            speed = float(w.jog_speed.value)
            app.operator_move((direction[0] * speed, direction[1] * speed), "jog button")

        return on_hold

    # (advance, rotate) at full jog speed
    for button, direction in ((w.advance, (1.0, 0.0)), (w.retract, (-1.0, 0.0)),
                              (w.rotate_ccw, (0.0, 1.0)), (w.rotate_cw, (0.0, -1.0))):
        button.on_hold(jog(direction), callback_hz=JOG_HZ)

    def overlay_changed(_event) -> None:
        session.overlay = replace(
            session.overlay, show_spline=bool(w.show_spline.value), show_attention=bool(w.show_attention.value),
            attention_map=str(w.attention_map.value), attention_opacity=float(w.attention_opacity.value),
        )
        app.attention_overlay_changed()

    for widget in (w.show_spline, w.show_attention, w.attention_map, w.attention_opacity):
        widget.on_update(overlay_changed)
