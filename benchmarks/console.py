"""End-to-end benchmark of the operator console: ratios measured in one run, on the simulator and on a
30 frames/s 1024 x 1024 video source (one plane and bi-planar), with the shape model's own rate for scale.

    python -m benchmarks.console [--seconds 20] [--stops 10] [--scenarios sim video biplanar] [--rounds N]
                                 [--video-fps 30] [--video-px 1024] [--checkpoint CKPT] [--policy-checkpoint P]
                                 [--no-browser] [--no-model-bench] [--grbl] [--json]

Each scenario starts the whole console (control process, inference worker, web server) with a real headless
Chromium watching (1400 x 900) and measures, over the same `seconds`:
- live frames: distinct frames handed to the browsers and displayed by the page (each picture names its frame;
  benchmarks/page_frames.py) per source frame (the span of frame numbers the source produced meanwhile);
- overlays: model results per second (both planes each) and overlays that reached the browsers;
- frame -> browser (p50, p95) for the live frame and for the overlay (acquisition of the frame the overlay was
  computed from -> the page showing it), and their server-side parts (-> handed to viser);
- STOP -> control process latched and the robot's queued motion dropped (p50, p95, max), and -> motion ended;
- the CPU left over: the idle share of all cores over the window (/proc/stat), and the load average;
- where the CPU went: cores used over the window by the web server and live view (this process), the control
  process, the inference worker and the browser (Chromium and Playwright's driver), from /proc/<pid>/stat.
On the simulator the policy drives (AUTONOMOUS); on the videos the console watches (the model runs all the
same). `splineformer bench`'s one-plane rate (model/shape/bench.py) and the model's per-stage times, float
against the fast path (bench.stage_timings), are measured in the same run, before the consoles start.
Absolute figures move with the machine and its load; the ratios within one run are what compares.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.page_frames import DISPLAYED_FRAMES_JS
from console.ports import free_local_port
from console.timings import PATH_PARTS  # the parts of frame -> web server (FrameTimings.frame_path_ms)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCENARIOS = ("sim", "video", "biplanar")  # the simulator; one-plane video; bi-planar video (hardware.plane_videos)


def _stats(values) -> dict:
    a = np.asarray(list(values), float)
    if a.size == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max()), "n": int(a.size)}


def cpu_times() -> tuple[float, float] | None:
    """(idle, total) jiffies of all cores from /proc/stat (idle includes iowait); None where there is none."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    values = [float(v) for v in fields[:8]]  # user nice system idle iowait irq softirq steal
    return values[3] + values[4], sum(values)


def cpu_left(start: tuple[float, float] | None, end: tuple[float, float] | None) -> dict:
    """The idle share of all cores between two cpu_times(), and as cores."""
    if start is None or end is None or end[1] <= start[1]:
        return {"cpu_idle_share": None, "cpu_idle_cores": None}
    share = (end[0] - start[0]) / (end[1] - start[1])
    return {"cpu_idle_share": share, "cpu_idle_cores": share * (os.cpu_count() or 1)}


