"""Shape metrics between a predicted and a true guidewire polyline (pixels of the frame they are given in).

- tip error: distance between the first points (both are tip first);
- mean curve distance: symmetric mean closest-point distance, (mean_a->b + mean_b->a) / 2;
- Hausdorff distance: symmetric, max(max_a->b, max_b->a);
both on polylines densified to `spacing_px` (0.25 px), so the result does not depend on how either curve was
sampled; the closest-point error of that densification is below spacing_px / 2.
- fragments: connected pieces making up the prediction (1 for a spline; counted on a U-Net mask).

Millimetres: pixel spacing = field of view (mm) / frame side (px), taken in the patient at the isocentre,
where the simulator's field is 220 mm (detector) * 750 / 1100 (magnification) = 150 mm
(hardware/sim/fluoro/projection.py), so 256 px frames have 0.586 mm/px and 2 mm is 3.4 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

DENSE_SPACING_PX = 0.25
SIM_FIELD_OF_VIEW_MM = 220.0 * 750.0 / 1100.0  # 150 mm at the isocentre
TIP_THRESHOLD_MM = 2.0


def pixel_spacing_mm(frame_size_px: int, field_of_view_mm: float = SIM_FIELD_OF_VIEW_MM) -> float:
    """mm per pixel of a square frame covering `field_of_view_mm`."""
    if frame_size_px <= 0 or field_of_view_mm <= 0:
        raise ValueError(f"need a positive frame size and field of view, got {frame_size_px}, {field_of_view_mm}")
    return field_of_view_mm / frame_size_px


def densify(polyline_px: np.ndarray, spacing_px: float = DENSE_SPACING_PX) -> np.ndarray:
    """(K, 2) -> (M, 2) points along the polyline at most `spacing_px` apart (vertices kept)."""
    points = np.asarray(polyline_px, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"polyline must be (K, 2) with K >= 1, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("polyline contains NaN or infinity")
    if len(points) == 1:
        return points
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:], strict=True):
        steps = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing_px)))
        fraction = np.arange(1, steps + 1)[:, None] / steps
        out.append(a + fraction * (b - a))
    return np.concatenate(out)


@dataclass(frozen=True)
class CurveComparison:
    tip_error_px: float
    curve_distance_px: float  # symmetric mean closest-point distance
    hausdorff_px: float  # symmetric Hausdorff distance


def compare_curves(predicted_px: np.ndarray, true_px: np.ndarray) -> CurveComparison:
    """Metrics between two tip-first polylines (K, 2) in the same pixel frame."""
    pred = densify(predicted_px)
    true = densify(true_px)
    a_to_b, _ = cKDTree(true).query(pred)
    b_to_a, _ = cKDTree(pred).query(true)
    return CurveComparison(
        tip_error_px=float(np.linalg.norm(pred[0] - true[0])),
        curve_distance_px=float(0.5 * (a_to_b.mean() + b_to_a.mean())),
        hausdorff_px=float(max(a_to_b.max(), b_to_a.max())),
    )


def summarize(
    comparisons: list[CurveComparison], fragments: list[int], mm_per_px: float, threshold_mm: float = TIP_THRESHOLD_MM
) -> dict:
    """The `evaluate --json` object for one method (frames, tip error px/mm, curve, Hausdorff, fragments)."""
    if not comparisons:
        raise ValueError("no frames to summarise")
    tip = np.array([c.tip_error_px for c in comparisons])
    curve = np.array([c.curve_distance_px for c in comparisons])
    hausdorff = np.array([c.hausdorff_px for c in comparisons])
    frag = np.asarray(fragments, dtype=np.float64)
    tip_mm = tip * mm_per_px
    return {
        "frames": len(comparisons),
        "tip_error_px": {"median": float(np.median(tip)), "mean": float(tip.mean()), "p95": float(np.percentile(tip, 95))},
        "tip_error_mm": {"median": float(np.median(tip_mm)), "mean": float(tip_mm.mean()), "p95": float(np.percentile(tip_mm, 95))},
        "curve_distance_px": {"median": float(np.median(curve)), "mean": float(curve.mean()), "p95": float(np.percentile(curve, 95))},
        "hausdorff_px": {"median": float(np.median(hausdorff)), "mean": float(hausdorff.mean()), "p95": float(np.percentile(hausdorff, 95))},
        "fragments": {"mean": float(frag.mean()), "max": int(frag.max())},
        "tip_under_2mm": float(np.mean(tip_mm < threshold_mm)),
        "mm_per_px": float(mm_per_px),
    }
