"""The status table, the warnings list and the past runs (refreshed 4 times a second, sent when changed)."""

from __future__ import annotations

import html
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession

RUNS_LISTED_EVERY_S = 5.0  # the past runs are listed again this often (a directory listing)
RUNS_SHOWN = 10  # the newest this many recordings


def _fmt(value, spec: str, unit: str = "") -> str:
    return "–" if value is None else f"{value:{spec}}{unit}"


def refresh_status(app: ConsoleApp, session: ClientSession) -> None:
    w = session.widgets
    if w is None or not session.authenticated:
        return
    s = app.status_snapshot()
    action = s["policy_action"]
    stop_ms = s["stop_latency_ms"][-1] if s["stop_latency_ms"] else None
    disp = s["display_latency_ms"]
    disp_ms = sorted(disp)[len(disp) // 2] if disp else None
    robot = ("connected" if s["robot_connected"] else "**NOT CONNECTED**" if s["control_responding"]
             else "**CONTROL PROCESS NOT RESPONDING**")
    lines = [
        "| | |\n|---|---|",
        f"| Robot | {app.config.robot} · {robot} · {s['robot_state']}{' · STOP latched' if s['stopped_latch'] else ''} |",
        f"| Position | {_fmt(s['advance_mm'], '.1f', ' mm')} · {_fmt(s['rotate_deg'], '.1f', '°')}"
        + ("" if s["position_known"] else " · **unknown: set the origin**")
        + (f" ({html.escape(s['position_lost'])})" if s["position_lost"] else "") + " |",
        f"| Target | {s['target'].upper()} · distance {_fmt(s['distance_to_target_mm'], '.1f', ' mm')} |",
        f"| Tip force | {_fmt(s['tip_force_n'], '.2f', ' N')} |",
        f"| Frames | {s['fps']:.1f} /s · {s['frames_processed']} shown · {s['frames_dropped']} stale dropped"
        + (f" · **{html.escape(s['frame_hold'])}**" if s["frame_hold"] else "")
        + ("" if s["inference_responding"] else " · **INFERENCE WORKER NOT RESPONDING**") + " |",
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
    if w.shown_status != text:
        w.shown_status = text
        w.status.content = text
    warnings = list(app.warnings)
    if app.worker_dead:
        warnings.append((time.strftime("%H:%M:%S"), f"WORKER FAILED: {app.worker_dead}"))
    warnings_text = "\n".join(f"- `{stamp}` {html.escape(note)}" for stamp, note in reversed(warnings)) or "none"
    if w.shown_warnings != warnings_text:
        w.shown_warnings = warnings_text
        w.warnings.content = warnings_text
    now = time.monotonic()
    if now - w.runs_listed_s > RUNS_LISTED_EVERY_S:
        w.runs_listed_s = now
        runs = runs_html(app, session)
        if runs != w.shown_runs:
            w.shown_runs = runs
            w.runs.content = runs


def runs_html(app: ConsoleApp, session: ClientSession) -> str:
    """The newest recordings in runs_dir, each with a link that opens it in Rerun's web viewer in a new tab
    (the run being recorded: live) and the command that reviews it.

    A locked browser gets no links: with a passcode they carry the review server's key (console/review_web.py),
    and what a page holds reaches the browser even while hidden. A link's host is the one the browser used to
    reach the console (set as it is pressed), so it works from another machine too."""
    from console.run_segments import list_runs, run_size_bytes

    files = list_runs(Path(app.config.runs_dir))[:RUNS_SHOWN]  # each run once, by its first segment
    if not files:
        return "<p>no runs yet</p>"
    review = app.review_web
    links = review is not None and review.port is not None and session.authenticated
    live = [Path(p).resolve() for p in app.live_runs()] if links else []
    items = []
    for path in files:
        recording = app.run_path is not None and path.resolve() == Path(app.run_path).resolve()
        size_mb = run_size_bytes(path) / 1e6
        command = f"<code>splineformer review {html.escape(str(path))}</code>"
        if links:
            view = review.view_path(path.name, with_key=True)
            label = "open live" if path.resolve() in live else "open"
            link = (f'<a class="sf-run" href="{html.escape(review.base_url() + view, quote=True)}" target="_blank" '
                    f'rel="noopener" data-port="{review.port}" data-path="{html.escape(view, quote=True)}" '
                    f'onmousedown="this.href=location.protocol+\'//\'+location.hostname+\':\'+this.dataset.port'
                    f'+this.dataset.path">{label}</a>')
            head = f"<b>{html.escape(path.name)}</b> · {link}"
        else:
            head = f"<b>{html.escape(path.name)}</b>"
        note = " (recording now)" if recording else ""
        items.append(f"<li>{head}{note} · {size_mb:.1f} MB<br>{command}</li>")
    style = "margin:0;padding-left:1.2em;font-size:0.85em;line-height:1.5"
    return f'<ul id="sf-runs" style="{style}">' + "".join(items) + "</ul>"
