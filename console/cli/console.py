"""`splineformer console` (the operator console) and `splineformer review` (open runs in Rerun, natively or in
the browser with --web: console/review_web.py)."""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

from common.errors import CommandError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "console",
        help="the operator console in the browser (default: simulator + simulated robot + shipped checkpoints)",
        description="Start the operator console: live fluoroscopy with the predicted guidewire spline, "
        "teleoperation and autonomy with human override, a latching STOP, and a Rerun recording of the run.",
    )
    p.add_argument("--source", default="sim",
                   help="frame source: sim (default), a video file, a folder of images (or of ap.mp4 + lat.mp4: a bi-planar video), loop:VIDEO|FOLDER (replayed in a loop), capture:N / capture:/dev/videoN, or capture:N,M (bi-planar: AP, LAT)")
    p.add_argument("--robot", choices=("sim", "grbl"), default="sim", help="robot: the simulator's wire or a GRBL robot")
    p.add_argument("--serial-port", default=None, help="serial device of the GRBL robot (with --robot grbl)")
    p.add_argument("--joystick", nargs="?", const="", default=None, metavar="NAME",
                   help="teleoperate with a game controller (optionally its name or index)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; others need --passcode)")
    p.add_argument("--http-port", type=int, default=8080, help="web port (default 8080; the next free one if taken)")
    p.add_argument("--passcode", default=None,
                   help="a browser must enter this before it can view or control (visible in `ps`: prefer "
                   "--passcode-file or the environment variable SPLINEFORMER_PASSCODE)")
    p.add_argument("--passcode-file", default=None, metavar="PATH",
                   help="read the passcode from the first line of PATH (instead of --passcode)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="also accept browser pages from ORIGIN (scheme://host:port, e.g. a reverse proxy); "
                   "repeatable. Without it only the console's own address is accepted")
    p.add_argument("--certfile", default=None, help="serve https/wss with this PEM certificate (with --keyfile)")
    p.add_argument("--keyfile", default=None, help="the PEM private key of --certfile")
    p.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where recordings go (default runs/)")
    p.add_argument("--checkpoint", default=None, help="shape model checkpoint (default: the one in static/)")
    p.add_argument("--policy-checkpoint", default=None, help="navigation policy checkpoint (default: the one in static/)")
    p.add_argument("--target", choices=("bca", "lcca"), default="bca", help="initial target (default bca)")
    p.add_argument("--seed", type=int, default=500000,
                   help="simulator anatomy seed of the first episode (default 500000: never used in training)")
    p.add_argument("--wire", choices=("angled", "straight"), default="angled", help="simulator wire")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="control ticks per second (default: the simulator's real time, 10; 20 for GRBL)")
    p.add_argument("--no-record", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--marks", choices=("operator", "simulator"), default=None,
                   help="whose target site and roadmap the policy follows: operator (clicked in the browser or "
                   "--roadmap; the simulator is then the world only) or simulator (its own roadmap, loaded as if "
                   "drawn); default simulator on --source sim without --roadmap, else operator")
    p.add_argument("--roadmap", default=None, metavar="FILE",
                   help="load the marks from this JSON file at start (per view target_px and route_px in frame "
                   "pixels, with the frame size); the Marks panel saves there")
    p.set_defaults(handler=run_console)

    r = subparsers.add_parser(
        "review",
        help="open recorded console runs in the Rerun viewer (--web: in the browser; or export as demonstrations)",
        description="Open RUN.rrd in the Rerun viewer; with --web serve it to a browser instead (Rerun's web "
        "viewer from the rerun-sdk wheel, for a machine without a display); or with --export-demos write it "
        "as a demonstration episode (docs/design.md) for `splineformer train-policy`.",
    )
    r.add_argument("run", type=Path, nargs="+", metavar="RUN", help="recordings, e.g. runs/20260101-120000.rrd")
    r.add_argument("--web", action="store_true",
                   help="serve the recordings in Rerun's web viewer and print its address (Ctrl-C to quit)")
    r.add_argument("--host", default="127.0.0.1",
                   help="with --web: address to listen on (default 127.0.0.1; others need --passcode)")
    r.add_argument("--port", type=int, default=9090, help="with --web: web port (default 9090; the next free one if taken)")
    r.add_argument("--passcode", default=None, help="with --web: a browser must enter this before it sees a recording")
    r.add_argument("--export-demos", type=Path, default=None, metavar="DIR",
                   help="write DIR/demonstrations/episode_N.json and DIR/images/... instead of opening the viewer")
    r.add_argument("--target", choices=("bca", "lcca"), default=None, help="target to write (default: the recorded one)")
    r.set_defaults(handler=run_review)


def run_console(args: argparse.Namespace) -> int:
    from console.app import ConsoleApp, ConsoleConfig
    from console.passcode_source import resolve_passcode

    try:
        passcode, _source, warning = resolve_passcode(args.passcode, args.passcode_file, os.environ)
        if warning:
            print(warning, file=sys.stderr, flush=True)
        config = ConsoleConfig(
            source=args.source, robot=args.robot, serial_port=args.serial_port, joystick=args.joystick,
            host=args.host, http_port=args.http_port, passcode=passcode, runs_dir=args.runs_dir,
            allow_origins=tuple(args.allow_origin), certfile=args.certfile, keyfile=args.keyfile,
            checkpoint=args.checkpoint, policy_checkpoint=args.policy_checkpoint, record=not args.no_record,
            control_rate_hz=args.rate_hz, seed=args.seed, target=args.target, wire=args.wire,
            marks=args.marks, roadmap=args.roadmap,
        )
    except ValueError as error:
        raise CommandError(str(error)) from None
    for label, path in (("--checkpoint", args.checkpoint), ("--policy-checkpoint", args.policy_checkpoint)):
        if path is not None and not Path(path).exists() and not Path(path).with_suffix(".json").exists():
            raise FileNotFoundError(f"{label} {path}: file not found")
    app = ConsoleApp(config)
    previous = _on_signals(app)  # SIGTERM / SIGINT: stop the robot, join the workers, close the recording
    try:
        return _serve(app, config)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _on_signals(app) -> dict:
    """SIGTERM and SIGINT ask the console to shut down cleanly (the handler only stores the reason)."""
    def handler(received: int, _frame) -> None:
        app.request_shutdown(f"{signal.Signals(received).name} received")

    return {signum: signal.signal(signum, handler) for signum in (signal.SIGTERM, signal.SIGINT)}


