"""`splineformer evaluate` (shape metrics on simulated CVAT sets or on real X-ray frames with wire masks, optionally
against the U-Net baseline) and `splineformer bench`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="shape metrics on a dataset (tip, curve and Hausdorff distance; optional U-Net baseline) or on "
        "real X-ray frames with wire masks (--real)",
        description="--data: predict every annotated frame of DIR and compare with the ground-truth polyline: tip "
        "error (px and mm), symmetric mean curve distance and Hausdorff distance (px), share of frames with the tip "
        "within 2 mm, fragments per frame. mm = px * field of view / frame side. "
        "--real DIR: real frames in the layout of shared/data/real/ (DIR/wire/NAME_image.png + NAME_mask.png, "
        "DIR/nowire/*.png). The ground truth is the mask's skeleton, its ends the ends of the longest path through "
        "it with gaps up to 2% of the frame width bridged, the tip the end farther from the image border. Lengths "
        "are in px of a 1024-wide frame: tip error (median, mean, p95, share within 20 px), mean distance of the "
        "curve to the wire and of the wire to the curve, share of the wire within 10 px of the curve, share of wire "
        "frames called valid and of no-wire frames called invalid (model/shape/real_eval.py). Invalid predictions "
        "count in the geometric numbers too.",
    )
    parser.add_argument("--checkpoint", type=Path, help="SplineFormer checkpoint (default: the shipped one)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", nargs="+", metavar="DIR", help="simulated dataset folder(s) (CVAT annotations)")
    source.add_argument("--real", type=Path, metavar="DIR", help="real frames: DIR/wire/ (image + mask pairs) "
                        "and DIR/nowire/")
    parser.add_argument("--baseline", choices=["unet"], help="also evaluate the U-Net baseline on the same frames "
                        "(with --real, the U-Net counts as valid where it found a wire at least 2%% of the frame "
                        "width long: it has no notion of validity of its own)")
    parser.add_argument("--baseline-checkpoint", type=Path, help="U-Net checkpoint (default: the shipped one)")
    parser.add_argument("--field-of-view-mm", type=float, default=None,
                        help="field of view in the patient for the mm numbers (default 150, the simulator's "
                        "220 mm detector field at 1.47x magnification)")
    parser.add_argument("--limit", type=int, default=None, help="evaluate at most this many frames (--data only)")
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


def _load_unet(path: Path | None):
    """The U-Net baseline checkpoint (default: the shipped one) -> (path, network); another kind is refused."""
    from model.checkpoint import load_checkpoint
    from model.defaults import UNET_CHECKPOINT

    path = _default(path, UNET_CHECKPOINT)
    unet, doc = load_checkpoint(path)
    if doc["model"] != "unet":
        raise ValueError(f"{path} holds a {doc['model']!r} model, not a U-Net")
    return path, unet


def run_evaluate(args: argparse.Namespace) -> int:
    if args.real is not None:
        return run_evaluate_real(args)
    import torch

    from model.checkpoint import load_checkpoint
    from model.defaults import SHAPE_CHECKPOINT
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
        baseline_path, unet = _load_unet(args.baseline_checkpoint)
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


def run_evaluate_real(args: argparse.Namespace) -> int:
    """`evaluate --real DIR`: the shape model (and the U-Net) on real frames with wire masks."""
    import sys

    from common.errors import CommandError

    for flag, value in (("--limit", args.limit), ("--field-of-view-mm", args.field_of_view_mm)):
        if value is not None:
            raise CommandError(f"{flag} applies to --data only, not to --real")
    from model.shape.real_eval import evaluate_real, load_real_set, shape_predict, unet_predict

    def warn(message: str) -> None:
        print(f"splineformer evaluate: {message}", file=sys.stderr)

    real = load_real_set(args.real, warn=warn)  # a missing or wrong folder fails before any model loads

    import torch

    from model.defaults import SHAPE_CHECKPOINT
    from model.shape.predictor import DEFAULT_REFINE, ShapePredictor

    torch.set_num_threads(2)
    checkpoint = _default(args.checkpoint, SHAPE_CHECKPOINT)
    predictor = ShapePredictor.load(checkpoint, refine=None if args.no_refine else DEFAULT_REFINE)
    result = {"data": str(args.real), "checkpoint": str(checkpoint), "refined": not args.no_refine,
              "real": evaluate_real(real, shape_predict(predictor), warn=warn)}
    if real.skipped:
        result["skipped_frames"] = real.skipped
    if args.baseline:
        baseline_path, unet = _load_unet(args.baseline_checkpoint)
        result["baseline"] = {"model": "unet", "checkpoint": str(baseline_path),
                              "real": evaluate_real(real, unet_predict(unet), warn=warn)}
    if args.json:
        print(json.dumps(result))
    else:
        _print_real_table(result)
    return 0


def _fmt(value, pattern: str, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}{pattern}}"


def _print_real_table(result: dict) -> None:
    rows = [("SplineFormer", result["real"])]
    if "baseline" in result:
        rows.append(("U-Net", result["baseline"]["real"]))
    first = result["real"]
    print(f"real frames in {result['data']}: {first['frames']} with a wire, {first['nowire_frames']} without; "
          f"lengths in px of a 1024-wide frame; SplineFormer "
          f"{'refined onto the wire' if result.get('refined') else 'network output, not refined'}")
    print(f"{'method':<13}{'tip med':>8}{'tip mean':>9}{'tip p95':>8}{'tip<=20':>8}{'curve>wire':>11}"
          f"{'wire>curve':>11}{'covered':>8}{'valid(wire)':>12}{'invalid(none)':>14}")
    for name, r in rows:
        tip = r["tip_px1024"] or {}
        print(f"{name:<13}{_fmt(tip.get('median'), '.1f', 8)}{_fmt(tip.get('mean'), '.1f', 9)}"
              f"{_fmt(tip.get('p95'), '.1f', 8)}{_fmt(_pct(r['tip_within_20px1024']), '.0f', 7)}%"
              f"{_fmt((r['curve_to_wire_px1024'] or {}).get('median'), '.1f', 11)}"
              f"{_fmt((r['wire_to_curve_px1024'] or {}).get('median'), '.1f', 11)}"
              f"{_fmt(_pct((r['wire_covered'] or {}).get('median')), '.0f', 7)}%"
              f"{_fmt(_pct(r['valid_on_wire']), '.0f', 11)}%{_fmt(_pct(r['nowire_flagged_invalid']), '.0f', 13)}%")
    print()
    print("per frame (tip px of 1024 / share of the wire covered / verdict):")
    names = [f["name"] for f in first["per_frame"]]
    by_method = [{f["name"]: f for f in r["per_frame"]} for _, r in rows]
    print(f"  {'frame':<28}" + "".join(f"{name:<40}" for name, _ in rows))
    for frame in names:
        cells = []
        for table in by_method:
            f = table.get(frame)
            if f is None:
                cells.append(f"{'(left out)':<40}")
                continue
            verdict = "valid" if f["valid"] else f"invalid: {f['reason']}"
            geometry = f"{f['tip']:7.1f} {100 * f['covered']:4.0f}%  " if f["tip"] is not None else f"{'no wire':<15}"
            cells.append(f"{(geometry + verdict)[:39]:<40}")
        print(f"  {frame:<28}" + "".join(cells))


def _pct(value):
    return None if value is None else 100.0 * value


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
