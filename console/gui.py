"""The console's widgets, built per browser (viser client GUI): every callback only checks the browser's
rights and enqueues through ConsoleApp; nothing here touches the robot or the model.
"""

from __future__ import annotations

import contextlib
import hmac
import html
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from console.modes import Mode
from console.overlay import OverlayOptions

MODE_COLOURS = {"IDLE": "#8a94a6", "TELEOP": "#2f9e44", "AUTONOMOUS": "#1c7ed6", "STOPPED": "#e03131"}
MAX_TOKENS = 23


def build(app, session) -> None:
    gui = session.client.gui
    h = session.handles
    cfg = app.config
    h["title"] = gui.add_markdown("### SplineFormer console", order=0)
    if cfg.passcode is not None:
        with gui.add_folder("Unlock", order=1) as folder:
            h["unlock_folder"] = folder
            h["passcode"] = gui.add_text("Passcode", "", hint="the passcode the console was started with")
            h["passcode_mask"] = gui.add_html(passcode_mask_css(h["passcode"]))
            h["unlock"] = gui.add_button("Unlock", icon=None)
            h["unlock_note"] = gui.add_markdown("Enter the passcode to view and control.")

        @h["unlock"].on_click
        def _(_event) -> None:
            if hmac.compare_digest(str(h["passcode"].value).encode(), cfg.passcode.encode()):
                session.authenticated = True
                h["unlock_folder"].visible = False
                app._grant_control_if_free(session)
                _set_visible(session, True)
                app._refresh_mode_widgets()
            else:
                time.sleep(0.5)  # slows guessing down
                h["unlock_note"].content = "**Wrong passcode.** Nothing is enabled."
                h["passcode"].value = ""

    h["mode"] = gui.add_html(_mode_html("IDLE", "starting"), order=2)
    h["role"] = gui.add_markdown("", order=3)
    h["take"] = gui.add_button("Take control", order=4, visible=False)
    h["release"] = gui.add_button("Release control", order=9.5, visible=False, color="gray",
                                  hint="let another browser take control (motion stops)")
    h["stop"] = gui.add_button("STOP", color="red", order=5, hint="emergency stop: latches until Reset stop")
    h["reset"] = gui.add_button("Reset stop", order=6, color="gray")
    h["teleop"] = gui.add_button("TELEOP", color="green", order=7.1, hint="operator drives (jog buttons, joystick)")
    h["autonomous"] = gui.add_button("AUTONOMOUS", color="blue", order=7.2, hint="the policy drives; any jog overrides")
    h["idle"] = gui.add_button("IDLE (hold still)", color="gray", order=7.3)
    h["target"] = gui.add_dropdown("Target", ("BCA", "LCCA"), initial_value=app.target.upper(), order=8)
    if cfg.robot == "sim":
        h["episode"] = gui.add_button("New episode (simulator)", order=9, color="gray")
    # The frames get their own large panel on the left; the controls stay in the main panel on the right.
    panel = gui.add_panel()
    h["frames_panel"] = panel
    with panel.add_tab("Fluoroscopy") as tab:
        h["frames_tab"] = tab
        h["stop_big"] = gui.add_button("STOP", color="red", hint="emergency stop: latches until Reset stop")
        h["mode_big"] = gui.add_html(_mode_html("IDLE", "starting"))
        h["frame_info"] = gui.add_markdown("waiting for the first frame ...")
    with contextlib.suppress(Exception):
        panel.dock_left()
        panel.set_width(2 * cfg.display_size_px + 60)  # two planes side by side at their display size
        gui.main_panel.dock_right()
        gui.main_panel.set_width(420)
    with gui.add_folder("Jog (hold)", order=20) as jog:
        h["jog_folder"] = jog
        if cfg.joystick is not None:
            h["joystick_reconnect"] = gui.add_button("Reconnect joystick", color="gray")
        h["jog_speed"] = gui.add_slider("Jog speed", min=0.1, max=1.0, step=0.05, initial_value=0.5)
        h["advance"] = gui.add_button("Advance", icon=None)
        h["retract"] = gui.add_button("Retract")
        h["rotate_ccw"] = gui.add_button("Rotate CCW")
        h["rotate_cw"] = gui.add_button("Rotate CW")
    with gui.add_folder("Overlay", order=30, expand_by_default=False) as overlay:
        h["overlay_folder"] = overlay
        h["show_spline"] = gui.add_checkbox("Spline, control points, tip", True)
        h["show_attention"] = gui.add_checkbox("Attention heatmap", False)
        h["attention_map"] = gui.add_dropdown(
            "Map", ["encoder"] + [f"token {i}" for i in range(MAX_TOKENS)], initial_value="encoder")
        h["opacity"] = gui.add_slider("Opacity", min=0.0, max=1.0, step=0.05, initial_value=0.45)
    with gui.add_folder("Status", order=40) as status:
        h["status_folder"] = status
        h["status"] = gui.add_markdown("starting ...")
    with gui.add_folder("Warnings", order=50) as warn:
        h["warn_folder"] = warn
        h["warnings"] = gui.add_markdown("none")
    with gui.add_folder("Past runs", order=60, expand_by_default=False) as runs:
        h["runs_folder"] = runs
        h["runs"] = gui.add_markdown(_runs_markdown(app))

    def controlled(callback):
        """Wrap a callback: only the controlling, authenticated browser gets through."""

        def wrapper(event) -> None:
            if app.may_control(session):
                callback(event)
            else:
                _note(session, "view only: this browser does not hold control")

        return wrapper

    def on_stop(_event) -> None:
        if app.may_stop(session):
            app.press_stop("STOP pressed in the browser")

    h["stop"].on_click(on_stop)
    h["stop_big"].on_click(on_stop)

    @h["reset"].on_click
    @controlled
    def _(_event) -> None:
        app.reset_stop()

    @h["take"].on_click
    def _(_event) -> None:
        app.take_control(session)

    @h["release"].on_click
    def _(_event) -> None:
        app.release_control(session)

    @h["teleop"].on_click
    @controlled
    def _(_event) -> None:
        app.modes.request_teleop()

    @h["autonomous"].on_click
    @controlled
    def _(_event) -> None:
        app.request_autonomy()

    @h["idle"].on_click
    @controlled
    def _(_event) -> None:
        app.modes.request_idle()

    @h["target"].on_update
    def _(_event) -> None:
        if app.may_control(session):
            app.set_target(h["target"].value.lower())
        else:
            with contextlib.suppress(Exception):
                h["target"].value = app.target.upper()

    if "episode" in h:
        @h["episode"].on_click
        @controlled
        def _(_event) -> None:
            app.new_episode()

    if "joystick_reconnect" in h:
        @h["joystick_reconnect"].on_click
        @controlled
        def _(_event) -> None:
            if app.joystick is not None:
                app.joystick.request_reconnect()

    def jog(direction: tuple[float, float]):
        def on_hold(_event) -> None:
            if not app.may_control(session):
                return
            speed = float(h["jog_speed"].value)
            app.operator_move((direction[0] * speed, direction[1] * speed), "jog button")

        return on_hold

    h["advance"].on_hold(jog((1.0, 0.0)), callback_hz=20.0)
    h["retract"].on_hold(jog((-1.0, 0.0)), callback_hz=20.0)
    h["rotate_ccw"].on_hold(jog((0.0, 1.0)), callback_hz=20.0)
    h["rotate_cw"].on_hold(jog((0.0, -1.0)), callback_hz=20.0)

    def overlay_changed(_event) -> None:
        session.overlay = replace(
            session.overlay, show_spline=bool(h["show_spline"].value), show_attention=bool(h["show_attention"].value),
            attention_map=str(h["attention_map"].value), attention_opacity=float(h["opacity"].value),
        )
        app.attention_overlay_changed()

    for key in ("show_spline", "show_attention", "attention_map", "opacity"):
        h[key].on_update(overlay_changed)
    session.overlay = OverlayOptions(display_size_px=app.config.display_size_px)
    _set_visible(session, session.authenticated)
    refresh_mode(app, session)