def process_cpu_s(roles: dict[int, str]) -> dict[str, float]:
    """CPU seconds (user + system) used so far per role: the processes in `roles` (pid -> role) and, as "browser",
    every other descendant of this process (Chromium and Playwright's driver); from /proc/<pid>/stat."""
    ticks = float(os.sysconf("SC_CLK_TCK"))
    parents, used = {}, {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        pid = int(entry.name)
        parents[pid], used[pid] = int(fields[1]), (int(fields[11]) + int(fields[12])) / ticks
    out: dict[str, float] = {}
    for pid, seconds in used.items():
        role, ancestor = roles.get(pid), pid
        while role is None and ancestor > 1:
            ancestor = parents.get(ancestor, 1)
            if ancestor == os.getpid():
                role = "browser"
        if role is not None:
            out[role] = out.get(role, 0.0) + seconds
    return out


def cpu_by_role(start: dict[str, float], end: dict[str, float], seconds: float) -> dict[str, float]:
    """Cores used per role between two process_cpu_s() readings `seconds` apart (a role that ended counts 0)."""
    return {role: max(0.0, (end.get(role, 0.0) - start.get(role, 0.0)) / seconds) for role in sorted(end)}


def console_roles(app) -> dict[int, str]:
    """pid -> role of the console's own processes; the web server and live view run in this process."""
    roles = {os.getpid(): "web server + live view"}
    workers = getattr(app, "workers", None)
    for attr, role in (("control_proc", "control (robot, simulator)"), ("inference_proc", "inference (model)")):
        process = getattr(workers, attr, None)
        if process is not None and process.pid is not None:
            roles[process.pid] = role
    return roles


def live_counters(app) -> dict | None:
    """Hook: the live view's own counters (console.live_stats.LiveStats.snapshot: live frames received and
    shown, overlays shown, JPEG encodes, bytes per browser per second); None on a console without a live view."""
    feed = getattr(app, "live_feed", None)
    stats = getattr(feed, "stats", None)
    return stats.snapshot() if stats is not None and hasattr(stats, "snapshot") else None


def live_frame_id(app) -> int | None:
    """The newest live frame's number in the GUI process (the live view's, else the model's last frame)."""
    live = getattr(getattr(app, "live_feed", None), "live", None)
    if live is not None:
        return int(live.frame.frame_id)
    return int(app.latest_result.frame.frame_id) if getattr(app, "latest_result", None) is not None else None


def make_video(folder: Path, planes: tuple[str, ...], fps: float, size_px: int, seconds: float = 4.0) -> str:
    """A synthetic fluoroscopy clip per plane (a dark wire moving over a noisy background), `fps` and
    size_px x size_px, mp4 (OpenCV's mp4v); returns the console's source spec, replayed in a loop: the video
    file for one plane, the folder (hardware.plane_videos) for two."""
    import cv2

    rng = np.random.default_rng(0)
    count = max(2, int(round(seconds * fps)))
    background = cv2.GaussianBlur((rng.random((size_px, size_px)) * 60 + 110).astype(np.uint8), (0, 0), 3)
    noise = [(rng.random((size_px, size_px)) * 14).astype(np.uint8) for _ in range(8)]
    rows = np.arange(size_px // 10, size_px, 4, dtype=float)
    for p, plane in enumerate(planes):
        writer = cv2.VideoWriter(str(folder / f"{plane}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                 (size_px, size_px), False)
        for i in range(count):
            frame = background.copy()
            x = size_px / 2 + size_px / 5 * np.sin(2 * np.pi * (i / count + p / 4) + rows / size_px * 3)
            cv2.polylines(frame, [np.stack([x, rows], axis=1).astype(np.int32)], False, 40, max(1, size_px // 300))
            writer.write(cv2.add(frame, noise[i % len(noise)]))
        writer.release()
    return "loop:" + str(folder / "ap.mp4" if len(planes) == 1 else folder)


def _browser_latencies(seen: list, timings) -> dict:
    """From the page's [wall ms, live id, overlay id] changes: frame -> browser for live frames and overlays."""
    live_wall = getattr(timings, "live_frame_wall_s", None) or timings.frame_wall_s
    live_ms, overlay_ms, lives, overlays = [], [], set(), set()
    for t_ms, live, overlay in seen:
        if live not in lives:
            lives.add(live)
            if live in live_wall:
                live_ms.append(t_ms - live_wall[live] * 1e3)
        if overlay is not None and overlay not in overlays:
            overlays.add(overlay)
            if overlay in timings.frame_wall_s:
                overlay_ms.append(t_ms - timings.frame_wall_s[overlay] * 1e3)
    return {"live_frame_to_browser_ms": _stats(live_ms), "overlay_frame_to_browser_ms": _stats(overlay_ms),
            "browser_live_frames": len(lives), "browser_overlays": len(overlays)}


def _drive_or_watch(app, seconds: float, drive: bool) -> dict:
    """The measured window: the policy drives (restarted after each episode) or the console just watches."""
    from console.autonomy import STALE_FRAME_STOP
    from console.modes import Mode

    app.modes.request_teleop()
    restarts, episodes, stale_stops = 0, [], []
    app.modes.add_listener(lambda t: stale_stops.append(t.reason) if t.accepted and t.previous is Mode.AUTONOMOUS
                           and t.reason.startswith(STALE_FRAME_STOP) else None)
    moved_mm = app.latest_status.advance_mm if app.latest_status else 0.0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if drive and app.modes.mode is not Mode.AUTONOMOUS:
            if app.latest_status and app.latest_status.episode_done:
                episodes.append(app.latest_status.episode_success)
                app.new_episode()
                time.sleep(2.0)
            restarts += 0 if app.request_autonomy().accepted else 1
        time.sleep(0.2)
    return {"autonomy_restarts": restarts, "episodes_ended": len(episodes),  # each: a new anatomy, 2 s still
            "episodes_target_reached": sum(episodes), "stale_frame_stops": len(stale_stops),
            "policy_moved_mm": (app.latest_status.advance_mm - moved_mm) if drive and app.latest_status else None}


def _time_stops(app, stops: int) -> dict:
    seen_ms, ended_ms = [], []
    timings = app.timings
    for _ in range(stops):
        app.request_autonomy()
        time.sleep(0.6)
        acks = len(timings.stop_acks)
        app.press_stop("benchmark STOP")
        deadline = time.monotonic() + 5.0
        while len(timings.stop_acks) == acks and time.monotonic() < deadline:
            time.sleep(0.002)
        if len(timings.stop_acks) > acks:
            ack = timings.stop_acks[-1]
            seen_ms.append((ack.seen_s - ack.event_set_s) * 1e3)
            ended_ms.append((ack.robot_stopped_s - ack.event_set_s) * 1e3)
        time.sleep(0.3)
        app.reset_stop()
        time.sleep(0.2)
    return {"stop_to_control_process_ms": _stats(seen_ms), "stop_to_motion_ended_ms": _stats(ended_ms)}


def run(seconds: float = 20.0, stops: int = 10, checkpoint: str | None = None, policy_checkpoint: str | None = None,
        browser: bool = True, factories: dict | None = None, display: dict | None = None, source: str = "sim") -> dict:
    """One scenario: the console on `source` (a console source spec; "sim": the policy drives)."""
    from console.app import ConsoleApp, ConsoleConfig

    drive = source == "sim"
    runs = Path(tempfile.mkdtemp(prefix="bench-console-"))
    app = ConsoleApp(ConsoleConfig(http_port=free_local_port(), runs_dir=runs, checkpoint=checkpoint,
                                   policy_checkpoint=policy_checkpoint, control_factories=factories or {},
                                   source=source, **(display or {})))
    app.start()
    playwright = context = None
    profile = tempfile.mkdtemp(prefix="bench-chromium-")
    out: dict = {"source": source, "cpu_count": os.cpu_count(), "load_average_1min_start": os.getloadavg()[0]}
    try:
        if not app.wait_ready(timeout_s=300):
            raise RuntimeError(f"the console never processed a frame (source {source})")
        if drive and not app.policy_available:
            raise RuntimeError("no navigation policy loaded: the benchmark needs one (--policy-checkpoint)")
        page = None
        if browser:
            from playwright.sync_api import sync_playwright

            playwright = sync_playwright().start()
            context = playwright.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True,
                viewport={"width": 1400, "height": 900})
            page = context.pages[0] if context.pages else context.new_page()
            page.goto(f"http://127.0.0.1:{app.port}")
            page.get_by_role("button", name="AUTONOMOUS", exact=True).first.wait_for(timeout=60000)
            page.evaluate(DISPLAYED_FRAMES_JS)
            time.sleep(2.0)
        timings = app.timings
        timings.clear_frame_stats()
        roles = console_roles(app)
        counters0, id0, f0, cpu0 = live_counters(app), live_frame_id(app), app.frames_processed, cpu_times()
        used0 = process_cpu_s(roles)
        t0, wall_t0_ms = time.monotonic(), time.time() * 1e3
        ticks0 = app.latest_status.tick if app.latest_status else 0
        out.update(_drive_or_watch(app, seconds, drive))
        elapsed = time.monotonic() - t0
        counters1, id1, frames, cpu1 = live_counters(app), live_frame_id(app), app.frames_processed - f0, cpu_times()
        out.update(cpu_left(cpu0, cpu1))
        out["cpu_cores_by_role"] = cpu_by_role(used0, process_cpu_s(roles), elapsed)
        out["seconds"] = elapsed
        source_frames = (id1 - id0) if id0 is not None and id1 is not None else None
        out["source_frames"] = source_frames
        out["source_fps"] = source_frames / elapsed if source_frames is not None else None
        out["frames"] = frames  # model results (both planes each)
        out["fps_end_to_end"] = out["overlay_results_per_s"] = frames / elapsed
        out["live_counters"] = counters1  # hook: None until the console has a live view (console.live_stats)
        if counters0 is not None and counters1 is not None:
            shown = counters1["live_frames_shown"] - counters0["live_frames_shown"]
            out["live_frames_shown"] = shown
            out["live_frames_shown_per_s"] = shown / elapsed
            out["live_shown_per_source_frame"] = shown / source_frames if source_frames else None
            out["overlays_shown_per_s"] = (counters1["overlays_shown"] - counters0["overlays_shown"]) / elapsed
            out["display_bytes_per_s_per_browser"] = counters1.get("display_bytes_per_s")
        out["control_rate_hz"] = app.latest_status.rate_hz if app.latest_status else None
        out["control_ticks"] = (app.latest_status.tick if app.latest_status else 0) - ticks0
        out["model_latency_ms"] = _stats(timings.model_latency_ms)
        out["frame_gap_ms"] = _stats(timings.result_gap_ms)  # between processed frames: autonomy stops above the limit
        out["stale_frame_limit_ms"] = app.config.stale_frame_s * 1e3
        out["frame_to_server_ms"] = _stats(timings.display_latency_ms)  # the overlay's frame -> handed to viser
        out["live_frame_to_server_ms"] = _stats(getattr(timings, "live_latency_ms", ()))
        path = np.asarray(list(timings.frame_path_ms), float).reshape(-1, 5)  # (frames, 5) ms
        for i, name in enumerate(PATH_PARTS):
            out[f"path_{name}_ms"] = _stats(path[:, i])
        if page is not None:
            seen = [(t_ms, live, overlay) for t_ms, live, overlay in page.evaluate("() => window.__sf")
                    if t_ms >= wall_t0_ms]  # only what the page showed in the window
            out.update(_browser_latencies(seen, timings))
            out["frame_to_browser_ms"] = out["overlay_frame_to_browser_ms"]  # the name of earlier reports
            out["browser_frames_per_s"] = out["browser_live_frames"] / elapsed
            out["browser_live_per_source_frame"] = (out["browser_live_frames"] / source_frames if source_frames
                                                    else None)
            out["path_server_to_browser_ms"] = _stats(
                t_ms - timings.frame_shown_wall_s[o] * 1e3 for t_ms, _, o in seen if o in timings.frame_shown_wall_s)
        out.update(_time_stops(app, stops))
        out["load_average_1min_end"] = os.getloadavg()[0]
    finally:
        if context is not None:
            context.close()
        if playwright is not None:
            playwright.stop()
        app.close()
        shutil.rmtree(profile, ignore_errors=True)
        shutil.rmtree(runs, ignore_errors=True)
    return out


def model_scale(checkpoint: str | None = None, frames: int = 20, stage_pairs: int = 10) -> dict:
    """`splineformer bench`'s one-plane rate (its default 2 threads) and the per-stage times of the float model
    and the fast path (1 thread, as in the inference worker), in this run."""
    from model.defaults import SHAPE_CHECKPOINT
    from model.shape.bench import run_benchmark, stage_timings

    path = Path(checkpoint) if checkpoint else SHAPE_CHECKPOINT
    bench = run_benchmark(path, frames=frames, threads=2)
    stages = stage_timings(path, pairs=stage_pairs, threads=1)
    return {"splineformer_bench_fps_one_plane": bench["fps"], "splineformer_bench_latency_ms": bench["latency_ms"],
            "model_stages_ms": stages}


def run_suite(seconds: float = 20.0, stops: int = 10, scenarios: tuple[str, ...] = SCENARIOS,
              checkpoint: str | None = None, policy_checkpoint: str | None = None, browser: bool = True,
              factories: dict | None = None, display: dict | None = None, video_fps: float = 30.0,
              video_px: int = 1024, model_bench: bool = True, rounds: int = 1) -> dict:
    """Every scenario and the model's own rate, in one run; ratios to the source and to the model. With
    `rounds` > 1 the scenarios run that many times in turn, each scenario's numbers are the medians over its
    rounds (combine_rounds) and `spread` holds their lowest and highest."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    out: dict = {"cpu_count": os.cpu_count(), "load_average_1min_start": os.getloadavg()[0], "scenarios": {},
                 "rounds": rounds}
    if model_bench:
        out.update(model_scale(checkpoint))
    videos = Path(tempfile.mkdtemp(prefix="bench-video-"))
    every: dict[str, list[dict]] = {name: [] for name in scenarios}
    try:
        sources = {}
        for name in scenarios:
            if name == "sim":
                sources[name] = "sim"
            else:
                folder = videos / name
                folder.mkdir()
                sources[name] = make_video(folder, ("ap",) if name == "video" else ("ap", "lat"), video_fps, video_px)
        for _ in range(rounds):  # in turn, so a slow spell of the host falls on every scenario alike
            for name in scenarios:
                result = run(seconds, stops, checkpoint, policy_checkpoint, browser=browser, factories=factories,
                             display=display, source=sources[name])
                if name != "sim":
                    result["source_nominal_fps"] = video_fps
                    result["source_size_px"] = video_px
                bench_fps = out.get("splineformer_bench_fps_one_plane")
                result["overlay_results_per_bench_fps"] = (result["overlay_results_per_s"] / bench_fps if bench_fps
                                                           else None)
                every[name].append(result)
    finally:
        shutil.rmtree(videos, ignore_errors=True)
    for name, results in every.items():
        out["scenarios"][name] = combine_rounds(results) if rounds > 1 else results[0]
    if rounds > 1:
        out["spread"] = {name: round_spread(results) for name, results in every.items()}
    out["load_average_1min_end"] = os.getloadavg()[0]
    return out


def _median_or_none(values: list) -> float | None:
    values = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return float(np.median(values)) if values else None


def combine_rounds(results: list[dict]) -> dict:
    """One scenario's rounds -> one result: every number of the table (TABLE_ROWS) and every process's cores
    the median over the rounds (a p50/p95/max entry field by field); the rest from the last round."""
    combined = dict(results[-1])
    for _, key, _ in TABLE_ROWS:
        values = [r.get(key) for r in results]
        if all(isinstance(v, dict) for v in values):
            fields = set().union(*values) - {"n"}
            combined[key] = {f: _median_or_none([v.get(f) for v in values]) for f in fields}
            combined[key]["n"] = sum(int(v.get("n") or 0) for v in values)
        else:
            combined[key] = _median_or_none(values)
    roles = set().union(*(r.get("cpu_cores_by_role", {}) for r in results))
    combined["cpu_cores_by_role"] = {role: _median_or_none([r.get("cpu_cores_by_role", {}).get(role)
                                                            for r in results]) for role in roles}
    return combined


SPREAD_KEYS = (  # issue 21's targets: (key, field of a p50/p95/max entry or None, label)
    ("browser_live_per_source_frame", None, "displayed / source frames"),
    ("overlay_results_per_s", None, "overlays/s"),
    ("live_frame_to_browser_ms", "p95", "live frame -> browser p95 ms"),
    ("overlay_frame_to_browser_ms", "p95", "overlay frame -> browser p95 ms"))


def round_spread(results: list[dict]) -> dict:
    """key -> [lowest, highest] over the rounds of the numbers issue 21 sets targets for (p95 for latencies)."""
    spread = {}
    for key, field, _ in SPREAD_KEYS:
        values = [r.get(key) for r in results]
        values = [v.get(field) if field and isinstance(v, dict) else v for v in values]
        values = [float(v) for v in values if isinstance(v, (int, float))]
        if values:
            spread[key] = [min(values), max(values)]
    return spread


def run_grbl_stop(stops: int = 10) -> dict:
    """STOP latency on the GRBL path: the control process drives a GrblRobot (behind the safety layer) on the
    fake GRBL 1.1 board from hardware.grbl.fake (a real pseudo-terminal), jogging, then STOP."""
    import multiprocessing as mp

    from console.control.channels import make_channels
    from console.control.config import ControlConfig
    from console.control.loop import control_main
    from console.messages import MoveRequest, ResetStop, StopAck, WorkerEvent
    from hardware.grbl.fake import FakeGrbl

    ctx = mp.get_context("spawn")
    seen_ms, ended_ms = [], []
    with FakeGrbl() as board:
        channels = make_channels(ctx)
        proc = ctx.Process(target=control_main, args=(ControlConfig(robot="grbl", serial_port=board.port), channels),
                           daemon=True)
        proc.start()
        try:
            deadline = time.monotonic() + 30.0
            ready = False
            while not ready and time.monotonic() < deadline:
                try:
                    event = channels.events.get(timeout=0.5)
                except Exception:  # noqa: BLE001 - queue.Empty
                    continue
                if isinstance(event, WorkerEvent) and event.kind == "ready":
                    ready = True
                elif isinstance(event, WorkerEvent) and event.kind == "error":
                    raise RuntimeError(event.message)
            if not ready:
                raise RuntimeError("the GRBL control process did not become ready")
            for _ in range(stops):
                for _ in range(12):  # ~0.6 s of jogging at 20 Hz: GRBL is in Jog when STOP comes
                    channels.commands.put(MoveRequest((0.5, 0.0), "operator", time.monotonic()))
                    time.sleep(0.05)
                channels.stop_event.set()
                ack = None
                deadline = time.monotonic() + 5.0
                while ack is None and time.monotonic() < deadline:
                    try:
                        event = channels.events.get(timeout=0.1)
                    except Exception:  # noqa: BLE001
                        continue
                    if isinstance(event, StopAck):
                        ack = event
                if ack is not None:
                    seen_ms.append((ack.seen_s - ack.event_set_s) * 1e3)
                    ended_ms.append((ack.robot_stopped_s - ack.event_set_s) * 1e3)
                time.sleep(0.2)
                channels.stop_event.clear()
                channels.commands.put(ResetStop())
                time.sleep(0.2)
        finally:
            channels.shutdown.set()
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
            for q in (channels.commands, channels.status, channels.events, channels.frames):
                q.cancel_join_thread()
    return {"grbl_stop_to_control_process_ms": _stats(seen_ms), "grbl_stop_to_idle_ms": _stats(ended_ms)}


def _fmt(stats: dict, unit: str = "ms") -> str:
    if not stats or stats.get("median") is None:
        return "n/a"
    return f"median {stats['median']:.1f} {unit}, p95 {stats['p95']:.1f} {unit}, max {stats['max']:.1f} {unit} (n={stats['n']})"


def _cell(value, digits: int = 1) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, dict):
        if value.get("median") is None:
            return "n/a"
        return f"{value['median']:.0f} / {value['p95']:.0f}" + (f" / {value['max']:.0f}" if "max" in value else "")
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


TABLE_ROWS = (  # (label, key, digits)
    ("source frames/s", "source_fps", 1),
    ("live frames shown/s (server)", "live_frames_shown_per_s", 1),
    ("live shown / source frames (server)", "live_shown_per_source_frame", 2),
    ("live frames/s in the browser", "browser_frames_per_s", 1),
    ("live in browser / source frames", "browser_live_per_source_frame", 2),
    ("overlays/s (results, both planes)", "overlay_results_per_s", 1),
    ("overlays/s reaching the browsers", "overlays_shown_per_s", 1),
    ("overlays/s / bench fps (one plane)", "overlay_results_per_bench_fps", 2),
    ("model both planes ms p50/p95/max", "model_latency_ms", 0),
    ("live frame -> browser ms p50/p95/max", "live_frame_to_browser_ms", 0),
    ("overlay frame -> browser ms p50/p95/max", "overlay_frame_to_browser_ms", 0),
    ("live frame -> server ms p50/p95/max", "live_frame_to_server_ms", 0),
    ("overlay frame -> server ms p50/p95/max", "frame_to_server_ms", 0),
    ("STOP -> control process ms p50/p95/max", "stop_to_control_process_ms", 0),
    ("STOP -> motion ended ms p50/p95/max", "stop_to_motion_ended_ms", 0),
    ("CPU left over (cores idle)", "cpu_idle_cores", 2),
    ("stale-frame stops", "stale_frame_stops", 0),
)


def _range_cell(low_high: list[float] | None) -> str:
    """[lowest, highest] as "0.82-0.92" for ratios, "13-15" for rates and milliseconds."""
    if low_high is None:
        return "n/a"
    digits = 2 if low_high[1] < 10 else 0
    return f"{low_high[0]:.{digits}f}-{low_high[1]:.{digits}f}"


def format_table(out: dict) -> str:
    """The suite's report as a text table: one column per scenario."""
    names = list(out["scenarios"])
    width = max(len(label) for label, _, _ in TABLE_ROWS) + 2
    lines = [f"CPU cores: {out['cpu_count']}, load average {out['load_average_1min_start']:.1f} -> "
             f"{out['load_average_1min_end']:.1f}"]
    if "splineformer_bench_fps_one_plane" in out:
        stages = out["model_stages_ms"]
        lines.append(f"splineformer bench (one plane, 2 threads): {out['splineformer_bench_fps_one_plane']:.1f} "
                     "frames/s")
        lines.append("model stages, both planes, 1 thread, ms (float -> fast path, ratio): " + ", ".join(
            f"{stage} {stages['float'][stage]:.1f} -> {stages['fast'][stage]:.1f} ({stages['ratio'][stage]:.2f}x)"
            for stage in stages["ratio"]))
    lines.append("".ljust(width) + "".join(name.rjust(18) for name in names))
    for label, key, digits in TABLE_ROWS:
        lines.append(label.ljust(width) + "".join(_cell(out["scenarios"][n].get(key), digits).rjust(18) for n in names))
    roles = sorted({role for n in names for role in out["scenarios"][n].get("cpu_cores_by_role", {})})
    for role in roles:
        lines.append(f"cores: {role}".ljust(width) + "".join(
            _cell(out["scenarios"][n].get("cpu_cores_by_role", {}).get(role), 2).rjust(18) for n in names))
    if out.get("rounds", 1) > 1:
        lines.insert(1, f"each number: the median over {out['rounds']} rounds; lowest - highest below")
        for key, _, label in SPREAD_KEYS:
            cells = [out["spread"][n].get(key) for n in names]
            lines.append(f"  range: {label}".ljust(width) + "".join(_range_cell(c).rjust(18) for c in cells))
    missing = [n for n in names if out["scenarios"][n].get("live_counters") is None]
    if missing:
        lines.append(f"(no live-view counters in this console for {', '.join(missing)}: "
                     "benchmarks.console.live_counters)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.console", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured seconds per scenario (default 20)")
    parser.add_argument("--stops", type=int, default=10, help="STOPs to time per scenario (default 10)")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS),
                        help="sim, video (one plane) and/or biplanar (default: all three)")
    parser.add_argument("--video-fps", type=float, default=30.0, help="the videos' frame rate (default 30)")
    parser.add_argument("--video-px", type=int, default=1024, help="the videos' side (default 1024)")
    parser.add_argument("--checkpoint", default=None, help="shape model (default: static/)")
    parser.add_argument("--policy-checkpoint", default=None, help="policy (default: static/)")
    parser.add_argument("--no-browser", action="store_true", help="no headless Chromium (no browser latency)")
    parser.add_argument("--no-model-bench", action="store_true", help="skip splineformer bench and the model stages")
    parser.add_argument("--display-px", type=int, default=None, help="browser frame height (default: the console's)")
    parser.add_argument("--jpeg-quality", type=int, default=None, help="browser JPEG quality (default: the console's)")
    parser.add_argument("--grbl", action="store_true",
                        help="also time STOP on the GRBL path (fake GRBL 1.1 board on a pseudo-terminal)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="run the scenarios this many times in turn and report medians and ranges (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if not args.no_browser and not Path(CHROMIUM).exists():
        print(f"benchmarks.console: error: {CHROMIUM} not found (use --no-browser)", file=sys.stderr)
        return 2
    try:
        display = {k: v for k, v in (("display_size_px", args.display_px), ("jpeg_quality", args.jpeg_quality))
                   if v is not None}
        # --json: stdout carries the one JSON object only (the web server's banner and the like go to stderr)
        with contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext():
            out = run_suite(args.seconds, args.stops, tuple(args.scenarios), args.checkpoint, args.policy_checkpoint,
                            browser=not args.no_browser, display=display, video_fps=args.video_fps,
                            video_px=args.video_px, model_bench=not args.no_model_bench, rounds=args.rounds)
            if args.grbl:
                out.update(run_grbl_stop(args.stops))
    except (RuntimeError, FileNotFoundError, ValueError, OSError) as error:
        print(f"benchmarks.console: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
        return 0
    print(format_table(out))
    if "grbl_stop_to_control_process_ms" in out:
        print(f"GRBL: STOP -> control process, jog cancel (0x85) sent: {_fmt(out['grbl_stop_to_control_process_ms'])}")
        print(f"GRBL: STOP -> board out of Jog (decelerated, Idle): {_fmt(out['grbl_stop_to_idle_ms'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
