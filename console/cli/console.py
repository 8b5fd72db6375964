"""`splineformer console` (the operator console) and `splineformer review` (open a run in Rerun)."""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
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
                   help="frame source: sim (default), a video file, a folder of images, capture:N / capture:/dev/videoN, or capture:N,M (bi-planar: AP, LAT)")
    p.add_argument("--robot", choices=("sim", "grbl"), default="sim", help="robot: the simulator's wire or a GRBL robot")
    p.add_argument("--serial-port", default=None, help="serial device of the GRBL robot (with --robot grbl)")
    p.add_argument("--joystick", nargs="?", const="", default=None, metavar="NAME",
                   help="teleoperate with a game controller (optionally its name or index)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; others need --passcode)")
    p.add_argument("--http-port", type=int, default=8080, help="web port (default 8080; the next free one if taken)")
    p.add_argument("--passcode", default=None, help="a browser must enter this before it can view or control")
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
    p.set_defaults(handler=run_console)

    r = subparsers.add_parser(
        "review",
        help="open a recorded console run in the Rerun viewer (or export it as demonstrations)",
        description="Open RUN.rrd in the Rerun viewer, or with --export-demos write it as a demonstration "
        "episode (docs/design.md) for `splineformer train-policy`.",
    )
    r.add_argument("run", type=Path, help="a recording, e.g. runs/20260101-120000.rrd")
    r.add_argument("--export-demos", type=Path, default=None, metavar="DIR",
                   help="write DIR/demonstrations/episode_N.json and DIR/images/... instead of opening the viewer")
    r.add_argument("--target", choices=("bca", "lcca"), default=None, help="target to write (default: the recorded one)")
    r.set_defaults(handler=run_review)


def run_console(args: argparse.Namespace) -> int:
    from console.app import ConsoleApp, ConsoleConfig

    try:
        config = ConsoleConfig(
            source=args.source, robot=args.robot, serial_port=args.serial_port, joystick=args.joystick,
            host=args.host, http_port=args.http_port, passcode=args.passcode, runs_dir=args.runs_dir,
            checkpoint=args.checkpoint, policy_checkpoint=args.policy_checkpoint, record=not args.no_record,
            control_rate_hz=args.rate_hz, seed=args.seed, target=args.target, wire=args.wire,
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
    print(f"SplineFormer console: http://{host}:{port}  (Ctrl-C to quit)", flush=True)
    if app.run_path:
        print(f"recording this run to {app.run_path}", flush=True)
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


def viewer_command(path: Path) -> list[str]:
    """The command `splineformer review` runs: the Rerun viewer on this recording."""
    return [rerun_executable(), str(path)]


def run_review(args: argparse.Namespace) -> int:
    path: Path = args.run
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found (recordings are in runs/ by default)")
    if path.suffix != ".rrd":
        raise ValueError(f"{path}: not a Rerun recording (.rrd)")
    from console.rrd_reader import check_recording

    check_recording(path)  # a file that is no recording is refused here, in one line
    if args.export_demos is not None:
        from console.demo_export import export_demonstrations

        written = export_demonstrations(path, args.export_demos, target=args.target)
        print(f"wrote {written}")
        return 0
    command = viewer_command(path)
    print(" ".join(command), flush=True)
    try:
        return subprocess.call(command)
    except OSError as error:
        raise CommandError(f"cannot start the Rerun viewer: {error}") from None