def passcode_mask_css(handle) -> str:
    """A style rule that shows the passcode box's characters as dots.

    viser 1.1.1's text input has no password mode (`add_text` takes label, value, multiline, disabled,
    visible, hint, order) and renders a plain `<input>` whose label points at the element's id (`for=`);
    an HTML element's content is inserted as is, so a `<style>` there reaches that one input:
    `-webkit-text-security` masks it in Chromium, Safari and Firefox (114+), `:has` finds it by its label.
    The value still travels to the console over the websocket as typed (as any form field would).
    """
    uuid = str(handle._impl.uuid)  # noqa: SLF001 - the element id viser gives the label's `for`
    if not all(c.isalnum() or c == "-" for c in uuid):
        raise ValueError(f"unexpected viser element id {uuid!r}")
    return (f'<style>div:has(> div > p > label[for="{uuid}"]) input '
            "{ -webkit-text-security: disc; text-security: disc; }</style>")


def _set_visible(session, visible: bool) -> None:
    for key in ("mode", "role", "stop", "reset", "teleop", "autonomous", "idle", "target", "episode", "frames_panel",
                "jog_folder", "overlay_folder", "status_folder", "warn_folder", "runs_folder"):
        handle = session.handles.get(key)
        if handle is not None:
            handle.visible = visible


