"""Point-to-centreline geometry shared by the scene builder, the environment, the expert and the tests.

A vessel lumen is modelled as the union of spheres swept along a centreline polyline with a linearly
interpolated radius. All functions work on arrays in one length unit (mm in the phantom).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.sim.anatomy.vessels import Vessel, VesselTree


@dataclass(frozen=True)
class Projection:
    """Nearest points of query points on one centreline polyline."""

    distance: np.ndarray  # (M,) distance from each point to the polyline
    arclength: np.ndarray  # (M,) arc length of the nearest point from the polyline start
    radius: np.ndarray  # (M,) lumen radius interpolated at the nearest point
    nearest: np.ndarray  # (M, 3) nearest points on the polyline


def cumulative_length(points: np.ndarray) -> np.ndarray:
    """(N, 3) polyline -> (N,) arc length from the first point."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def project_points(points: np.ndarray, centerline: np.ndarray, radius: np.ndarray) -> Projection:
    """Project points (M, 3) onto a polyline (N, 3) with radii (N,)."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    starts = centerline[:-1]  # (S, 3)
    seg = centerline[1:] - starts  # (S, 3)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)  # (S,)
    rel = points[:, None, :] - starts[None, :, :]  # (M, S, 3)
    t = np.clip(np.einsum("msk,sk->ms", rel, seg) / seg_len2, 0.0, 1.0)  # (M, S)
    closest = starts[None] + t[..., None] * seg[None]  # (M, S, 3)
    dist2 = np.einsum("msk,msk->ms", points[:, None] - closest, points[:, None] - closest)  # (M, S)
    best = np.argmin(dist2, axis=1)  # (M,)
    rows = np.arange(points.shape[0])
    tb = t[rows, best]
    cum = cumulative_length(centerline)
    arclength = cum[best] + tb * np.sqrt(seg_len2[best])
    rad = radius[best] * (1.0 - tb) + radius[best + 1] * tb
    return Projection(
        distance=np.sqrt(dist2[rows, best]), arclength=arclength, radius=rad, nearest=closest[rows, best]
    )


def extended_centerline(tree: VesselTree, vessel: Vessel) -> tuple[np.ndarray, np.ndarray]:
    """A branch's centreline extended back from its ostium to its parent's centreline (so the lumen test covers
    the whole junction); the aorta is returned unchanged. Returns (N', 3) points and (N',) radii."""
    if vessel.parent is None or vessel.parent not in tree.vessels:
        return vessel.centerline_mm, vessel.radius_mm
    parent = tree[vessel.parent]
    start = vessel.centerline_mm[0]
    direction = vessel.centerline_mm[1] - start
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    depth = project_points(start[None], parent.centerline_mm, parent.radius_mm)
    back = float(depth.distance[0]) + 1.0
    n_back = max(1, int(np.ceil(back / 2.0)))
    offsets = np.linspace(back, 0.0, n_back + 1)[:-1]  # far (inside the parent) to near the ostium
    extra = start[None] - offsets[:, None] * direction[None]
    points = np.concatenate([extra, vessel.centerline_mm], axis=0)
    radii = np.concatenate([np.full(len(extra), vessel.radius_mm[0]), vessel.radius_mm])
    return points, radii


def lumen_clearance(tree: VesselTree, points: np.ndarray) -> np.ndarray:
    """Signed clearance (M,) of points from the lumen surface of the whole tree: radius minus distance to the
    nearest centreline, maximised over vessels. Positive = inside the lumen, negative = outside."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    best = np.full(points.shape[0], -np.inf)
    for vessel in tree.vessels.values():
        line, radii = extended_centerline(tree, vessel)
        proj = project_points(points, line, radii)
        best = np.maximum(best, proj.radius - proj.distance)
    return best


def parallel_transport_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation-minimising frames along a polyline (N, 3): tangents, normals u, binormals v, each (N, 3)."""
    tangents = np.gradient(points, axis=0)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    u = np.zeros_like(points)
    seed = np.array([1.0, 0.0, 0.0]) if abs(tangents[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = seed - tangents[0] * (seed @ tangents[0])
    u[0] = first / np.linalg.norm(first)
    for i in range(1, len(points)):
        prev = u[i - 1] - tangents[i] * (u[i - 1] @ tangents[i])
        norm = np.linalg.norm(prev)
        if norm < 1e-9:  # tangent flipped; pick any perpendicular
            prev = np.cross(tangents[i], [0.0, 0.0, 1.0])
            norm = np.linalg.norm(prev)
        u[i] = prev / norm
    v = np.cross(tangents, u)
    return tangents, u, v


def resample_polyline(points: np.ndarray, values: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline (N, 3) and per-point values (N,) at a fixed arc-length spacing (end kept)."""
    cum = cumulative_length(points)
    total = cum[-1]
    count = max(2, int(round(total / spacing)) + 1)
    s = np.linspace(0.0, total, count)
    out = np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=1)
    return out, np.interp(s, cum, values)
