"""How many torch threads the console's shape model should use while the simulator runs beside it.

    python -m benchmarks.model_threads [--seconds 20] [--threads 1 2] [--json]

A simulator process renders both planes without pause (the console's control process at its busiest), and
the shape model (the fast path, as the inference worker loads it) runs on both planes in one batch, the
thread counts taking turns frame by frame, so load from elsewhere hits each alike. Reports the model's
median and p95 time per frame pair, the simulator's frames/s, for each thread count.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np


def _simulate(stop, frames_done) -> None:
    """Render both planes of a stepping simulator until `stop` is set; count frames in `frames_done`."""
    import cv2

    cv2.setNumThreads(1)  # as the control process does (console/control/loop.py)
    from hardware.sim.env import NavigationEnv

    env = NavigationEnv()
    env.reset(seed=800100)
    while not stop.is_set():
        _, done, _ = env.step(np.array([1.0, 0.0]))
        frames_done.value += 1
        if done:
            env.reset(seed=800100)


def measure(seconds: float = 20.0, thread_counts: tuple[int, ...] = (1, 2), checkpoint: str | None = None) -> dict:
    import torch

    from model.shape.predictor import ShapePredictor
    from model.shape.synthetic_curves import random_polyline, render_frame

    predictor = ShapePredictor.load(checkpoint, fast=True)
    rng = np.random.default_rng(0)
    size = predictor.image_size_px
    pairs = [[render_frame(rng, random_polyline(rng, size), size) for _ in range(2)] for _ in range(8)]
    ctx = mp.get_context("spawn")
    stop, frames_done = ctx.Event(), ctx.Value("l", 0)
    sim = ctx.Process(target=_simulate, args=(stop, frames_done), daemon=True)
    sim.start()
    times: dict[int, list[float]] = {n: [] for n in thread_counts}
    try:
        while frames_done.value < 3:  # the simulator is up and rendering
            time.sleep(0.2)
        start_frames, start_s = frames_done.value, time.monotonic()
        index = 0
        while time.monotonic() - start_s < seconds:
            for threads in thread_counts:
                torch.set_num_threads(threads)
                clock = time.perf_counter()
                predictor.predict_batch(pairs[index % len(pairs)], attention=False)
                times[threads].append(time.perf_counter() - clock)
            index += 1
        sim_fps = (frames_done.value - start_frames) / (time.monotonic() - start_s)
    finally:
        stop.set()
        sim.join(timeout=10)
        if sim.is_alive():
            sim.terminate()
    out = {"cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "simulator_steps_per_s": sim_fps}
    for threads, values in times.items():
        ms = np.asarray(values[2:]) * 1e3  # the first two of each: warm-up
        out[f"model_ms_threads_{threads}"] = {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                                              "n": int(ms.size)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.model_threads", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    out = measure(args.seconds, tuple(args.threads), args.checkpoint)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"CPU cores {out['cpu_count']}, load average {out['load_average_1min']:.1f}, "
          f"simulator {out['simulator_steps_per_s']:.1f} steps/s (both planes rendered)")
    for threads in args.threads:
        stats = out[f"model_ms_threads_{threads}"]
        print(f"shape model, both planes, {threads} torch thread(s): median {stats['median']:.1f} ms, "
              f"p95 {stats['p95']:.1f} ms (n={stats['n']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