def _serve(app, config) -> int:
    port = app.start()
    host = "127.0.0.1" if config.host in ("0.0.0.0", "::") else config.host
    scheme = "https" if config.certfile else "http"
    print(f"SplineFormer console: {scheme}://{host}:{port}  (Ctrl-C to quit)", flush=True)
    if app.run_path:
        print(f"recording this run to {app.run_path}", flush=True)
    if app.review_web is not None:
        print(f"Rerun web viewer: {app.review_web.base_url()}/  (this run, live; earlier ones under Past runs)",
              flush=True)
    try:
        ready = app.wait_ready(timeout_s=180.0)
        if app.shutdown_reason is None:
            print("console ready: frames are flowing" if ready else "console up, still waiting for the first frame",
                  flush=True)
        app.serve_forever()
    except RuntimeError as error:
        app.close()
        raise CommandError(str(error)) from None
    except KeyboardInterrupt:
        app.close()
    if app.shutdown_reason:
        print(f"console stopped ({app.shutdown_reason}): robot stopped, workers ended, recording closed", flush=True)
    if app.run_path:
        print(f"run saved: splineformer review {app.run_path}", flush=True)
    return 0


def rerun_executable() -> str:
    """The `rerun` viewer from the rerun-sdk wheel (next to this Python), else the one on PATH."""
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    found = shutil.which("rerun")
    if not found:
        raise CommandError("the Rerun viewer (`rerun`, from the rerun-sdk package) is not installed")
    return found


def viewer_command(paths: list[Path]) -> list[str]:
    """The command `splineformer review` runs: the Rerun viewer on these recordings, every segment of each run
    (console/run_segments.py; the viewer merges them: one recording id)."""
    from console.run_segments import is_part, run_segments

    files = [segment for path in paths for segment in ([path] if is_part(path) else run_segments(path) or [path])]
    return [rerun_executable(), *(str(path) for path in files)]


def has_display() -> bool:
    """Whether a native window can open here (on Linux: an X11 or Wayland display is set)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def run_review(args: argparse.Namespace) -> int:
    paths: list[Path] = list(args.run)
    from console.rrd_reader import check_recording

    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: recording not found (recordings are in runs/ by default)")
        if path.suffix != ".rrd":
            raise ValueError(f"{path}: not a Rerun recording (.rrd)")
        check_recording(path)  # a file that is no recording is refused here, in one line
    if args.export_demos is not None:
        if len(paths) != 1:
            raise CommandError("--export-demos takes one recording")
        from console.demo_export import export_demonstrations

        written = export_demonstrations(paths[0], args.export_demos, target=args.target)
        print(f"wrote {written}")
        return 0
    if args.web:
        return serve_review_web(paths, host=args.host, port=args.port, passcode=args.passcode)
    if not has_display():
        runs = " ".join(shlex.quote(str(path)) for path in paths)
        raise CommandError("no display for the Rerun viewer (DISPLAY and WAYLAND_DISPLAY are not set): "
                           f"review it in a browser with `splineformer review {runs} --web`")
    command = viewer_command(paths)
    print(" ".join(command), flush=True)
    try:
        return subprocess.call(command)
    except OSError as error:
        raise CommandError(f"cannot start the Rerun viewer: {error}") from None


def serve_review_web(paths: list[Path], *, host: str, port: int, passcode: str | None) -> int:
    """`review --web`: the recordings in Rerun's web viewer until Ctrl-C or SIGTERM (console/review_web.py)."""
    from console.config import listen_rule_error
    from console.review_web import RecordingFiles, ReviewWebServer

    why = listen_rule_error(host, passcode)
    if why:
        raise CommandError(why)
    if not 0 <= port <= 65535:
        raise CommandError(f"--port must be within 0..65535, got {port}")
    server = ReviewWebServer(RecordingFiles(paths), host=host, port=port, passcode=passcode, port_search=20)
    stop = threading.Event()
    received: list[str] = []

    def on_signal(signum: int, _frame) -> None:
        received.append(signal.Signals(signum).name)
        stop.set()

    previous = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            server.start()
        except OSError as error:
            raise CommandError(str(error)) from None
        what = paths[0].name if len(paths) == 1 else f"{len(paths)} recordings"
        print(f"Rerun web viewer: {server.base_url()}/  ({what}; Ctrl-C to quit)", flush=True)
        if passcode is not None:
            print("a browser must enter the passcode first", flush=True)
        while not stop.wait(0.5):
            if not server.child.alive():
                raise CommandError("the Rerun web viewer stopped unexpectedly")
    finally:
        server.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    print(f"review stopped ({received[0] if received else 'done'}): web viewer ended", flush=True)
    return 0
