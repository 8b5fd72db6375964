"""A whole procedure on the console, scripted: teleop, then autonomy to the target, then the run read back.

    python -m tools.check_procedure [--teleop-mm 60] [--autonomy-s 240] [--seed S] [--target bca]
                                    [--marks simulator|operator] [--json]

What an operator does with `splineformer console` on the simulator, done through the same ConsoleApp the
browser drives (no browser, so the two CPU cores go to the simulator, the model and the policy):
0. with `--marks operator` the console gets no simulator target or route: the simulated operator's marks
   (hardware.sim.operator_marks) are set as the Marks panel would set them;
1. TELEOP: push the wire up the descending aorta (operator moves, as the jog buttons send them) until it is
   `--teleop-mm` deeper;
2. AUTONOMOUS: the shipped policy drives from there, on its own predictions, until the target is reached or
   `--autonomy-s` pass; when autonomy stops on its own or is refused it is asked again (both are counted);
3. the run's `.rrd` is read back with Rerun's reader: frames, the policy's and the operator's actions.
Exit status 0 when the target was reached and the recording holds the run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from console.ports import free_local_port


def run(*, teleop_mm: float = 60.0, autonomy_s: float = 240.0, seed: int | None = None, target: str = "bca",
        checkpoint: str | None = None, policy_checkpoint: str | None = None, runs_dir: Path | None = None,
        factories: dict | None = None, marks: str = "simulator") -> dict:
    from console.app import ConsoleApp, ConsoleConfig
    from console.modes import Mode
    from console.rrd_reader import any_values, read_columns

    keep_runs = runs_dir is not None
    runs = Path(runs_dir) if keep_runs else Path(tempfile.mkdtemp(prefix="check-procedure-"))
    extra = {} if seed is None else {"seed": seed}
    app = ConsoleApp(ConsoleConfig(http_port=free_local_port(), runs_dir=runs, checkpoint=checkpoint,
                                   policy_checkpoint=policy_checkpoint, target=target, marks=marks,
                                   control_factories=factories or {}, **extra))
    with contextlib.redirect_stdout(sys.stderr):  # the web server's banner: keep stdout for the result
        app.start()
    out: dict = {"seed": app.seed, "target": target, "marks": marks}
    try:
        if not app.wait_ready(timeout_s=300):
            raise RuntimeError("the console never processed a frame")
        if marks == "operator":
            from hardware.sim.operator_marks import operator_roadmap_for

            app.marks_set(operator_roadmap_for(app.seed, target), "marks of the simulated operator")
        start = app.latest_status
        # --- 1. teleop: straight pushes, ten a second ---------------------------------------------------
        app.modes.request_teleop()
        t0 = time.monotonic()
        while app.latest_status.advance_mm - start.advance_mm < teleop_mm and time.monotonic() - t0 < 120.0:
            app.operator_move((1.0, 0.0), "jog button")
            time.sleep(0.1)
        teleop = app.latest_status
        out["teleop_mm"] = teleop.advance_mm - start.advance_mm
        out["teleop_s"] = time.monotonic() - t0
        # --- 2. autonomy -------------------------------------------------------------------------------
        refusals: list[str] = []
        stops: list[str] = []  # autonomy ending on its own (stale frame, unsure prediction, ...), then asked again
        app.modes.add_listener(
            lambda t: stops.append(t.reason) if t.accepted and t.previous is Mode.AUTONOMOUS else None)
        t1 = time.monotonic()
        ticks0 = teleop.tick
        while time.monotonic() - t1 < autonomy_s:
            status = app.latest_status
            if status.episode_done:
                break
            if app.modes.mode is not Mode.AUTONOMOUS:
                transition = app.request_autonomy()
                if not transition.accepted or app.modes.mode is not Mode.AUTONOMOUS:
                    refusals.append(transition.reason)
                    time.sleep(0.5)
            time.sleep(0.1)
        status = app.latest_status
        out["autonomy_s"] = time.monotonic() - t1
        out["autonomy_ticks"] = status.tick - ticks0
        out["target_reached"] = bool(status.episode_done and status.episode_success)
        out["distance_to_target_mm"] = status.distance_to_target_mm
        out["autonomy_refusals"] = len(refusals)
        out["autonomy_stops"] = len(stops)
        out["autonomy_stop_reasons"] = sorted(set(refusals + stops))[:5]
        app.modes.request_idle("procedure check finished")
        frames = app.frames_processed
        run_path = app.run_path
    finally:
        with contextlib.redirect_stdout(sys.stderr):
            app.close()
    # --- 3. the recording, with Rerun's own reader -------------------------------------------------------
    columns = read_columns(run_path)
    applied = any_values(columns, "/control/applied", "source")
    images = [e for e in columns if e.strip("/").endswith("/image")]
    out["recording"] = str(run_path) if keep_runs else run_path.name
    out["frames_processed"] = frames
    out["recorded_frames"] = {e.strip("/").split("/")[0]: len(columns[e]["frame"]) for e in images}
    out["recorded_moves"] = {name: applied.count(name) for name in ("operator", "policy")}
    out["applied_moves"] = {name: app.moves_applied[name] for name in ("operator", "policy")}  # as the robot reported
    if not keep_runs:
        shutil.rmtree(runs, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.check_procedure", description=__doc__.splitlines()[0])
    parser.add_argument("--teleop-mm", type=float, default=60.0, help="how far the operator pushes first (mm)")
    parser.add_argument("--autonomy-s", type=float, default=240.0, help="how long autonomy may take (wall s)")
    parser.add_argument("--seed", type=int, default=None, help="anatomy seed (default: the console's)")
    parser.add_argument("--target", choices=("bca", "lcca"), default="bca")
    parser.add_argument("--checkpoint", default=None, help="shape model (default: static/)")
    parser.add_argument("--policy-checkpoint", default=None, help="policy (default: static/)")
    parser.add_argument("--runs-dir", type=Path, default=None, help="keep the recording here (default: thrown away)")
    parser.add_argument("--marks", choices=("simulator", "operator"), default="simulator",
                        help="the simulator's own roadmap, or a simulated operator's marks (no simulator marks)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    out = run(teleop_mm=args.teleop_mm, autonomy_s=args.autonomy_s, seed=args.seed, target=args.target,
              checkpoint=args.checkpoint, policy_checkpoint=args.policy_checkpoint, runs_dir=args.runs_dir,
              marks=args.marks)
    print(json.dumps(out, indent=None if args.json else 2))
    recorded = out["recorded_frames"] and min(out["recorded_frames"].values()) > 0
    return 0 if out["target_reached"] and recorded else 1


if __name__ == "__main__":
    sys.exit(main())
