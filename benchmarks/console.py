"""End-to-end benchmark of the operator console (simulator + shape model + policy on the CPU).

    python -m benchmarks.console [--seconds 20] [--stops 10] [--checkpoint CKPT] [--policy-checkpoint P]
                                    [--no-browser] [--json]

Measures, with the real simulator, the shipped (or given) shape model and policy, and a real headless
Chromium watching:
- frames/s end to end: frames that went simulator -> shape model (both planes) -> policy -> GUI, while
  the policy drives (AUTONOMOUS); the gap between processed frames, against the stale-frame limit that
  stops autonomy, and how often it did;
- frame-to-browser latency: frame acquisition -> the browser showing it (the frame counter shown next to
  the image, read in the page on every animation frame; same machine clock), and the server-side part
  (acquisition -> image handed to the web server);
- STOP-to-robot latency: STOP pressed -> the control process has latched it and stopped the robot's
  queued motion (`seen`), and -> the simulator's in-flight physics step has ended (`motion ended`).
Keep the machine otherwise idle: the numbers are CPU-bound.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from console.ports import free_local_port
from console.timings import PATH_PARTS  # the parts of frame -> web server (FrameTimings.frame_path_ms)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
WATCH_JS = """
() => {
  window.__sf = [];
  let last = null;
  const tick = () => {
    const el = [...document.querySelectorAll('p, div, span')].find(e => /^frame \\d+ ·/.test(e.textContent || ''));
    if (el) {
      const m = /^frame (\\d+)/.exec(el.textContent);
      if (m && m[1] !== last) { last = m[1]; window.__sf.push([Date.now(), Number(m[1])]); }
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
"""


def _stats(values) -> dict:
    a = np.asarray(list(values), float)
    if a.size == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max()), "n": int(a.size)}


def run(seconds: float = 20.0, stops: int = 10, checkpoint: str | None = None, policy_checkpoint: str | None = None,
        browser: bool = True, factories: dict | None = None, display: dict | None = None) -> dict:
    from console.app import ConsoleApp, ConsoleConfig
    from console.autonomy import STALE_FRAME_STOP
    from console.modes import Mode

    runs = Path(tempfile.mkdtemp(prefix="bench-console-"))
    app = ConsoleApp(ConsoleConfig(http_port=free_local_port(), runs_dir=runs, checkpoint=checkpoint,
                                   policy_checkpoint=policy_checkpoint, control_factories=factories or {},
                                   **(display or {})))
    app.start()
    playwright = context = None
    profile = tempfile.mkdtemp(prefix="bench-chromium-")
    out: dict = {"cpu_count": os.cpu_count(), "load_average_1min_start": os.getloadavg()[0]}
    try:
        if not app.wait_ready(timeout_s=300):
            raise RuntimeError("the console never processed a frame")
        if not app.policy_available:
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
            page.evaluate(WATCH_JS)
            time.sleep(2.0)
        # --- frames/s while the policy drives ------------------------------------------------------------
        app.modes.request_teleop()
        faults = 0
        episodes: list[bool] = []  # episodes that ended while the policy drove (True: target reached)
        t0, f0, wall_t0_ms = time.monotonic(), app.frames_processed, time.time() * 1e3
        steps0 = app.latest_status.tick if app.latest_status else 0
        timings = app.timings
        timings.clear_frame_stats()
        stale_stops: list[str] = []
        app.modes.add_listener(lambda t: stale_stops.append(t.reason) if t.accepted and t.previous is Mode.AUTONOMOUS
                               and t.reason.startswith(STALE_FRAME_STOP) else None)
        moved_mm = app.latest_status.advance_mm
        while time.monotonic() - t0 < seconds:
            if app.modes.mode is not Mode.AUTONOMOUS:
                if app.latest_status and app.latest_status.episode_done:
                    episodes.append(app.latest_status.episode_success)
                    app.new_episode()
                    time.sleep(2.0)
                transition = app.request_autonomy()
                faults += 0 if transition.accepted else 1
            time.sleep(0.2)
        elapsed = time.monotonic() - t0
        frames = app.frames_processed - f0
        out["seconds"] = elapsed
        out["frames"] = frames
        out["fps_end_to_end"] = frames / elapsed
        out["autonomy_restarts"] = faults
        out["episodes_ended"] = len(episodes)  # each costs a reset (a new anatomy) and 2 s without driving
        out["episodes_target_reached"] = sum(episodes)
        out["control_rate_hz"] = app.latest_status.rate_hz if app.latest_status else None
        out["control_ticks"] = (app.latest_status.tick if app.latest_status else 0) - steps0
        out["policy_moved_mm"] = (app.latest_status.advance_mm - moved_mm) if app.latest_status else None
        out["model_latency_ms"] = _stats(timings.model_latency_ms)
        out["frame_gap_ms"] = _stats(timings.result_gap_ms)  # between processed frames: autonomy stops above the limit
        out["stale_frame_limit_ms"] = app.config.stale_frame_s * 1e3
        out["stale_frame_stops"] = len(stale_stops)
        out["frame_to_server_ms"] = _stats(timings.display_latency_ms)
        path = np.asarray(list(timings.frame_path_ms), float).reshape(-1, 5)  # (frames, 5) ms
        for i, name in enumerate(PATH_PARTS):
            out[f"path_{name}_ms"] = _stats(path[:, i])
        if page is not None:
            # Only frames the browser showed while the policy drove (not those of the page's first seconds).
            seen = [(t_ms, fid) for t_ms, fid in page.evaluate("() => window.__sf") if t_ms >= wall_t0_ms]
            latencies = [t_ms - timings.frame_wall_s[fid] * 1e3 for t_ms, fid in seen if fid in timings.frame_wall_s]
            out["frame_to_browser_ms"] = _stats(latencies)
            out["path_server_to_browser_ms"] = _stats(t_ms - timings.frame_shown_wall_s[fid] * 1e3 for t_ms, fid in seen
                                                      if fid in timings.frame_shown_wall_s)
            out["browser_frames_per_s"] = len(seen) / elapsed
        # --- STOP -> robot ---------------------------------------------------------------------------------
        seen_ms, ended_ms = [], []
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
        out["stop_to_control_process_ms"] = _stats(seen_ms)
        out["stop_to_motion_ended_ms"] = _stats(ended_ms)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.console", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="how long the policy drives (default 20)")
    parser.add_argument("--stops", type=int, default=10, help="how many STOPs to time (default 10)")
    parser.add_argument("--checkpoint", default=None, help="shape model (default: static/)")
    parser.add_argument("--policy-checkpoint", default=None, help="policy (default: static/)")
    parser.add_argument("--no-browser", action="store_true", help="no headless Chromium (no browser latency)")
    parser.add_argument("--display-px", type=int, default=None, help="browser frame height (default: the console's)")
    parser.add_argument("--jpeg-quality", type=int, default=None, help="browser JPEG quality (default: the console's)")
    parser.add_argument("--grbl", action="store_true",
                        help="also time STOP on the GRBL path (fake GRBL 1.1 board on a pseudo-terminal)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if not args.no_browser and not Path(CHROMIUM).exists():
        print(f"benchmarks.console: error: {CHROMIUM} not found (use --no-browser)", file=sys.stderr)
        return 2
    try:
        display = {k: v for k, v in (("display_size_px", args.display_px), ("jpeg_quality", args.jpeg_quality))
                   if v is not None}
        out = run(args.seconds, args.stops, args.checkpoint, args.policy_checkpoint, browser=not args.no_browser,
                  display=display)
        if args.grbl:
            out.update(run_grbl_stop(args.stops))
    except (RuntimeError, FileNotFoundError, ValueError, OSError) as error:
        print(f"benchmarks.console: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"CPU cores: {out['cpu_count']}, load average {out['load_average_1min_start']:.1f} -> "
          f"{out['load_average_1min_end']:.1f}")
    print(f"frames/s end to end (sim + model on both planes + policy + GUI): {out['fps_end_to_end']:.1f} "
          f"({out['frames']} frames in {out['seconds']:.1f} s, control loop {out['control_rate_hz'] or 0:.1f} Hz, "
          f"{out['episodes_ended']} episode(s) ended, {out['episodes_target_reached']} at the target)")
    print(f"shape model latency (both planes): {_fmt(out['model_latency_ms'])}")
    print(f"frame -> web server: {_fmt(out['frame_to_server_ms'])}")
    if "frame_to_browser_ms" in out:
        print(f"frame -> browser: {_fmt(out['frame_to_browser_ms'])}")
    print("  where the time goes (medians): " + ", ".join(
        f"{name.replace('_', ' ')} {out[f'path_{name}_ms']['median'] or 0:.1f} ms"
        for name in (*PATH_PARTS, "server_to_browser") if f"path_{name}_ms" in out))
    print(f"STOP -> control process latched, robot queue dropped: {_fmt(out['stop_to_control_process_ms'])}")
    print(f"STOP -> simulator motion ended (in-flight step done): {_fmt(out['stop_to_motion_ended_ms'])}")
    if "grbl_stop_to_control_process_ms" in out:
        print(f"GRBL: STOP -> control process, jog cancel (0x85) sent: {_fmt(out['grbl_stop_to_control_process_ms'])}")
        print(f"GRBL: STOP -> board out of Jog (decelerated, Idle): {_fmt(out['grbl_stop_to_idle_ms'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
