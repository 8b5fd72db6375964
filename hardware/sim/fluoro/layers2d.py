"""2-D attenuation layers drawn straight into a frame (no 3-D geometry): silicone-phantom tubes, tank and box
edges, screws, rulers, thin-line distractors (catheters, ECG leads, sternal wires), markers and beads, and
the guidewire itself. Everything adds attenuation (line integrals, >= 0 darker) to an (H, W) float32 map.

Used by hardware/sim/fluoro/realistic.py to make frames that cover real fluoroscopy; every size is in pixels
of the frame being drawn.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.polyline import arc_lengths

_SHIFT = 4  # cv2 fixed-point bits for sub-pixel polylines
_ONE = 1 << _SHIFT


def _fixed(points_px: np.ndarray) -> np.ndarray:
    """(N, 2) pixel centres (CVAT convention: pixel i spans [i, i+1]) -> cv2 fixed-point int32."""
    return np.round((np.asarray(points_px, float) - 0.5) * _ONE).astype(np.int32)


def smooth_path(rng: np.random.Generator, start: np.ndarray, heading_rad: float, length_px: float,
                curvature_per_px: float, step_px: float = 4.0) -> np.ndarray:
    """A random smooth 2-D path: a heading that drifts like a random walk in curvature. (N, 2) pixels."""
    n = max(2, int(length_px / step_px))
    kappa = np.cumsum(rng.normal(0.0, curvature_per_px, n)) * 0.3
    kappa = np.clip(kappa, -4 * curvature_per_px, 4 * curvature_per_px)
    heading = heading_rad + np.cumsum(kappa) * step_px
    steps = step_px * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return np.asarray(start, float)[None] + np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)[:-1]])


def border_start(rng: np.random.Generator, size_px: int, margin_px: float = 0.0) -> tuple[np.ndarray, float]:
    """A point on (or just outside) a random border and a heading pointing into the frame."""
    side = int(rng.integers(4))
    s = rng.uniform(0.05, 0.95) * size_px
    inward = rng.uniform(-0.9, 0.9)
    if side == 0:
        return np.array([-margin_px, s]), 0.0 + inward
    if side == 1:
        return np.array([size_px + margin_px, s]), np.pi + inward
    if side == 2:
        return np.array([s, -margin_px]), np.pi / 2 + inward
    return np.array([s, size_px + margin_px]), -np.pi / 2 + inward


def _distance_to_path(shape: tuple[int, int], points_px: np.ndarray, reach_px: float
                      ) -> tuple[np.ndarray, tuple[int, int]] | None:
    """Distance (px) of every pixel of the path's bounding box (grown by reach) to the path, and the box's
    top-left corner; None when the box misses the frame."""
    height, width = shape
    pts = np.asarray(points_px, float)
    lo = np.floor(pts.min(axis=0) - reach_px - 1).astype(int)
    hi = np.ceil(pts.max(axis=0) + reach_px + 2).astype(int)
    x0, y0 = max(0, lo[0]), max(0, lo[1])
    x1, y1 = min(width, hi[0]), min(height, hi[1])
    if x1 <= x0 or y1 <= y0:
        return None
    line = np.full((y1 - y0, x1 - x0), 255, np.uint8)
    cv2.polylines(line, [_fixed(pts - [x0, y0])], False, 0, 1, cv2.LINE_8, shift=_SHIFT)
    return cv2.distanceTransform(line, cv2.DIST_L2, 5), (x0, y0)


def add_shell_tube(att: np.ndarray, points_px: np.ndarray, outer_radius_px: float, wall_px: float,
                   density: float, lumen_density: float = 0.0) -> None:
    """A hollow tube seen side-on (silicone vessel of a phantom): the chord through the wall shell, so the
    edges are darker than the middle; `lumen_density` fills the lumen (contrast, water)."""
    found = _distance_to_path(att.shape, points_px, outer_radius_px)
    if found is None:
        return
    d, (x0, y0) = found
    d = np.minimum(d, np.float32(outer_radius_px + 1.0))  # an empty box reads as ~1e20
    r_out = float(outer_radius_px)
    r_in = max(0.0, r_out - float(wall_px))
    outer = np.sqrt(np.clip(r_out ** 2 - d * d, 0.0, None))
    inner = np.sqrt(np.clip(r_in ** 2 - d * d, 0.0, None))
    chord = density * (outer - inner) + lumen_density * inner
    att[y0:y0 + d.shape[0], x0:x0 + d.shape[1]] += (2.0 / max(1.0, r_out)) * chord.astype(np.float32)


def add_lumen(att: np.ndarray, points_px: np.ndarray, radius_px: float, density_per_px: float) -> None:
    """A filled lumen (contrast, water): `density_per_px` times the chord through it, in px."""
    found = _distance_to_path(att.shape, points_px, radius_px)
    if found is None:
        return
    d, (x0, y0) = found
    d = np.minimum(d, np.float32(radius_px + 1.0))
    chord = 2.0 * np.sqrt(np.clip(float(radius_px) ** 2 - d * d, 0.0, None))
    att[y0:y0 + d.shape[0], x0:x0 + d.shape[1]] += (float(density_per_px) * chord).astype(np.float32)


def add_line(att: np.ndarray, points_px: np.ndarray, width_px: float, attenuation: float,
             supersample: int = 2) -> None:
    """An anti-aliased dark line of sub-pixel to a few pixels width (`attenuation` at full coverage)."""
    pts = np.asarray(points_px, float)
    if len(pts) < 2:
        return
    height, width = att.shape
    reach = width_px + 2
    lo = np.floor(pts.min(axis=0) - reach).astype(int)
    hi = np.ceil(pts.max(axis=0) + reach).astype(int)
    x0, y0 = max(0, lo[0]), max(0, lo[1])
    x1, y1 = min(width, hi[0]), min(height, hi[1])
    if x1 <= x0 or y1 <= y0:
        return
    f = int(supersample)
    canvas = np.zeros(((y1 - y0) * f, (x1 - x0) * f), np.uint8)
    scaled = ((pts - [x0, y0]) * f)
    thickness = max(1, int(round(width_px * f)))
    cv2.polylines(canvas, [np.round((scaled - 0.5) * _ONE).astype(np.int32)], False, 255, thickness,
                  cv2.LINE_AA, shift=_SHIFT)
    patch = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    # A line thinner than one fine pixel still attenuates in proportion to its true width.
    coverage = min(1.0, width_px * f / thickness)
    att[y0:y1, x0:x1] += patch.astype(np.float32) * np.float32(attenuation * coverage / 255.0)


def dashed(points_px: np.ndarray, dash_px: float, gap_px: float, phase_px: float) -> list[np.ndarray]:
    """The visible pieces of a polyline (K, 2) shown in dashes: `dash_px` shown, `gap_px` hidden, repeating,
    the pattern shifted by `phase_px` along the line."""
    pts = np.asarray(points_px, float)
    arc = arc_lengths(pts)
    period = dash_px + gap_px
    pieces = []
    start = -(phase_px % period)
    while start < arc[-1]:
        lo, hi = max(0.0, start), min(arc[-1], start + dash_px)
        if hi - lo > 0.5:
            inner = (arc > lo) & (arc < hi)
            ends = np.column_stack([np.interp([lo, hi], arc, pts[:, 0]), np.interp([lo, hi], arc, pts[:, 1])])
            pieces.append(np.concatenate([ends[:1], pts[inner], ends[1:]]))
        start += period
    return pieces


def add_disc(att: np.ndarray, centre_px, radius_px: float, attenuation: float, ring: bool = False) -> None:
    """A bead, marker or electrode: a solid disc, or a ring (electrode snap) when `ring`."""
    height, width = att.shape
    r = float(radius_px)
    cx, cy = float(centre_px[0]), float(centre_px[1])
    x0, x1 = max(0, int(cx - r - 2)), min(width, int(cx + r + 3))
    y0, y1 = max(0, int(cy - r - 2)), min(height, int(cy + r + 3))
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
    d = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
    if ring:
        value = np.clip(1.0 - np.abs(d - 0.75 * r) / max(0.75, 0.25 * r), 0.0, 1.0)
    else:
        value = np.sqrt(np.clip(1.0 - (d / max(r, 0.5)) ** 2, 0.0, None))
    att[y0:y1, x0:x1] += np.float32(attenuation) * value


def add_edge(att: np.ndarray, point_px, normal_rad: float, step: float, ridge: float, ridge_px: float) -> None:
    """A straight edge across the frame (water tank, phantom box): a step in attenuation plus a thin dark
    ridge along it (the wall seen edge-on)."""
    height, width = att.shape
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
    s = (xx - float(point_px[0])) * np.cos(normal_rad) + (yy - float(point_px[1])) * np.sin(normal_rad)
    att += np.float32(step) * (s > 0)
    att += np.float32(ridge) * np.exp(-0.5 * (s / max(0.5, ridge_px)) ** 2)


def add_ruler(att: np.ndarray, start_px, angle_rad: float, length_px: float, tick_px: float,
              attenuation: float) -> None:
    """A radiopaque ruler: a thin bar with ticks every `tick_px`, longer every fifth."""
    direction = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    normal = np.array([-direction[1], direction[0]])
    start = np.asarray(start_px, float)
    add_line(att, np.stack([start, start + length_px * direction]), 1.5, attenuation)
    for i in range(int(length_px / tick_px) + 1):
        base = start + i * tick_px * direction
        tick = (3.0 if i % 5 else 6.0) * tick_px / 4.0
        add_line(att, np.stack([base, base + tick * normal]), 1.0, attenuation)


def add_screw(att: np.ndarray, centre_px, angle_rad: float, length_px: float, attenuation: float) -> None:
    """A metal screw seen side-on: a dark shank with a wider head."""
    direction = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    centre = np.asarray(centre_px, float)
    ends = np.stack([centre - 0.5 * length_px * direction, centre + 0.5 * length_px * direction])
    add_line(att, ends, max(2.0, 0.18 * length_px), attenuation)
    add_line(att, np.stack([ends[0] - 0.1 * length_px * direction, ends[0]]), max(3.0, 0.4 * length_px),
             attenuation)
