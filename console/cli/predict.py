"""`splineformer predict FRAME...`: the shape model on image files (one line per frame, optional overlays)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "predict",
        help="the shape model on image files: guidewire spline, tip and validity per frame (optional overlays)",
        description="Predict the guidewire in each image file (PNG, JPEG, TIFF; 8 or 16 bit; gray or colour; any "
        "size) with the shape model. One line per frame: with --json a JSON object {file, width, height, valid, "
        "reason, eos_confidence, tip_px, curve_px (tip first), control_points_px}, all in the input's pixels. A file "
        "that cannot be read is reported on stderr and the others still run; the exit status is then 2.",
    )
    parser.add_argument("frames", nargs="+", type=Path, metavar="FRAME", help="image file(s)")
    parser.add_argument("--json", action="store_true", help="one JSON object per frame and line on stdout")
    parser.add_argument("--overlay", type=Path, metavar="DIR",
                        help="write DIR/<stem>_overlay.png: the frame with the curve (green; grey when invalid), "
                        "control points (yellow) and tip (red) drawn, at the input's size")
    parser.add_argument("--checkpoint", type=Path, help="shape checkpoint (default: the shipped one)")
    parser.add_argument("--no-refine", action="store_true",
                        help="the network's spline as it is, not snapped onto the wire (model/shape/refine.py)")
    parser.set_defaults(handler=run_predict)


def _points(array) -> list:
    """(N, 2) or (2,) floats -> nested lists rounded to 0.001 px; non-finite values become null."""
    if getattr(array, "ndim", 1) == 1:
        return [None if not math.isfinite(v) else round(float(v), 3) for v in array]
    return [_points(row) for row in array]


def prediction_record(name: str, width: int, height: int, prediction) -> dict:
    """The JSON object of one frame (the `--json` line)."""
    eos = float(prediction.eos_confidence)
    return {
        "file": name,
        "width": int(width),
        "height": int(height),
        "valid": bool(prediction.valid),
        "reason": prediction.reason,
        "eos_confidence": round(eos, 4) if math.isfinite(eos) else None,
        "tip_px": _points(prediction.tip_px),
        "curve_px": _points(prediction.curve_px),
        "control_points_px": _points(prediction.control_points_px),
    }


def _human_line(record: dict) -> str:
    tip = record["tip_px"]
    where = f"tip ({tip[0]:.1f}, {tip[1]:.1f})" if None not in tip else "tip not finite"
    verdict = "valid" if record["valid"] else f"INVALID ({record['reason']})"
    eos = record["eos_confidence"]
    return (f"{record['file']}: {record['width']}x{record['height']} {verdict}, {where}, "
            f"{len(record['control_points_px'])} control points, end-of-sequence confidence "
            f"{'n/a' if eos is None else f'{eos:.2f}'}")


def _overlay_path(folder: Path, frame: Path, used: set[str]) -> Path:
    """DIR/<stem>_overlay.png; a stem met before in this run keeps its suffix so nothing is overwritten."""
    name = f"{frame.stem}_overlay.png"
    if name in used:
        name = f"{frame.stem}_{frame.suffix.lstrip('.').lower() or 'noext'}_overlay.png"
        index = 2
        while name in used:
            name = f"{frame.stem}_{index}_overlay.png"
            index += 1
    used.add(name)
    return folder / name


def draw_overlay(image, prediction):
    """(H, W, 3) uint8 BGR at the input's size: the frame as 8-bit gray with the prediction drawn."""
    import numpy as np

    from console.messages import PlanePrediction
    from console.overlay import OverlayOptions, render_plane
    from model.shape.predictor import to_gray_unit

    gray = np.round(to_gray_unit(image) * 255.0).astype(np.uint8)
    plane = PlanePrediction(
        curve_px=np.asarray(prediction.curve_px, np.float32),
        control_points_px=np.asarray(prediction.control_points_px, np.float32),
        tip_px=np.asarray(prediction.tip_px, np.float32),
        eos_confidence=float(prediction.eos_confidence),
        valid=bool(prediction.valid),
        encoder_attention=None,
        cross_attention=None,
        latency_ms=float(prediction.latency_ms),
        reason=prediction.reason,
    )
    return render_plane(gray, plane, None, OverlayOptions(display_size_px=gray.shape[0]))


def run_predict(args: argparse.Namespace) -> int:
    import cv2
    import torch

    from model.shape.predictor import DEFAULT_REFINE, ShapePredictor
    from model.shape.real_eval import read_image

    torch.set_num_threads(2)
    predictor = ShapePredictor.load(args.checkpoint, refine=None if args.no_refine else DEFAULT_REFINE)
    if args.overlay is not None:
        args.overlay.mkdir(parents=True, exist_ok=True)
    failed = 0
    used: set[str] = set()
    for frame in args.frames:
        try:
            image = read_image(frame)
            prediction = predictor.predict(image, attention=False)
        except (OSError, ValueError) as error:
            text = str(error)
            print(f"splineformer predict: {text if str(frame) in text else f'{frame}: {text}'}", file=sys.stderr)
            failed += 1
            continue
        height, width = image.shape[:2]
        record = prediction_record(str(frame), width, height, prediction)
        print(json.dumps(record) if args.json else _human_line(record), flush=True)
        if args.overlay is not None:
            target = _overlay_path(args.overlay, frame, used)
            if not cv2.imwrite(str(target), draw_overlay(image, prediction)):
                print(f"splineformer predict: {frame}: could not write the overlay {target}", file=sys.stderr)
                failed += 1
    return 2 if failed else 0
