"""Polylines in frame pixels: lengths, points spread along them, the part of a curve inside the image."""

from __future__ import annotations

import numpy as np


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """(N,) distance along the polyline (N, D) from its first point to each point (2-D frame pixels or 3-D mm;
    a flat (2N,) array or cv2's (N, 1, 2) read as (N, 2))."""
    points = np.asarray(points, dtype=np.float64)
    points = points.reshape(-1, points.shape[-1] if points.ndim >= 2 else 2)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def points_at_fractions(points: np.ndarray, fractions) -> np.ndarray:
    """(K, 2) the points at these fractions (0 = first point, 1 = last) of the polyline's length."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    cum = arc_lengths(points)
    if cum[-1] <= 0:  # one point, or all at one place
        return np.repeat(points[:1], len(fractions), axis=0)
    s = np.asarray(fractions, dtype=np.float64) * cum[-1]
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def resample_even(points: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) points spread evenly by arc length over the whole polyline, its ends included."""
    return points_at_fractions(points, np.linspace(0.0, 1.0, count))


def cut_polyline_to_image(points_px: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """Tip-first polyline (K, 2) -> the part from the tip up to where it first leaves [0, W] x [0, H]
    (the exit point is interpolated on the border). If the tip itself is outside (or NaN), returns (0, 2)."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    width, height = size_px
    if len(pts) == 0:
        return np.zeros((0, 2))
    inside = (
        np.isfinite(pts).all(axis=1)
        & (pts[:, 0] >= 0) & (pts[:, 0] <= width) & (pts[:, 1] >= 0) & (pts[:, 1] <= height)
    )
    if not inside[0]:
        return np.zeros((0, 2))
    outside = np.flatnonzero(~inside)
    if len(outside) == 0:
        return pts.copy()
    k = int(outside[0])  # first point outside; pts[k-1] is inside
    a, b = pts[k - 1], pts[k]
    if not np.isfinite(b).all():
        return pts[:k].copy()
    # Largest s in [0, 1] with a + s (b - a) inside the box.
    s = 1.0
    d = b - a
    for axis, limit in ((0, width), (1, height)):
        if d[axis] > 0 and b[axis] > limit:
            s = min(s, (limit - a[axis]) / d[axis])
        elif d[axis] < 0 and b[axis] < 0:
            s = min(s, (0.0 - a[axis]) / d[axis])
    exit_point = a + max(0.0, s) * d
    exit_point[0] = min(max(exit_point[0], 0.0), float(width))
    exit_point[1] = min(max(exit_point[1], 0.0), float(height))
    return np.vstack([pts[:k], exit_point[None, :]])