def _note(session, text: str) -> None:
    with contextlib.suppress(Exception):
        session.client.add_notification("SplineFormer", text, auto_close_seconds=3.0, color="yellow")


def _mode_html(mode: str, reason: str) -> str:
    colour = MODE_COLOURS.get(mode, "#888")
    return (f'<div id="sf-mode" data-mode="{mode}" style="padding:8px 12px;border-radius:6px;background:{colour};'
            f'color:white;font-family:sans-serif"><div style="font-size:22px;font-weight:700">{mode}</div>'
            f'<div style="font-size:12px;opacity:0.9">{html.escape(reason)}</div></div>')


def show_frames(app, session, frame, info: str = "") -> None:
    """Push this frame (console.overlay.EncodedFrame: all planes in one JPEG) to the browser at once.

    The JPEG bytes go straight into the image element (viser's `_data` property, the encoded image it would
    otherwise make itself from an array), so a frame is encoded once however many browsers watch; the
    element is created on first use and again when the frame size changes.
    """
    gui = session.client.gui
    with session.lock:
        handle = session.images.get("frame")
        if handle is None or handle_shape(session) != frame.shape:
            if handle is not None:
                handle.remove()
            with session.handles["frames_tab"]:
                handle = gui.add_image(np.zeros(frame.shape, np.uint8), format="jpeg",
                                       jpeg_quality=app.config.jpeg_quality)
            session.images["frame"] = handle
            session.handles["_frame_shape"] = frame.shape
        handle._data = frame.jpeg  # noqa: SLF001 - viser's own image prop (GuiImageProps._data), sent as is
        if info and session.handles.get("_frame_info") != info:
            session.handles["_frame_info"] = info
            session.handles["frame_info"].content = info
    with contextlib.suppress(Exception):
        session.client.flush()  # send now instead of at the end of viser's 1/60 s message window


def handle_shape(session) -> tuple | None:
    return session.handles.get("_frame_shape")


def refresh_mode(app, session) -> None:
    h = session.handles
    if "mode" not in h:
        return
    mode = app.modes.mode
    h["mode"].content = _mode_html(mode.value, app.modes.reason)
    h["mode_big"].content = _mode_html(mode.value, app.modes.reason)
    controls = app.may_control(session)
    if not session.authenticated:
        role = "Locked: enter the passcode."
    elif controls:
        role = "**This browser holds control.**"
    elif app.controller_id is None:
        role = "Nobody holds control."
    else:
        role = "**View only**: another browser holds control."
    h["role"].content = role
    h["take"].visible = session.authenticated and app.controller_id is None
    h["release"].visible = controls
    for key in ("reset", "teleop", "autonomous", "idle", "target", "episode", "joystick_reconnect", "advance", "retract", "rotate_ccw", "rotate_cw", "jog_speed"):
        handle = h.get(key)
        if handle is not None:
            handle.disabled = not controls
    h["reset"].disabled = not controls or mode is not Mode.STOPPED
    h["stop"].disabled = not session.authenticated
    h["stop_big"].disabled = not session.authenticated


