"""Shape metrics on real X-ray frames whose wire is given as a mask (`splineformer evaluate --real DIR`).

Layout (the one of shared/data/real/, see its README.md): DIR/wire/NAME_image.png + NAME_mask.png (the wire as
white pixels: a 1-px polyline that may be dashed, or a label a few px thick) and DIR/nowire/*.png (real frames
without a wire; a prediction there should be called invalid).

Ground truth per wire frame: the mask's skeleton and the longest path through it, gaps bridged, tip first
(model/shape/real_truth.py).

Every length is in px of a 1024-wide frame (px x 1024 / width), so frames of every size compare. Per frame:
- tip: predicted tip to the true tip;
- curve_to_wire: mean distance of 200 points spread evenly along the predicted curve to the skeleton;
- wire_to_curve: mean distance of the skeleton pixels to the predicted curve (densified to 0.25 px);
- wire_covered: share of skeleton pixels within 10 px (of 1024) of the predicted curve;
- valid: the method's own verdict. An invalid prediction still counts in the geometric metrics.
Distances are exact Euclidean distances to the skeleton's pixel centres (the same numbers as a distance
transform of the inverted skeleton, also for curve points between pixel centres or outside the frame).

Coordinates follow the annotations' convention (model/shape/bspline.rasterize_curve): pixel (col, row) covers
[col, col + 1), so a skeleton pixel stands for the point (col + 0.5, row + 0.5).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from common.polyline import resample_even
from model.shape.real_truth import WireTruth, mask_pixels, wire_truth

CURVE_SAMPLES = 200
COVERED_PX1024 = 10.0  # a skeleton pixel this close to the curve is covered
TIP_WITHIN_PX1024 = 20.0
MIN_WIRE_FRACTION = 0.02  # the U-Net's "valid": a wire at least this share of the frame width long
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


# ---------------------------------------------------------------- reading


def read_image(path: Path | str) -> np.ndarray:
    """An image file as it is stored (8 or 16 bit, 1 to 4 channels); OSError / ValueError naming the problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not an image")
    data = np.fromfile(path, dtype=np.uint8)  # imdecode: also for non-ASCII paths, and silent on bad files
    if data.size == 0:
        raise ValueError(f"{path}: file is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if image is None or image.size == 0:
        raise ValueError(f"{path}: not an image OpenCV can read (corrupt, truncated or another format)")
    return image


# ---------------------------------------------------------------- per-frame metrics


def resample_polyline(points_px: np.ndarray, num: int = CURVE_SAMPLES) -> np.ndarray:
    """(K, 2) -> (num, 2) points evenly spaced along the polyline's arc length (ends kept)."""
    points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        raise ValueError("polyline is empty")
    return resample_even(points, num)


def _densify(points: np.ndarray, spacing_px: float = 0.25) -> np.ndarray:
    from model.shape.metrics import densify

    return densify(points, spacing_px)


@dataclass(frozen=True)
class FramePrediction:
    """What a method drew on one frame, in the frame's pixels."""

    curve_px: np.ndarray  # (M, 2) tip first
    tip_px: np.ndarray  # (2,)
    valid: bool
    reason: str = ""


@dataclass(frozen=True)
class FrameScore:
    name: str
    tip_px1024: float
    curve_to_wire_px1024: float
    wire_to_curve_px1024: float
    wire_covered: float
    valid: bool
    reason: str


def finite_curve(curve_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """The curve's finite points; the frame centre when it has none (an empty prediction counts as drawn there)."""
    curve = np.asarray(curve_px, dtype=np.float64).reshape(-1, 2)
    curve = curve[np.all(np.isfinite(curve), axis=1)]
    return curve if len(curve) else np.array([[width / 2.0, height / 2.0]])


def score_frame(name: str, truth: WireTruth, prediction: FramePrediction) -> FrameScore:
    """One frame's metrics, lengths in px of a 1024-wide frame."""
    scale = truth.scale_to_1024
    curve = finite_curve(prediction.curve_px, truth.width, truth.height)
    tip = np.asarray(prediction.tip_px, dtype=np.float64)
    if not np.all(np.isfinite(tip)):
        tip = curve[0]
    samples = resample_polyline(curve, CURVE_SAMPLES)
    to_wire, _ = cKDTree(truth.skeleton_px).query(samples)
    to_curve, _ = cKDTree(_densify(curve)).query(truth.skeleton_px)
    return FrameScore(
        name=name,
        tip_px1024=float(np.linalg.norm(tip - truth.tip_px) * scale),
        curve_to_wire_px1024=float(to_wire.mean() * scale),
        wire_to_curve_px1024=float(to_curve.mean() * scale),
        wire_covered=float(np.mean(to_curve * scale <= COVERED_PX1024)),
        valid=bool(prediction.valid),
        reason=prediction.reason,
    )


def summarize_real(scores: list[FrameScore], nowire: list[tuple[str, FramePrediction]]) -> dict:
    """The `evaluate --real --json` object of one method (its "real" key)."""
    result: dict = {"frames": len(scores), "nowire_frames": len(nowire)}
    if scores:
        tip = np.array([s.tip_px1024 for s in scores])
        result.update({
            "tip_px1024": {"median": float(np.median(tip)), "mean": float(tip.mean()),
                           "p95": float(np.percentile(tip, 95))},
            "tip_within_20px1024": float(np.mean(tip <= TIP_WITHIN_PX1024)),
            "curve_to_wire_px1024": {"median": float(np.median([s.curve_to_wire_px1024 for s in scores]))},
            "wire_to_curve_px1024": {"median": float(np.median([s.wire_to_curve_px1024 for s in scores]))},
            "wire_covered": {"median": float(np.median([s.wire_covered for s in scores]))},
            "valid_on_wire": float(np.mean([s.valid for s in scores])),
        })
    else:
        result.update({"tip_px1024": None, "tip_within_20px1024": None, "curve_to_wire_px1024": None,
                       "wire_to_curve_px1024": None, "wire_covered": None, "valid_on_wire": None})
    result["nowire_flagged_invalid"] = float(np.mean([not p.valid for _, p in nowire])) if nowire else None
    per_frame = [{"name": s.name, "wire": True, "tip": round(s.tip_px1024, 2), "covered": round(s.wire_covered, 4),
                  "curve_to_wire": round(s.curve_to_wire_px1024, 2), "wire_to_curve": round(s.wire_to_curve_px1024, 2),
                  "valid": s.valid, "reason": s.reason} for s in scores]
    per_frame += [{"name": name, "wire": False, "tip": None, "covered": None, "valid": bool(p.valid),
                   "reason": p.reason} for name, p in nowire]
    result["per_frame"] = per_frame
    return result


# ---------------------------------------------------------------- a folder of real frames


@dataclass(frozen=True)
class WireFrame:
    name: str
    image: np.ndarray
    truth: WireTruth


@dataclass(frozen=True)
class RealSet:
    folder: Path
    wire: list[WireFrame]
    nowire: list[tuple[str, np.ndarray]]
    skipped: list[str]  # "NAME: why" for every frame left out


def load_real_set(folder: Path | str, warn: Callable[[str], None] | None = None) -> RealSet:
    """Read DIR/wire/ and DIR/nowire/; a frame that cannot be used is reported through `warn` and skipped.

    FileNotFoundError when DIR is missing or has neither wire/ nor nowire/, ValueError when no frame is left."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"real-frame folder {folder} not found")
    wire_dir, nowire_dir = folder / "wire", folder / "nowire"
    if not wire_dir.is_dir() and not nowire_dir.is_dir():
        raise FileNotFoundError(f"real-frame folder {folder} has neither wire/ nor nowire/ (see shared/data/real/README.md)")
    skipped: list[str] = []

    def skip(message: str) -> None:
        skipped.append(message)
        if warn is not None:
            warn(message)

    wire: list[WireFrame] = []
    if wire_dir.is_dir():
        masks = {p.name[: -len("_mask" + p.suffix)]: p for p in wire_dir.iterdir()
                 if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.endswith("_mask")}
        images = {p.name[: -len("_image" + p.suffix)]: p for p in wire_dir.iterdir()
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.endswith("_image")}
        for name in sorted(set(images) - set(masks)):
            skip(f"{images[name]}: image without a mask ({name}_mask.png), skipped")
        for name in sorted(masks):
            if name not in images:
                skip(f"{masks[name]}: mask without an image ({name}_image.png), skipped")
                continue
            try:
                image = read_image(images[name])
                mask = read_image(masks[name])
                if mask.shape[:2] != image.shape[:2]:
                    raise ValueError(f"{masks[name]}: mask is {mask.shape[1]}x{mask.shape[0]}, image "
                                     f"{image.shape[1]}x{image.shape[0]}")
                truth = wire_truth(mask_pixels(mask))
            except (OSError, ValueError) as error:
                skip(f"{name}: {error}; skipped")
                continue
            wire.append(WireFrame(name, image, truth))
    nowire: list[tuple[str, np.ndarray]] = []
    if nowire_dir.is_dir():
        for path in sorted(p for p in nowire_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            try:
                nowire.append((path.stem, read_image(path)))
            except (OSError, ValueError) as error:
                skip(f"{error}; skipped")
    if not wire and not nowire:
        raise ValueError(f"real-frame folder {folder}: no usable frame in wire/ or nowire/")
    return RealSet(folder, wire, nowire, skipped)


Predict = Callable[[np.ndarray], FramePrediction]


def evaluate_real(real: RealSet, predict: Predict, warn: Callable[[str], None] | None = None) -> dict:
    """Run `predict` on every frame of the set and summarise (summarize_real). A frame the method refuses
    (ValueError, e.g. a constant image) is reported through `warn` and left out."""
    scores: list[FrameScore] = []
    nowire: list[tuple[str, FramePrediction]] = []
    refused: list[str] = []
    for frame in real.wire:
        try:
            scores.append(score_frame(frame.name, frame.truth, predict(frame.image)))
        except ValueError as error:
            refused.append(f"{frame.name}: {error}")
    for name, image in real.nowire:
        try:
            nowire.append((name, predict(image)))
        except ValueError as error:
            refused.append(f"{name}: {error}")
    for message in refused:
        if warn is not None:
            warn(f"{message}; left out")
    result = summarize_real(scores, nowire)
    if refused:
        result["refused_frames"] = refused
    return result


# ---------------------------------------------------------------- the methods


def shape_predict(predictor) -> Predict:
    """A model.shape.predictor.ShapePredictor as a Predict function."""

    def predict(image: np.ndarray) -> FramePrediction:
        p = predictor.predict(image, attention=False)
        return FramePrediction(p.curve_px, p.tip_px, bool(p.valid), p.reason)

    return predict


def unet_predict(unet) -> Predict:
    """The U-Net baseline (model/shape/unet.py) on a frame of any size: the predictor's preprocessing, the
    mask's longest skeleton path as the curve (tip = end farther from the border, as in the sim evaluation).
    The U-Net has no notion of validity: valid means a wire at least 2 % of the frame width long was found."""
    import torch

    from model.shape.predictor import to_gray_unit
    from model.shape.unet import mask_to_polyline

    unet = unet.eval()
    size = unet.config.image_size_px

    def predict(image: np.ndarray) -> FramePrediction:
        gray = to_gray_unit(image)
        height, width = gray.shape
        if gray.shape != (size, size):
            shrink = height > size or width > size
            gray = cv2.resize(gray, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        with torch.inference_mode():
            logits = unet(torch.from_numpy((gray - 0.5) / 0.5)[None, None].float())
            prob = torch.sigmoid(logits)[0].float().cpu().numpy()
        line = mask_to_polyline(prob, unet.config.threshold, unet.config.min_fragment_px).polyline_px
        if len(line) == 0:
            centre = np.array([[width / 2.0, height / 2.0]])
            return FramePrediction(centre, centre[0], False, "U-Net found no wire")
        curve = line * np.array([width / size, height / size])
        length = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
        if length < MIN_WIRE_FRACTION * width:
            return FramePrediction(curve, curve[0], False, "U-Net found no wire of at least 2% of the frame width")
        return FramePrediction(curve, curve[0], True, "")

    return predict
