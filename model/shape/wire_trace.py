"""The curve of a wire-map model (`curve_source="wire_map"`, the real preset): the wire head's map, traced.

The map (S/4 x S/4 probabilities over the model frame) is thresholded with hysteresis (cells above
THRESHOLD, grown into neighbours above LOW_THRESHOLD: a faint stretch of wire stays joined), pieces of under
MIN_PIECE_CELLS cells dropped. Each group of its skeleton, bridging gaps up to BRIDGE_FRACTION of the frame
(model/shape/real_truth.py, the rule the real frames' ground truth uses), offers its longest path; paths
shorter than MIN_LENGTH_FRACTION of the frame are specks.

Which path is the wire: a guidewire comes into the image from outside the X-ray field, so a path with an end
within ENTRY_REACH_FRACTION of the field's edge (model/shape/field_of_view.py: the round detector field or the
frame's border) that also goes INWARD_REACHES times that far into the field (a line along the edge is the
edge's own artifact) "enters". Paths are ranked by their evidence (the map's probability summed along them),
ENTERING_WEIGHT times for one that enters, times the tip heatmap's mass at the end away from the edge (plus
TIP_MASS_FLOOR): a thin dark line lights the map wherever it is, the tip CNN says where the wire ends. The
first is the wire when it enters; otherwise the GROW_CANDIDATES first are followed along the image at both
ends (model/shape/wire_extend.py: the map often loses a faint wire before the edge), and the first that then
reaches the edge is the wire; else the first (`enters_field` False: the prediction's validity says so).
Ranked this way on simulator validation frames (80 views of 40 anatomies), the path on the true wire is
chosen in 167 of the 381 frames where the map holds one, against 127 when every entering path came first (on
the older 12 views: 83 of 222 against 72; `python -m benchmarks.trace_choice`).

Its tip: the end away from the field's edge when the path enters (`tip_at_edge` when that end is at the edge
too: a line across the field, or the wire joined with a line that crosses it, with no tip to steer by);
otherwise the end where the tip heatmap holds clearly more mass (TIP_MASS_RATIO), else the end farther from the
frame's border. The path is fitted with the tokens' cubic B-spline (one control point per
CONTROL_SPACING_FRACTION of the frame), which the refinement then pulls onto the line in the image at sub-pixel
precision (model/shape/refine.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.polyline import arc_lengths
from model.shape.bspline import MAX_CONTROL_POINTS, SplineFitError, curve_to_tokens, fit_polyline
from model.shape.field_of_view import edge_distance_px
from model.shape.line_support import LineImage
from model.shape.real_truth import far_end_first, group_paths
from model.shape.wire_extend import continuation_px, extend_tip, settle_tip

THRESHOLD = 0.5  # wire probability of a wire cell
LOW_THRESHOLD = 0.25  # a cell this probable joins the wire where it touches a wire cell (hysteresis)
ENTRY_REACH_FRACTION = 0.04  # a path "enters" when an end is this close to the field's edge (share of the side)
INWARD_REACHES = 2.0  # an entering path goes this many entry reaches into the field (else it runs along the edge)
GROW_CANDIDATES = 3  # when no path enters, the most evident ones are followed along the image towards the edge
BRIDGE_FRACTION = 0.04  # gaps bridged on the map (share of the frame side): a faint stretch of wire drops out
MIN_LENGTH_FRACTION = 0.03  # a shorter path is a speck, not a wire
TIP_MASS_RATIO = 2.0  # the heatmap picks the tip end only when it holds this much more mass there
TIP_RADIUS_CELLS = 3  # heatmap mass counted within this radius of each end
ENTERING_WEIGHT = 2.0  # a path that enters the field counts its evidence this many times when paths are ranked
TIP_MASS_FLOOR = 0.01  # ranked by evidence x (tip heatmap mass at the inner end + this): the CNN's tip has a say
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
    enters_field: bool = True  # an end lies at the X-ray field's edge (where a wire comes in)
    candidates: int = 1  # paths the wire was chosen from
    runner_up_ratio: float = 0.0  # the next candidate's evidence / this path's (0: no other candidate)
    rival_ratio: float = 0.0  # the most evident other path that also enters the field: its evidence / this path's
    tip_at_edge: bool = False  # the tip end too lies at the field's edge: a line across the field, no tip inside it
    continues_px: float = 0.0  # a fainter line goes on this far past the tip (wire_extend.continuation_px)
    candidates_px: tuple = ()  # every (K, 2) path of the map the wire was chosen from, in rank order, model px
    chosen: int = 0  # the wire's index in candidates_px


def trace_wire(wire_probability: np.ndarray, tip_heatmap: np.ndarray | None, size_px: int,
               max_tokens: int = MAX_CONTROL_POINTS, field_inside: np.ndarray | None = None,
               line_image: LineImage | None = None) -> WireTrace | None:
    """(h, w) wire probabilities (and the (h, w) tip heatmap) over an S x S model frame -> the wire, or None
    when the map holds no wire long enough. `field_inside`: the (S, S) bool X-ray field
    (field_of_view.field_mask; default the whole frame); `line_image`: the model frame prepared for line
    responses, to follow the wire past the map's end (model/shape/wire_extend.py; None: the map's path only)."""
    probability = np.asarray(wire_probability, np.float32)
    cells = probability.shape[1]
    mask = _without_specks(_hysteresis(probability))
    if int(mask.sum()) < 2:
        return None
    paths = group_paths(mask, bridge_fraction=BRIDGE_FRACTION, min_length_px=MIN_LENGTH_FRACTION * cells)
    if not paths:
        return None
    scale = size_px / cells
    edge_px = None if field_inside is None else edge_distance_px(field_inside)
    edge_cells = _edge_cells(edge_px, probability.shape, scale)
    reach = ENTRY_REACH_FRACTION * cells
    heatmap = None if tip_heatmap is None else np.asarray(tip_heatmap, np.float64)
    scored = []
    for path in paths:  # (K, 2) cell units, centres at index + 0.5
        ends = [_at(edge_cells, path[0]), _at(edge_cells, path[-1])]
        evidence = float(np.sum(_at(probability, path[:-1]) * np.linalg.norm(np.diff(path, axis=0), axis=1)))
        inward = float(np.max(_at(edge_cells, path))) >= INWARD_REACHES * reach  # not a line along the edge
        enters = min(ends) <= reach and inward
        rank = evidence * (ENTERING_WEIGHT if enters else 1.0)
        if heatmap is not None:  # the tip CNN's say: its heatmap mass at the end away from the edge
            rank *= _mass_near(heatmap, path[-1] if ends[0] < ends[1] else path[0]) + TIP_MASS_FLOOR
        scored.append((enters, evidence, path, ends, rank))
    scored.sort(key=lambda item: item[4], reverse=True)
    chosen = 0
    enters, _, path_cells, ends, _ = scored[0]
    path_px, tip_from = path_cells * scale, "field"
    if enters:  # the wire comes in at the field's edge: the other end is the tip
        if ends[0] < ends[1]:
            path_px = path_px[::-1].copy()
    elif line_image is not None:  # the map may have lost the wire before the edge: follow the image there
        grown = _grown_to_edge(line_image, scored[:GROW_CANDIDATES], scale, field_inside, edge_cells, reach)
        if grown is not None:
            (chosen, path_px), enters = grown, True
    if not enters:
        path_cells, tip_from = far_end_first(path_cells, cells, cells), "border"
        if heatmap is not None:
            near_start = _mass_near(heatmap, path_cells[0])
            near_end = _mass_near(heatmap, path_cells[-1])
            if near_end > TIP_MASS_RATIO * near_start:
                path_cells, tip_from = path_cells[::-1].copy(), "heatmap"
            elif near_start > TIP_MASS_RATIO * near_end:
                tip_from = "heatmap"
        path_px = path_cells * scale
    evidence = scored[chosen][1]
    others = [item for k, item in enumerate(scored) if k != chosen]
    runner_up = max((item[1] for item in others), default=0.0) / max(evidence, 1e-9)
    rival = max((item[1] for item in others if item[0]), default=0.0) / max(evidence, 1e-9) if enters else 0.0
    path_cells = path_px / scale
    if line_image is not None:
        path_px = settle_tip(line_image, extend_tip(line_image, path_px, field_inside))
    tip_at_edge = bool(enters and _at(edge_cells, path_px[0] / scale) <= reach)
    continues = continuation_px(line_image, path_px, field_inside) if line_image is not None else 0.0
    try:
        fit = fit_polyline(path_px, max_control_points=max_tokens, image_size_px=(size_px, size_px),
                           tolerance_px=scale, control_spacing_px=CONTROL_SPACING_FRACTION * size_px)
    except SplineFitError:
        return None
    rows = np.clip(path_cells[:, 1].astype(int), 0, probability.shape[0] - 1)
    cols = np.clip(path_cells[:, 0].astype(int), 0, cells - 1)
    return WireTrace(path_px=path_px, tokens=curve_to_tokens(fit.curve, (size_px, size_px)).astype(np.float32),
                     length_px=float(arc_lengths(path_px)[-1]), tip_from=tip_from,
                     mean_probability=float(probability[rows, cols].mean()), enters_field=bool(enters),
                     candidates=len(paths), runner_up_ratio=float(runner_up), rival_ratio=float(rival),
                     tip_at_edge=tip_at_edge, continues_px=continues,
                     candidates_px=tuple(item[2] * scale for item in scored), chosen=chosen)


def _grown_to_edge(line_image: LineImage, scored: list, scale: float, field_inside: np.ndarray | None,
                   edge_cells: np.ndarray, reach_cells: float) -> tuple[int, np.ndarray] | None:
    """The first of the candidates (none entering, so most evident first) that reaches the field's edge once both
    its ends are followed along the image: (its index in `scored`, its path in px, tip first), or None."""
    for index, (_, _, path_cells, _, _) in enumerate(scored):
        grown = extend_tip(line_image, extend_tip(line_image, path_cells * scale, field_inside)[::-1], field_inside)
        ends = [_at(edge_cells, grown[0] / scale), _at(edge_cells, grown[-1] / scale)]
        if min(ends) <= reach_cells:
            return index, grown[::-1].copy() if ends[0] < ends[1] else grown
    return None


def _hysteresis(probability: np.ndarray) -> np.ndarray:
    """Cells above THRESHOLD and the 8-connected cells above LOW_THRESHOLD that touch them."""
    weak = (probability > LOW_THRESHOLD).astype(np.uint8)
    count, labels = cv2.connectedComponents(weak, connectivity=8)
    strong = np.unique(labels[probability > THRESHOLD])
    return np.isin(labels, strong[strong > 0]) if count > 1 else np.zeros(probability.shape, bool)


def _edge_cells(field_edge_px: np.ndarray | None, shape: tuple[int, int], scale: float) -> np.ndarray:
    """The field-edge distance on the map's grid, in cells."""
    if field_edge_px is None:
        height, width = shape
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
        return np.minimum(np.minimum(xs, width - xs), np.minimum(ys, height - ys))
    small = cv2.resize(np.asarray(field_edge_px, np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return small / np.float32(scale)


def _at(grid: np.ndarray, points_cells: np.ndarray):
    """Grid values at (K, 2) or (2,) cell-unit points (centres at index + 0.5)."""
    pts = np.asarray(points_cells)
    cols = np.clip(pts[..., 0].astype(int), 0, grid.shape[1] - 1)
    rows = np.clip(pts[..., 1].astype(int), 0, grid.shape[0] - 1)
    return grid[rows, cols]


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
