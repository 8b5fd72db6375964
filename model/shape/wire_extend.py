"""Follow a traced wire past the end of its wire map, along the thin dark line in the image.

A guidewire's distal stretch is often fainter than the map's threshold (thin, low contrast, seen in dashes),
so the map-traced path (model/shape/wire_trace.py) stops short of the tip. From the path's tip this tracker
steps STEP_PX at a time: of the directions within +-MAX_TURN_DEG of the current heading, the one whose
straight LOOK_PX segment shows the strongest line response (as line_support.profile_z measures it: darker
than SIDE_PX to both sides, averaged along the segment, in robust sigmas of the frame; turns cost a little)
is taken when that response reaches EXTEND_Z (chosen on simulator validation frames, like every limit here); otherwise the wire
coasts straight on, for at most MAX_GAP_PX, and the steps since the last supported one are dropped when it
runs out. It stops at the X-ray field's edge, where it would cross the path itself, or after
MAX_EXTEND_FRACTION of the frame side.

`continuation_px` measures how far a fainter line (CONTINUE_Z, gaps up to CONTINUE_GAP_PX) goes on past a tip:
the predictor calls a traced wire invalid when it does (model/shape/predictor.py, MAX_CONTINUATION_FRACTION).

The tip is then settled where the line ends (`settle_tip`): along the wire's heading, within +-END_SEARCH_PX
of the tracked tip, the end is where the line response (the best within +-END_LATERAL_PX of the axis) last
holds END_LEVEL of its level on the path just behind the tip (END_REFERENCE_PX). The map's 4 px cells and
the tracker's look-ahead both put the tip a few px off; the line's own end does not (on simulator
validation frames, 256 px scale: tip median 1.07 -> 0.80 px). All in model-frame pixels.
"""

from __future__ import annotations

import numpy as np

from common.polyline import arc_lengths
from model.shape.line_support import SIDE_PX, LineImage
from model.shape.refine import sample_bilinear

STEP_PX = 2.0
LOOK_PX = 8.0  # the segment a direction is judged on (about line_support.SMOOTH_PX)
MAX_TURN_DEG = 12.0  # per step of 2 px; wider turns let the tracker swap onto a crossing line
TURN_STEPS = 9  # directions tried per step
EXTEND_Z = 5.0  # line response a step needs (robust sigmas); validity's SUPPORT_Z (3) lets it wander onto other lines
MAX_GAP_PX = 12.0  # unsupported run bridged (dashes, a wire crossing a denser tube)
MAX_EXTEND_FRACTION = 0.5
HEADING_PX = 10.0  # the starting heading: from this far back along the path to its tip
SELF_DISTANCE_PX = 4.0  # a step this close to the path (bar its last HEADING_PX) would loop back: stop
EDGE_MARGIN_PX = 3.0  # steps need this much room to the frame border
TURN_COST_Z = 0.5  # score lost by the widest turn
CONTINUE_Z = 4.0  # continuation_px: a line this faint past the tip still counts
CONTINUE_GAP_PX = 24.0
END_SEARCH_PX = 10.0
END_STEP_PX = 0.5
END_LATERAL_PX = 1.5  # a bent tip leaves the straight axis by about this much within END_SEARCH_PX
END_LEVEL = 0.5  # the end: where the response falls below this share of its level on the wire
END_REFERENCE_PX = ((4.0, 10.0), (10.0, 18.0))  # stretches of the path behind the tip (arc length): the
#   level is the stronger one's (a tip past the line's end leaves the first partly off the line)


def extend_tip(image: LineImage, path_px: np.ndarray, inside: np.ndarray | None = None, min_z: float = EXTEND_Z,
               max_gap_px: float = MAX_GAP_PX) -> np.ndarray:
    """(K, 2) tip-first path -> the path with the tracked stretch prepended (tip first still); `inside`: the
    (S, S) bool X-ray field (field_of_view.field_mask), the whole frame when None; `min_z`, `max_gap_px`: the
    line response a step needs and the unsupported run bridged."""
    path = np.asarray(path_px, np.float64)
    if len(path) < 2:
        return path
    height, width = image.shape
    heading = _heading(path)
    if heading is None:
        return path
    turns = np.radians(np.linspace(-MAX_TURN_DEG, MAX_TURN_DEG, TURN_STEPS))
    along = np.arange(1, int(LOOK_PX / STEP_PX) + 1) * STEP_PX  # (L,) sample distances on a look segment
    older = path[_beyond(path, HEADING_PX):]  # the path a step must not come back to
    point, added, since_support = path[0].copy(), [], 0.0
    limit = MAX_EXTEND_FRACTION * max(height, width)
    while len(added) * STEP_PX < limit:
        angles = np.arctan2(heading[1], heading[0]) + turns
        directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (T, 2)
        samples = point[None, None] + along[None, :, None] * directions[:, None]  # (T, L, 2)
        normals = np.stack([-directions[:, 1], directions[:, 0]], axis=1)[:, None]  # (T, 1, 2)
        z = _line_z(image, samples, normals).mean(axis=1)  # (T,)
        best = int(np.argmax(z - TURN_COST_Z * np.abs(turns) / np.radians(MAX_TURN_DEG)))
        if z[best] >= min_z:
            heading, since_support = directions[best], 0.0
        else:
            since_support += STEP_PX
            if since_support > max_gap_px:
                break
        step = point + STEP_PX * heading
        if not _room(step, inside, width, height):
            break
        if len(older) and float(np.min(np.linalg.norm(older - step, axis=1))) < SELF_DISTANCE_PX:
            break
        point = step
        added.append(point.copy())
    keep = len(added) - int(round(since_support / STEP_PX))
    if keep <= 0:
        return path
    return np.vstack([np.asarray(added[:keep])[::-1], path])


