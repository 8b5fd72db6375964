"""Background anatomy for the simulated fluoroscope: an attenuation map per view (precomputed per anatomy).

Structures are placed in 3D relative to the vessel tree (spine behind and right of the descending aorta,
ribs wrapping the chest, clavicles above the arch, lungs, trachea, heart below the aortic root) and
projected with the view's cone-beam geometry, so AP and lateral backgrounds agree. Sizes and densities are
randomised per anatomy. Units: dimensionless attenuation (line integral of mu), where a contrast-filled
aorta is ~1 and the wire ~0.4; only differences matter (the renderer sets the dose at the mean background).
"""

from __future__ import annotations

import cv2
import numpy as np

from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro.projection import ViewGeometry

_AXES = np.eye(3)


def _axis_extent(view: ViewGeometry, semi_axes_mm: np.ndarray) -> tuple[float, float, float]:
    """Semi-axes of an axis-aligned ellipsoid along the view's u, v and beam directions (mm)."""
    a = np.asarray(semi_axes_mm, float)
    return tuple(float(np.sqrt(np.sum((np.asarray(ax) * a) ** 2))) for ax in (view.u_axis, view.v_axis,
                                                                               view.beam_axis))


def _rotation(angle_deg: float, axis) -> np.ndarray:
    """(3, 3) rotation by angle_deg about a unit axis (Rodrigues)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * kx + (1.0 - np.cos(a)) * (kx @ kx)


def _pixel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    c = np.arange(size, dtype=np.float32) + 0.5
    return c[None, :], c[:, None]  # x (1, W), y (H, 1)


def add_ellipsoid(att: np.ndarray, view: ViewGeometry, centre_mm, semi_axes_mm, density: float) -> None:
    """Add density * chord length / (2 * beam semi-axis) of an axis-aligned ellipsoid (peak = density)."""
    centre = np.asarray(centre_mm, float)
    su, sv, _ = _axis_extent(view, semi_axes_mm)
    (cx, cy), = view.project(centre[None])
    scale = view.mm_to_px_at(float(view.depth_mm(centre[None])[0]))
    x, y = _pixel_grid(view.size_px)
    rho2 = ((x - cx) / (su * scale)) ** 2 + ((y - cy) / (sv * scale)) ** 2
    att += density * np.sqrt(np.clip(1.0 - rho2, 0.0, None)).astype(np.float32)


def add_tube(att: np.ndarray, view: ViewGeometry, points_mm: np.ndarray, diameter_mm: float,
             density: float) -> None:
    """Add a bony tube (rib, clavicle) along a 3D polyline, drawn with its projected width."""
    pts = view.project(np.asarray(points_mm, float))
    if not np.isfinite(pts).all():
        return
    depth = float(np.mean(view.depth_mm(points_mm)))
    width_px = max(1, int(round(diameter_mm * view.mm_to_px_at(depth))))
    mask = np.zeros_like(att, dtype=np.uint8)
    cv2.polylines(mask, [np.round((pts - 0.5) * 16).astype(np.int32)], False, 255, width_px,
                  cv2.LINE_AA, shift=4)
    # Cortical look: denser rim, lighter marrow.
    inner = np.zeros_like(mask)
    if width_px >= 4:
        cv2.polylines(inner, [np.round((pts - 0.5) * 16).astype(np.int32)], False, 255,
                      max(1, int(width_px * 0.45)), cv2.LINE_AA, shift=4)
    att += (mask.astype(np.float32) - 0.35 * inner.astype(np.float32)) * (density / 255.0)


def add_box(att: np.ndarray, view: ViewGeometry, centre_mm, half_mm, density: float,
            rim: float = 0.3) -> None:
    """A vertebral body: the projected convex hull of a rounded box (superelliptic cross-section, bevelled
    end plates), denser end plates and cortex."""
    c = np.asarray(centre_mm, float)
    h = np.asarray(half_mm, float)
    phi = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    ring = np.stack([np.sign(np.cos(phi)) * np.abs(np.cos(phi)) ** 0.5,
                     np.sign(np.sin(phi)) * np.abs(np.sin(phi)) ** 0.5], axis=1)  # (16, 2)
    layers = []
    for z_frac, shrink in ((-1.0, 0.9), (-0.8, 1.0), (0.8, 1.0), (1.0, 0.9)):
        xy = c[:2] + ring * h[:2] * shrink
        layers.append(np.column_stack([xy, np.full(len(xy), c[2] + z_frac * h[2])]))
    px = view.project(np.vstack(layers))
    if not np.isfinite(px).all():
        return
    hull = cv2.convexHull(np.round((px - 0.5) * 16).astype(np.int32))
    mask = np.zeros_like(att, dtype=np.uint8)
    cv2.fillConvexPoly(mask, hull, 255, cv2.LINE_AA, shift=4)
    rim_mask = np.zeros_like(mask)
    thick = max(1, int(round(1.6 * view.mm_to_px_at(float(view.depth_mm(c[None])[0])))))
    cv2.polylines(rim_mask, [hull], True, 255, thick, cv2.LINE_AA, shift=4)
    att += (mask.astype(np.float32) + rim * rim_mask.astype(np.float32)) * (density / 255.0)


def smooth_noise(rng: np.random.Generator, size: int, cells: int, amplitude: float) -> np.ndarray:
    """(size, size) float32 band-limited noise: a cells x cells random grid, bicubically upsampled."""
    grid = rng.standard_normal((cells + 3, cells + 3)).astype(np.float32)
    big = cv2.resize(grid, (size + 3 * size // cells, size + 3 * size // cells), interpolation=cv2.INTER_CUBIC)
    off = (big.shape[0] - size) // 2
    out = big[off:off + size, off:off + size]
    return (amplitude * out / max(1e-6, float(out.std()))).astype(np.float32)


def tree_landmarks(tree: VesselTree) -> dict[str, np.ndarray]:
    """Reference points (mm): descending aorta, arch top, aortic root."""
    aorta = np.asarray(tree["aorta"].centerline_mm, float)
    top = aorta[int(np.argmax(aorta[:, 2]))]
    descending = aorta[: max(2, int(np.argmax(aorta[:, 2])))]
    low = descending[descending[:, 2] <= top[2] - 40.0]
    desc = np.median(low if len(low) else descending, axis=0)
    return {"descending": desc, "arch_top": top, "root": aorta[-1]}


def background_attenuation(tree: VesselTree, views: dict[str, ViewGeometry], seed: int) -> dict[str, np.ndarray]:
    """view name -> (H, W) float32 attenuation of the background anatomy for this anatomy seed."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5EED]))
    marks = tree_landmarks(tree)
    desc, top, root = marks["descending"], marks["arch_top"], marks["root"]
    # Spine: right of and behind the descending aorta.
    spine_x = desc[0] - rng.uniform(14.0, 24.0)
    spine_y = desc[1] + rng.uniform(24.0, 34.0)
    vert_half = np.array([rng.uniform(19.0, 25.0), rng.uniform(15.0, 19.0), rng.uniform(10.0, 12.5)])
    pitch = 2 * vert_half[2] + rng.uniform(5.0, 8.0)
    bone = rng.uniform(0.25, 0.45)
    z_levels = top[2] + rng.uniform(-pitch, 0) + pitch * np.arange(-7, 6)
    # Chest for the ribs: an ellipse around the spine.
    chest_a, chest_b = rng.uniform(120.0, 150.0), rng.uniform(85.0, 105.0)
    chest_y = spine_y + 25.0 - chest_b
    rib_drop = rng.uniform(70.0, 110.0)
    lung_density = -rng.uniform(0.6, 0.9)
    heart_density = rng.uniform(0.2, 0.35)
    # Sample every 3D structure once so both views show the same anatomy.
    ellipsoids: list[tuple[tuple, tuple, float]] = []  # (centre, semi-axes, density)
    for side in (-1.0, 1.0):  # lungs (air replaces tissue: less attenuation) beside the mediastinum
        ellipsoids.append(((spine_x + side * rng.uniform(70.0, 85.0), chest_y + 5.0, top[2] - 30.0),
                           (rng.uniform(50.0, 62.0), rng.uniform(65.0, 80.0), 130.0), lung_density))
    ellipsoids.append(((spine_x + rng.uniform(-4, 4), spine_y - 35.0, top[2] + 70.0), (9.0, 8.0, 75.0), -0.12))
    ellipsoids.append((tuple(root + np.array([20.0, -5.0, -rng.uniform(55.0, 70.0)])),
                       (rng.uniform(55.0, 70.0), 50.0, rng.uniform(50.0, 60.0)), heart_density))
    boxes = []
    for z in z_levels:  # vertebral bodies, pedicles, spinous processes
        boxes.append(((spine_x, spine_y, z), vert_half * rng.uniform(0.95, 1.05, size=3), bone))
        for side in (-1.0, 1.0):
            ellipsoids.append(((spine_x + side * vert_half[0] * 0.6, spine_y + vert_half[1] + 6, z + 4),
                               (4.5, 8.0, 6.5), 0.5 * bone))
        ellipsoids.append(((spine_x, spine_y + vert_half[1] + 28.0, z - 8.0), (4.0, 14.0, 8.0), 0.4 * bone))
    tubes = []  # (points, diameter, density)
    theta_end = rng.uniform(2.45, 2.75)
    theta = np.linspace(0.05, theta_end, 48)
    for z in z_levels:  # ribs leave their vertebra posteriorly, rise a little, then wrap forward and down
        for side in (-1.0, 1.0):
            drop = rib_drop * rng.uniform(0.85, 1.15)
            pts = np.stack([
                spine_x + side * (20.0 + chest_a * np.sin(theta)),
                chest_y + chest_b * np.cos(theta),
                z + rng.uniform(-3.0, 3.0) + 14.0 * np.sin(np.minimum(theta, 1.0) * np.pi / 2)
                - drop * (theta / theta_end) ** 1.6,
            ], axis=1)
            tubes.append((pts, rng.uniform(8.0, 11.0), rng.uniform(0.1, 0.2)))
    s = np.linspace(0.0, 1.0, 20)[:, None]
    for side in (-1.0, 1.0):  # clavicles above the arch
        start = np.array([spine_x + side * 25.0, chest_y - chest_b + 20.0, top[2] + 70.0])
        end = np.array([spine_x + side * 150.0, chest_y - 20.0, top[2] + 95.0])
        tubes.append((start + s * (end - start), 12.0, 0.3))

    # Tilt the rib cage a little (patient posture), about the spine at the arch level.
    pivot = np.array([spine_x, spine_y, top[2]])
    tilt = _rotation(rng.uniform(-6.0, 6.0), (0.0, 1.0, 0.0)) @ _rotation(rng.uniform(-5.0, 5.0), (1.0, 0.0, 0.0))
    tubes = [((pts - pivot) @ tilt.T + pivot, d, rho) for pts, d, rho in tubes]
    trabecular = rng.uniform(0.1, 0.2)

    out = {}
    for name, view in views.items():
        size = view.size_px
        att = np.zeros((size, size), np.float32)
        # Soft tissue: a gentle gradient plus low-frequency variation.
        x, y = _pixel_grid(size)
        g = rng.uniform(-0.15, 0.15, size=2)
        att += (g[0] * (x / size - 0.5) + g[1] * (y / size - 0.5)).astype(np.float32)
        att += smooth_noise(rng, size, 5, 0.05)
        for centre, axes, density in ellipsoids:
            add_ellipsoid(att, view, centre, axes, density)
        bone = np.zeros_like(att)
        for centre, half, density in boxes:
            add_box(bone, view, centre, half, density)
        # Trabecular texture inside the vertebral bodies.
        bone *= 1.0 + smooth_noise(rng, size, max(12, size // 6), trabecular)
        att += bone
        for pts, diameter, density in tubes:
            add_tube(att, view, pts, diameter, density)
        blur = 0.9 * view.mm_to_px_at(view.source_to_isocentre_mm)
        att = cv2.GaussianBlur(att, (0, 0), blur)
        att += smooth_noise(rng, size, max(8, size // 10), 0.012)  # fine texture
        out[name] = att
    return out