def _fmt(value, spec: str, unit: str = "") -> str:
    return "–" if value is None else f"{value:{spec}}{unit}"


def refresh_status(app, session) -> None:
    h = session.handles
    if "status" not in h or not session.authenticated:
        return
    s = app.status_snapshot()
    action = s["policy_action"]
    stop_ms = s["stop_latency_ms"][-1] if s["stop_latency_ms"] else None
    disp = s["display_latency_ms"]
    disp_ms = sorted(disp)[len(disp) // 2] if disp else None
    robot = "connected" if s["robot_connected"] else "**NOT CONNECTED**"
    lines = [
        "| | |\n|---|---|",
        f"| Robot | {app.config.robot} · {robot} · {s['robot_state']}{' · STOP latched' if s['stopped_latch'] else ''} |",
        f"| Position | {_fmt(s['advance_mm'], '.1f', ' mm')} · {_fmt(s['rotate_deg'], '.1f', '°')} |",
        f"| Target | {s['target'].upper()} · distance {_fmt(s['distance_to_target_mm'], '.1f', ' mm')} |",
        f"| Tip force | {_fmt(s['tip_force_n'], '.2f', ' N')} |",
        f"| Frames | {s['fps']:.1f} /s · {s['frames_processed']} shown · {s['frames_dropped']} stale dropped |",
        f"| Control loop | {s['control_rate_hz']:.1f} Hz |",
        f"| Model latency | {_fmt(s['model_latency_ms'], '.1f', ' ms')} (all planes) |",
        f"| Frame → web server | {_fmt(disp_ms, '.0f', ' ms')} (median, acquired → handed to viser) |",
        "| Policy action | "
        + ("–" if action is None else f"advance {action[0]:+.2f} · rotate {action[1]:+.2f}")
        + (f" · **stall recovery: {s['policy_rule']}**" if s["policy_rule"] else "")
        + f" · {_fmt(s['policy_latency_ms'], '.1f', ' ms')} |",
        f"| Last STOP → robot | {_fmt(stop_ms, '.1f', ' ms')} |",
        f"| Recording | {'off' if not s['recording'] else Path(s['recording']).name + ' · ' + str(s['frames_recorded']) + ' frames'} |",
    ]
    if app.source_note:
        lines.append(f"| Source | {html.escape(app.source_note)} |")
    if app.joystick is not None:
        js = app.joystick
        lines.append(f"| Joystick | {html.escape(js.device_name or '?')} · "
                     f"{'connected' if js.connected else '**LOST**'} |")
    text = "\n".join(lines)
    if session.handles.get("_status_text") != text:
        session.handles["_status_text"] = text
        h["status"].content = text
    warnings = list(app.warnings)
    if app.worker_dead:
        warnings.append((time.strftime("%H:%M:%S"), f"WORKER FAILED: {app.worker_dead}"))
    wtext = "\n".join(f"- `{t}` {html.escape(w)}" for t, w in reversed(warnings)) or "none"
    if session.handles.get("_warn_text") != wtext:
        session.handles["_warn_text"] = wtext
        h["warnings"].content = wtext
    now = time.monotonic()
    if now - session.handles.get("_runs_s", 0.0) > 5.0:
        session.handles["_runs_s"] = now
        h["runs"].content = _runs_markdown(app)


def _runs_markdown(app) -> str:
    runs_dir = Path(app.config.runs_dir)
    files = sorted(runs_dir.glob("*.rrd"), key=lambda p: p.stat().st_mtime, reverse=True)[:10] if runs_dir.is_dir() else []
    if not files:
        return "no runs yet"
    lines = []
    for path in files:
        current = " (recording now)" if app.run_path and path.resolve() == Path(app.run_path).resolve() else ""
        size_mb = path.stat().st_size / 1e6
        lines.append(f"- `splineformer review {path}`{current} · {size_mb:.1f} MB")
    return "\n".join(lines)
