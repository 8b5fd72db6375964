"""The curve of a wire-map model (`curve_source="wire_map"`, the real preset): the wire head's map, traced.

The map (S/4 x S/4 probabilities over the model frame) is thresholded at THRESHOLD, pieces of under
MIN_PIECE_CELLS cells dropped; its skeleton's longest
path, bridging gaps up to BRIDGE_FRACTION of the frame (model/shape/real_truth.py, the rule the real frames'
ground truth uses), is the wire. Its tip is the end where the tip heatmap holds clearly more mass
(TIP_MASS_RATIO), else the end farther from the frame's border (the wire leaves the field of view at its far
end). A path shorter than MIN_LENGTH_FRACTION of the frame is no trace. The path is fitted with the tokens'
cubic B-spline (one control point per CONTROL_SPACING_FRACTION of the frame), which the refinement then pulls
onto the line in the image at sub-pixel precision (model/shape/refine.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.polyline import arc_lengths
from model.shape.bspline import MAX_CONTROL_POINTS, SplineFitError, curve_to_tokens, fit_polyline
from model.shape.real_truth import wire_truth

THRESHOLD = 0.5  # wire probability of a wire cell
BRIDGE_FRACTION = 0.04  # gaps bridged on the map (share of the frame side): a faint stretch of wire drops out
MIN_LENGTH_FRACTION = 0.03  # a shorter path is a speck, not a wire
TIP_MASS_RATIO = 2.0  # the heatmap picks the tip end only when it holds this much more mass there
TIP_RADIUS_CELLS = 3  # heatmap mass counted within this radius of each end
MIN_PIECE_CELLS = 3  # smaller pieces of the thresholded map are dropped before tracing
CONTROL_SPACING_FRACTION = 48 / 512  # one control point per this share of the frame side along the wire


@dataclass(frozen=True)
class WireTrace:
    """A traced wire in model-frame pixels."""

    path_px: np.ndarray  # (K, 2) tip first
    tokens: np.ndarray  # (n, 3) float32 (t, x, y) in [0, 1]: the fitted B-spline as the decoder's tokens
    length_px: float
    tip_from: str  # "heatmap" or "border"
    mean_probability: float  # of the map along the path


def trace_wire(wire_probability: np.ndarray, tip_heatmap: np.ndarray | None, size_px: int,
               max_tokens: int = MAX_CONTROL_POINTS) -> WireTrace | None:
    """(h, w) wire probabilities (and the (h, w) tip heatmap) over an S x S model frame -> the wire, or None
    when the map holds no wire long enough."""
    probability = np.asarray(wire_probability, np.float32)
    cells = probability.shape[1]
    mask = _without_specks(probability > THRESHOLD)
    if int(mask.sum()) < 2:
        return None
    try:
        truth = wire_truth(mask, bridge_fraction=BRIDGE_FRACTION)
    except ValueError:
        return None
    scale = size_px / cells
    path_cells = truth.path_px  # (K, 2) cell units, centres at index + 0.5; tip = farther from the border
    length_cells = float(arc_lengths(path_cells)[-1])
    if length_cells < MIN_LENGTH_FRACTION * cells:
        return None
    tip_from = "border"
    if tip_heatmap is not None:
        near_start = _mass_near(np.asarray(tip_heatmap, np.float64), path_cells[0])
        near_end = _mass_near(np.asarray(tip_heatmap, np.float64), path_cells[-1])
        if near_end > TIP_MASS_RATIO * near_start:
            path_cells, tip_from = path_cells[::-1].copy(), "heatmap"
        elif near_start > TIP_MASS_RATIO * near_end:
            tip_from = "heatmap"
    path_px = path_cells * scale
    try:
        fit = fit_polyline(path_px, max_control_points=max_tokens, image_size_px=(size_px, size_px),
                           tolerance_px=scale, control_spacing_px=CONTROL_SPACING_FRACTION * size_px)
    except SplineFitError:
        return None
    rows = np.clip(path_cells[:, 1].astype(int), 0, probability.shape[0] - 1)
    cols = np.clip(path_cells[:, 0].astype(int), 0, cells - 1)
    return WireTrace(path_px=path_px, tokens=curve_to_tokens(fit.curve, (size_px, size_px)).astype(np.float32),
                     length_px=length_cells * scale, tip_from=tip_from,
                     mean_probability=float(probability[rows, cols].mean()))


def _without_specks(mask: np.ndarray) -> np.ndarray:
    """The mask without 8-connected pieces of fewer than MIN_PIECE_CELLS cells: each one would be a bridging
    candidate of its own (the trace's cost grows with the number of pieces), and none is a wire."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= MIN_PIECE_CELLS
    keep[0] = False  # the background
    return keep[labels] if count > 1 else mask


def _mass_near(heatmap: np.ndarray, point_cells: np.ndarray) -> float:
    height, width = heatmap.shape
    ys, xs = np.mgrid[0:height, 0:width]
    near = (xs + 0.5 - point_cells[0]) ** 2 + (ys + 0.5 - point_cells[1]) ** 2 <= TIP_RADIUS_CELLS**2
    return float(heatmap[near].sum())
