"""Contrast path length through the vessel lumen, per view (precomputed once per anatomy).

The lumen is the union of spheres swept along each centreline (radius interpolated). It is sampled as a
"depth inside" field on a voxel grid, f(x) = max_i (r_i - |x - c_i|) (positive inside, ~ signed distance
near the wall), and each pixel ray is marched through it: path length = sum over samples of the sample's
inside fraction clip(f / h + 1/2, 0, 1) times the step length h.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from common.polyline import arc_lengths
from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro.projection import ViewGeometry


@dataclass(frozen=True)
class LumenVolume:
    origin_mm: np.ndarray  # (3,) centre of voxel (0, 0, 0)
    voxel_mm: float
    depth_inside_mm: np.ndarray  # (X, Y, Z) float32, r - distance to the nearest centreline sample
    samples_mm: np.ndarray  # (M, 3) centreline samples used
    sample_radius_mm: np.ndarray  # (M,)

    @property
    def box_mm(self) -> tuple[np.ndarray, np.ndarray]:
        shape = np.asarray(self.depth_inside_mm.shape)
        return self.origin_mm, self.origin_mm + (shape - 1) * self.voxel_mm


def resample_tree(tree: VesselTree, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """All centrelines resampled to <= spacing_mm: points (M, 3), radii (M,)."""
    points, radii = [], []
    for name, vessel in tree.vessels.items():
        c = np.asarray(vessel.centerline_mm, float)
        r = np.asarray(vessel.radius_mm, float).reshape(-1)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2 or len(r) != len(c):
            raise ValueError(
                f"vessel {name!r}: need centerline_mm (N>=2, 3) and radius_mm (N,), "
                f"got {c.shape} and {r.shape}"
            )
        if not (np.isfinite(c).all() and np.isfinite(r).all() and (r > 0).all()):
            raise ValueError(f"vessel {name!r}: centreline and radii must be finite, radii > 0")
        arc = arc_lengths(c)
        s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / spacing_mm)) + 1))
        points.append(np.stack([np.interp(s, arc, c[:, i]) for i in range(3)], axis=1))
        radii.append(np.interp(s, arc, r))
    return np.vstack(points), np.concatenate(radii)


def build_lumen_volume(
    tree: VesselTree,
    *,
    voxel_mm: float = 1.0,
    margin_mm: float = 3.0,
    region_min_mm: np.ndarray | None = None,
    region_max_mm: np.ndarray | None = None,
) -> LumenVolume:
    """Voxelise the lumen of `tree` inside the optional region box (mm)."""
    samples, radii = resample_tree(tree, spacing_mm=voxel_mm)
    lo = (samples - radii[:, None]).min(axis=0) - margin_mm
    hi = (samples + radii[:, None]).max(axis=0) + margin_mm
    if region_min_mm is not None:
        lo = np.maximum(lo, np.asarray(region_min_mm, float))
    if region_max_mm is not None:
        hi = np.minimum(hi, np.asarray(region_max_mm, float))
    keep = ((samples + radii[:, None] + margin_mm >= lo) & (samples - radii[:, None] - margin_mm <= hi)).all(1)
    samples, radii = samples[keep], radii[keep]
    shape = np.maximum(2, np.ceil((hi - lo) / voxel_mm).astype(int) + 1)
    field = np.full(tuple(shape), -margin_mm, dtype=np.float32)
    axes = [lo[i] + voxel_mm * np.arange(shape[i]) for i in range(3)]
    for c, r in zip(samples, radii, strict=True):
        reach = r + margin_mm
        i0 = np.maximum(0, np.floor((c - reach - lo) / voxel_mm).astype(int))
        i1 = np.minimum(shape, np.ceil((c + reach - lo) / voxel_mm).astype(int) + 1)
        if (i1 <= i0).any():
            continue
        dx = (axes[0][i0[0]:i1[0]] - c[0])[:, None, None]
        dy = (axes[1][i0[1]:i1[1]] - c[1])[None, :, None]
        dz = (axes[2][i0[2]:i1[2]] - c[2])[None, None, :]
        inside = (r - np.sqrt(dx * dx + dy * dy + dz * dz)).astype(np.float32)
        block = field[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        np.maximum(block, inside, out=block)
    return LumenVolume(lo, float(voxel_mm), field, samples, radii)


def lumen_footprint(volume: LumenVolume, view: ViewGeometry, *, pad_px: float = 2.0) -> np.ndarray:
    """(H, W) bool: pixels whose ray may pass through the lumen (projected spheres, padded)."""
    size = view.size_px
    mask = np.zeros((size, size), np.uint8)
    px = view.project(volume.samples_mm)  # (M, 2)
    scale = np.array([view.mm_to_px_at(d) for d in view.depth_mm(volume.samples_mm)])
    rad = volume.sample_radius_mm * scale + pad_px
    for (x, y), r in zip(px, rad, strict=True):
        if not np.isfinite(x) or x < -r or y < -r or x > size + r or y > size + r:
            continue
        cv2.circle(mask, (int(round(x - 0.5)), int(round(y - 0.5))), int(np.ceil(r)), 1, -1)
    return mask.astype(bool)


def path_length_map(volume: LumenVolume, view: ViewGeometry, *, step_mm: float = 0.5,
                    chunk_rays: int = 2048) -> np.ndarray:
    """(H, W) float32: length (mm) of each pixel-centre ray inside the lumen."""
    size = view.size_px
    out = np.zeros((size, size), np.float32)
    mask = lumen_footprint(volume, view)
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return out
    lo, hi = volume.box_mm
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    depth = view.depth_mm(corners)
    w = np.arange(depth.min() - step_mm, depth.max() + step_mm, step_mm)  # (S,) depths along the axis
    source = view.source_mm
    for start in range(0, len(rows), chunk_rays):
        r, c = rows[start:start + chunk_rays], cols[start:start + chunk_rays]
        dirs = view.pixel_rays(np.stack([c + 0.5, r + 0.5], axis=1))  # (R, 3), axis component 1
        step_len = step_mm * np.linalg.norm(dirs, axis=1)  # (R,)
        pts = source[None, None, :] + w[None, :, None] * dirs[:, None, :]  # (R, S, 3)
        idx = ((pts - volume.origin_mm) / volume.voxel_mm).reshape(-1, 3).T  # (3, R*S)
        f = ndimage.map_coordinates(volume.depth_inside_mm, idx, order=1, mode="constant", cval=-10.0)
        f = f.reshape(len(r), len(w))
        frac = np.clip(f / step_len[:, None] + 0.5, 0.0, 1.0)
        out[r, c] = (frac.sum(axis=1) * step_len).astype(np.float32)
    return out
