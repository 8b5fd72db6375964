"""`splineformer evaluate` (shape metrics, optionally against the U-Net baseline) and `splineformer bench`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="shape metrics on a dataset (tip, curve and Hausdorff distance; optional U-Net baseline)",
        description="Predict every annotated frame of DIR and compare with the ground-truth polyline: tip error "
        "(px and mm), symmetric mean curve distance and Hausdorff distance (px), share of frames with the tip "
        "within 2 mm, fragments per frame. mm = px * field of view / frame side.",
    )
    parser.add_argument("--checkpoint", type=Path, help="SplineFormer checkpoint (default: the shipped one)")
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s)")
    parser.add_argument("--baseline", choices=["unet"], help="also evaluate the U-Net baseline on the same frames")
    parser.add_argument("--baseline-checkpoint", type=Path, help="U-Net checkpoint (default: the shipped one)")
    parser.add_argument("--field-of-view-mm", type=float, default=None,
                        help="field of view in the patient for the mm numbers (default 150, the simulator's "
                        "220 mm detector field at 1.47x magnification)")
    parser.add_argument("--limit", type=int, default=None, help="evaluate at most this many frames")
    parser.add_argument("--no-refine", action="store_true",
                        help="score the network's spline as it is, without snapping it onto the wire "
                        "(model/shape/refine.py; the console and the policy use the refined one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(handler=run_evaluate)

    bench = subparsers.add_parser(
        "bench",
        help="single-frame CPU latency and frames/s of the shape model; cached vs uncached decoding",
        description="Times encoder + tip predictor + full greedy decoding for one frame at a time on the CPU, "
        "and the decoding alone with and without the key/value cache, in one run.",
    )
    bench.add_argument("--checkpoint", type=Path, help="SplineFormer checkpoint (default: the shipped one)")
    bench.add_argument("--data", type=Path, help="dataset folder to take frames from (default: synthetic frames)")
    bench.add_argument("--frames", type=int, default=50, help="timed frames per measurement (default 50)")
    bench.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(handler=run_bench)


def _default(path: Path | None, shipped: Path) -> Path:
    return shipped if path is None else path


def run_evaluate(args: argparse.Namespace) -> int:
    import torch

    from model.checkpoint import load_checkpoint
    from model.defaults import SHAPE_CHECKPOINT, UNET_CHECKPOINT
    from model.shape.evaluate import evaluate_model
    from model.shape.frame_cache import load_frame_cache
    from model.shape.metrics import SIM_FIELD_OF_VIEW_MM

    torch.set_num_threads(2)
    fov = args.field_of_view_mm or SIM_FIELD_OF_VIEW_MM
    checkpoint = _default(args.checkpoint, SHAPE_CHECKPOINT)
    model, document = load_checkpoint(checkpoint)
    if document["model"] != "splineformer":
        raise ValueError(f"{checkpoint} holds a {document['model']!r} model; pass it with --baseline-checkpoint")
    for folder in args.data:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"dataset folder {folder} not found")
    cache = load_frame_cache(args.data, model.config.image_size_px, model.config.max_tokens)
    if args.limit:
        cache = cache.subset(list(range(min(args.limit, len(cache)))))
    from model.shape.refine import RefineConfig

    refine = None if args.no_refine else RefineConfig()
    result = {"checkpoint": str(checkpoint), "refined": refine is not None,
              **evaluate_model(model, cache, field_of_view_mm=fov, refine=refine)}
    if cache.skipped:
        result["skipped_frames"] = cache.skipped
    if args.baseline:
        baseline_path = _default(args.baseline_checkpoint, UNET_CHECKPOINT)
        unet, doc = load_checkpoint(baseline_path)
        if doc["model"] != "unet":
            raise ValueError(f"{baseline_path} holds a {doc['model']!r} model, not a U-Net")
        if unet.config.image_size_px != cache.image_size_px:
            from model.shape.frame_cache import load_frame_cache as load

            base_cache = load(args.data, unet.config.image_size_px, model.config.max_tokens)
            if args.limit:
                base_cache = base_cache.subset(list(range(min(args.limit, len(base_cache)))))
        else:
            base_cache = cache
        result["baseline"] = {"model": "unet", "checkpoint": str(baseline_path),
                              **evaluate_model(unet, base_cache, field_of_view_mm=fov)}
    if args.json:
        print(json.dumps(result))
    else:
        _print_table(result)
    return 0


def _print_table(result: dict) -> None:
    rows = [("SplineFormer", result)]
    if "baseline" in result:
        rows.append(("U-Net", result["baseline"]))
    print(f"frames: {result['frames']}  (mm per px: {result['mm_per_px']:.3f}; SplineFormer "
          f"{'refined onto the wire' if result.get('refined') else 'network output, not refined'})")
    header = f"{'method':<13}{'tip med px':>11}{'tip mean':>9}{'tip p95':>9}{'tip med mm':>11}{'<2mm':>7}" \
             f"{'curve med':>10}{'hausd med':>10}{'frag mean':>10}{'frag max':>9}"
    print(header)
    for name, r in rows:
        print(
            f"{name:<13}{r['tip_error_px']['median']:>11.2f}{r['tip_error_px']['mean']:>9.2f}{r['tip_error_px']['p95']:>9.2f}"
            f"{r['tip_error_mm']['median']:>11.2f}{100 * r['tip_under_2mm']:>6.1f}%{r['curve_distance_px']['median']:>10.2f}"
            f"{r['hausdorff_px']['median']:>10.2f}{r['fragments']['mean']:>10.2f}{r['fragments']['max']:>9d}"
        )


def run_bench(args: argparse.Namespace) -> int:
    from model.defaults import SHAPE_CHECKPOINT
    from model.shape.bench import run_benchmark

    result = run_benchmark(_default(args.checkpoint, SHAPE_CHECKPOINT), data=args.data, frames=args.frames,
                           threads=args.threads)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"checkpoint: {result['checkpoint']}  ({result['threads']} threads, {result['frames']} frames, "
              f"{result['tokens_mean']:.1f} tokens per frame on average)")
        print(f"single frame, encoder + tip + full decoding: median {result['latency_ms']['median']:.1f} ms, "
              f"p95 {result['latency_ms']['p95']:.1f} ms, {result['fps']:.1f} frames/s")
        print(f"decoding only: cached {result['decode_cached_ms']['median']:.2f} ms, uncached "
              f"{result['decode_uncached_ms']['median']:.2f} ms -> cache speedup {result['cache_speedup']:.2f}x")
        print(f"decoding all {result['max_tokens']} tokens (EOS ignored): cached "
              f"{result['decode_cached_max_tokens_ms']['median']:.2f} ms, uncached "
              f"{result['decode_uncached_max_tokens_ms']['median']:.2f} ms -> {result['cache_speedup_max_tokens']:.2f}x")
        print(f"predictor API (preprocess + maps): median {result['predictor_ms']['median']:.1f} ms")
        print(f"1-minute load average during the run: {result['load_average_1min']:.1f} (other processes share the CPU)")
    return 0