def continuation_px(image: LineImage, path_px: np.ndarray, inside: np.ndarray | None = None) -> float:
    """How far a fainter line (CONTINUE_Z, gaps up to CONTINUE_GAP_PX) goes on past the path's tip, in px: a tip
    the tracker stopped at may not be where the wire ends."""
    path = np.asarray(path_px, np.float64)
    grown = extend_tip(image, path, inside, min_z=CONTINUE_Z, max_gap_px=CONTINUE_GAP_PX)
    return float(arc_lengths(grown)[-1] - arc_lengths(path)[-1])


def settle_tip(image: LineImage, path_px: np.ndarray) -> np.ndarray:
    """(K, 2) tip-first path -> the same path with its tip moved along the heading to where the line ends
    (cut back or grown, by at most END_SEARCH_PX); unchanged where the wire behind the tip is too faint to
    tell (its level below EXTEND_Z)."""
    path = np.asarray(path_px, np.float64)
    heading = _heading(path) if len(path) >= 2 else None
    if heading is None:
        return path
    normal = np.array([-heading[1], heading[0]])
    along = np.arange(-END_SEARCH_PX, END_SEARCH_PX + END_STEP_PX / 2, END_STEP_PX)  # (A,)
    lateral = np.arange(-END_LATERAL_PX, END_LATERAL_PX + END_STEP_PX / 2, END_STEP_PX)  # (W,)
    points = path[0] + along[:, None, None] * heading + lateral[None, :, None] * normal  # (A, W, 2)
    height, width = image.shape
    if points[..., 0].min() < 1 or points[..., 1].min() < 1 or points[..., 0].max() > width - 1 \
            or points[..., 1].max() > height - 1:
        return path
    z = _line_z(image, points, np.broadcast_to(normal, (1, 1, 2))).max(axis=1)  # (A,)
    arc = arc_lengths(path)
    if arc[-1] < END_REFERENCE_PX[-1][1] + 1.0:
        return path
    level = max(_level_along(image, path, arc, lateral, stretch) for stretch in END_REFERENCE_PX)
    if level < EXTEND_Z:
        return path
    holds = z >= END_LEVEL * level
    if not holds[0]:  # not even END_SEARCH_PX behind the tip: the tip is not near a line's end
        return path
    end = 0
    while end + 1 < len(along) and holds[end + 1]:
        end += 1
    shift = float(along[end])
    if shift >= 0:
        return np.vstack([path[0] + shift * heading, path]) if shift > 0 else path
    cut = -shift
    if cut >= arc[-1]:
        return path
    keep = arc > cut
    tip = np.array([np.interp(cut, arc, path[:, 0]), np.interp(cut, arc, path[:, 1])])
    return np.vstack([tip, path[keep]])


def _level_along(image: LineImage, path: np.ndarray, arc: np.ndarray, lateral: np.ndarray,
                 stretch: tuple[float, float]) -> float:
    """Median line response on the path over `stretch` (arc length behind its tip), the best within the lateral
    offsets at each point."""
    at = np.arange(stretch[0], stretch[1] + 1e-9, 1.0)
    points = np.stack([np.interp(at, arc, path[:, 0]), np.interp(at, arc, path[:, 1])], axis=1)  # (R, 2)
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-9
    normals = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)[:, None]  # (R, 1, 2)
    z = _line_z(image, points[:, None] + lateral[None, :, None] * normals, normals).max(axis=1)
    return float(np.median(z))


def _line_z(image: LineImage, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(T, L) line response at (T, L, 2) points across (T, 1, 2) normals, in the frame's robust sigmas."""
    centre = sample_bilinear(image.blurred, points)
    left = sample_bilinear(image.blurred, points - SIDE_PX * normals)
    right = sample_bilinear(image.blurred, points + SIDE_PX * normals)
    return (np.minimum(left, right) - centre - image.median) / image.sigma


def _heading(path: np.ndarray) -> np.ndarray | None:
    back = path[min(_beyond(path, HEADING_PX), len(path) - 1)]
    vector = path[0] - back
    norm = float(np.linalg.norm(vector))
    return None if norm < 1e-6 else vector / norm


def _beyond(path: np.ndarray, length_px: float) -> int:
    """Index of the first path point at least `length_px` from the tip along the path."""
    return int(min(np.searchsorted(arc_lengths(path), length_px), len(path) - 1))


def _room(point: np.ndarray, inside: np.ndarray | None, width: int, height: int) -> bool:
    x, y = float(point[0]), float(point[1])
    if not (EDGE_MARGIN_PX <= x <= width - EDGE_MARGIN_PX and EDGE_MARGIN_PX <= y <= height - EDGE_MARGIN_PX):
        return False
    return inside is None or bool(inside[int(y), int(x)])

