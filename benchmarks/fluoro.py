"""Renderer benchmark: frames/s for one view on one core, and the per-anatomy setup time.

    python -m benchmarks.fluoro [--sizes 256,512,1024] [--frames 1000] [--json]

Uses the procedural phantom (seed 0) and a wire polyline along the aorta into the BCA (2 mm spacing,
~150 points), alternating contrast on/off, with randomised frame parameters and noise as in datasets.
The measured numbers are in docs/results.md; this script only measures.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def run(sizes: tuple[int, ...], frames: int, repeats: int = 3) -> list[dict]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2
    import numpy as np

    from hardware.sim.anatomy.fixtures import wire_along
    from hardware.sim.anatomy.phantom import generate_phantom
    from hardware.sim.fluoro.renderer import FluoroRenderer

    cv2.setNumThreads(1)
    tree = generate_phantom(0)
    wire = wire_along(tree, "bca", into_branch_mm=20.0, length_mm=300.0)
    rows = []
    for size in sizes:
        t0 = time.perf_counter()
        renderer = FluoroRenderer(tree, views=("ap", "lat"), size_px=size, seed=0)
        setup_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        n = max(20, int(frames * (256 / size) ** 2))
        best = best_cpu = 0.0
        for _ in range(repeats):  # best of a few runs: the machine is shared
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(n):
                renderer.render(wire, contrast=bool(i % 2), rng=rng, views=("ap",))
            best = max(best, n / (time.perf_counter() - t0))
            best_cpu = max(best_cpu, n / max(1e-9, time.process_time() - c0))
        t0 = time.perf_counter()
        for i in range(n // 2):
            renderer.render(wire, contrast=bool(i % 2), rng=rng)
        pair_fps = (n // 2) / (time.perf_counter() - t0)
        rows.append({"size_px": size, "one_view_frames_per_s": round(best, 1),
                     "one_view_frames_per_cpu_s": round(best_cpu, 1),
                     "biplane_pairs_per_s": round(pair_fps, 1), "setup_s_two_views": round(setup_s, 2),
                     "frames_timed": n})
    return rows


def write_samples(folder: str, sizes: tuple[int, ...] = (256, 512), seed: int = 3, steps: int = 45) -> list[str]:
    """Contact sheets: rows = no contrast / contrast, columns = AP / lateral, one PNG per size, for a wire
    pushed `steps` control steps into phantom `seed` by the advance-only policy (real MuJoCo wire)."""
    from pathlib import Path

    import cv2
    import numpy as np

    from hardware.sim.dataset import PushPolicy
    from hardware.sim.env import EnvConfig, NavigationEnv
    from hardware.sim.fluoro.renderer import FluoroRenderer

    env = NavigationEnv(EnvConfig(render=False))
    obs = env.reset(seed=seed, target="bca", wire="angled")
    policy = PushPolicy(env)
    for _ in range(steps):
        obs, done, _ = env.step(policy.act(obs))
        if done:
            break
    paths = []
    for size in sizes:
        renderer = FluoroRenderer(env.tree, size_px=size, seed=seed)
        rng = np.random.default_rng(1)
        rows = []
        for contrast in (False, True):
            views = renderer.render(obs.wire_mm, contrast, rng)
            rows.append(np.hstack([views["ap"].image, views["lat"].image]))
        path = Path(folder) / f"fluoro_sample_{size}.png"
        cv2.imwrite(str(path), np.vstack(rows))
        paths.append(str(path))
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fluoro", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="256,512,1024")
    parser.add_argument("--frames", type=int, default=1000, help="frames timed at 256 px (fewer for larger)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--samples", metavar="DIR", help="only write sample contact sheets into DIR")
    args = parser.parse_args(argv)
    if args.samples:
        for path in write_samples(args.samples):
            print(path)
        return 0
    rows = run(tuple(int(s) for s in args.sizes.split(",")), args.frames)
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"{'size':>6} {'1 view fps':>11} {'per CPU-s':>10} {'AP+LAT pairs/s':>15} {'setup s':>8}")
        for r in rows:
            print(f"{r['size_px']:>6} {r['one_view_frames_per_s']:>11} {r['one_view_frames_per_cpu_s']:>10} "
                  f"{r['biplane_pairs_per_s']:>15} {r['setup_s_two_views']:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
