"""What the realistic renderer draws per episode and view: a random C-arm pose, a silicone-phantom scene and the
thin-line distractors (hardware/sim/fluoro/realistic.py puts them together)."""

from __future__ import annotations

import cv2
import numpy as np

from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro import layers2d
from hardware.sim.fluoro.projection import ViewGeometry, make_view
from hardware.sim.fluoro.realism_config import Range, RealismConfig


def uniform(rng: np.random.Generator, pair: Range) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def count(rng: np.random.Generator, pair: tuple[int, int]) -> int:
    return int(rng.integers(pair[0], pair[1] + 1))


def _rotate(vectors: np.ndarray, axis, angle_deg: float) -> np.ndarray:
    """Rotate row vectors about a unit `axis` (Rodrigues)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(angle_deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx
    return vectors @ r.T


def posed_view(name: str, isocentre_mm: np.ndarray, size_px: int, rng: np.random.Generator,
               config: RealismConfig) -> ViewGeometry:
    """The preset view `name` turned by a random C-arm pose (angulation, roll, mirror, zoom, pan)."""
    base = make_view(name, isocentre_mm, size_px)
    axes = np.array([base.beam_axis, base.u_axis, base.v_axis], float)  # (3, 3) rows: beam, u, v
    axes = _rotate(axes, (0.0, 0.0, 1.0), rng.uniform(-config.angulation_deg, config.angulation_deg))
    axes = _rotate(axes, axes[1], rng.uniform(-config.angulation_deg, config.angulation_deg))
    roll = uniform(rng, config.roll_deg)
    beam, u, v = axes
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    u, v = c * u + s * v, -s * u + c * v
    if rng.random() < config.mirror_probability:
        u = -u
    pan = rng.uniform(-config.pan_mm, config.pan_mm, size=2)
    iso = np.asarray(isocentre_mm, float) + pan[0] * u + pan[1] * v
    return ViewGeometry(name, tuple(iso), tuple(beam), tuple(u), tuple(v), int(size_px),
                        base.source_to_isocentre_mm, base.source_to_detector_mm,
                        base.detector_fov_mm / uniform(rng, config.zoom))


def projected_vessels(tree: VesselTree, view: ViewGeometry) -> list[tuple[np.ndarray, float]]:
    """Each vessel of the tree in `view`: its projected centreline (N, 2) px and its median lumen radius in px
    (at the vessel's mean depth); vessels that do not project to a finite polyline are left out."""
    out = []
    for vessel in tree.vessels.values():
        centreline = np.asarray(vessel.centerline_mm, float)
        pts = view.project(centreline)
        if np.isfinite(pts).all() and len(pts) >= 2:
            depth = float(np.mean(view.depth_mm(centreline)))
            out.append((pts, float(np.median(vessel.radius_mm)) * view.mm_to_px_at(depth)))
    return out


def phantom_layers(att: np.ndarray, tree: VesselTree, view: ViewGeometry, rng: np.random.Generator,
                    config: RealismConfig) -> np.ndarray:
    """Silicone phantom: the vessel tree as hollow tubes, more tubes, tank edges, screws, a ruler.
    Returns the lumen-only map (for contrast or water inside the vessel tree)."""
    size = view.size_px
    lumen = np.zeros_like(att)
    wall = uniform(rng, config.phantom_wall_fraction)
    density = uniform(rng, config.phantom_density)
    water = density * uniform(rng, config.phantom_water) if config.phantom_water[1] > 0 else 0.0  # no draw: old seeds keep their frames
    for pts, radius_px in projected_vessels(tree, view):
        # The wall outside the lumen: outer radius = lumen radius / (1 - wall fraction).
        outer = radius_px / max(0.5, 1.0 - wall)
        layers2d.add_shell_tube(att, pts, outer, outer - radius_px, density, lumen_density=water)
        layers2d.add_lumen(lumen, pts, radius_px, 1.0)
    for _ in range(count(rng, config.phantom_tubes)):
        start, heading = layers2d.border_start(rng, size, margin_px=20)
        diameter = float(np.exp(rng.uniform(*np.log(config.phantom_tube_diameter_px))))
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.4, 1.6) * size, 1.0 / (3 * size),
                                    step_px=max(2.0, size / 200))
        layers2d.add_shell_tube(att, path, 0.5 * diameter, 0.5 * diameter * uniform(rng, config.phantom_wall_fraction),
                                density * rng.uniform(0.6, 1.4), lumen_density=rng.uniform(0.0, 0.15))
    for _ in range(count(rng, config.tank_edges)):
        layers2d.add_edge(att, rng.uniform(0.05, 0.95, size=2) * size, rng.uniform(0, 2 * np.pi),
                          rng.uniform(-0.3, 0.4), rng.uniform(0.0, 0.5), rng.uniform(1.0, 5.0) * size / 1024)
    for _ in range(count(rng, config.screws)):
        layers2d.add_screw(att, rng.uniform(0.1, 0.9, size=2) * size, rng.uniform(0, 2 * np.pi),
                           rng.uniform(20, 60) * size / 1024, rng.uniform(1.0, 3.0))
    if rng.random() < config.ruler_probability:
        layers2d.add_ruler(att, rng.uniform(0.05, 0.5, size=2) * size, rng.uniform(0, 2 * np.pi),
                           rng.uniform(0.3, 0.8) * size, rng.uniform(10, 25) * size / 1024, rng.uniform(0.5, 1.5))
    return lumen


def distractors(att: np.ndarray, scene: str, rng: np.random.Generator, config: RealismConfig) -> None:
    """Thin dark lines and dots that are not the guidewire."""
    size = att.shape[0]
    k = size / 1024
    for _ in range(count(rng, config.catheters)):
        start, heading = layers2d.border_start(rng, size, margin_px=10)
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.3, 1.0) * size, 1.0 / (2 * size), 3.0 * k)
        radius = rng.uniform(2.0, 5.0) * k
        layers2d.add_shell_tube(att, path, radius, radius * rng.uniform(0.3, 0.7), rng.uniform(0.3, 1.0),
                                lumen_density=rng.uniform(0.0, 0.3))
    for _ in range(count(rng, config.leads)):
        start, heading = layers2d.border_start(rng, size, margin_px=10)
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.3, 1.2) * size, 1.0 / size, 3.0 * k)
        layers2d.add_line(att, path, rng.uniform(1.0, 4.0) * k, uniform(rng, config.wire_attenuation))
    for _ in range(count(rng, config.electrodes)):
        centre = rng.uniform(0.05, 0.95, size=2) * size
        layers2d.add_disc(att, centre, rng.uniform(10, 28) * k, rng.uniform(0.2, 0.8), ring=True)
        layers2d.add_disc(att, centre, rng.uniform(2, 5) * k, rng.uniform(0.5, 1.5))
    if scene == "patient":
        for _ in range(count(rng, config.sternal_wires)):
            centre = np.array([0.5, 0.5]) * size + rng.normal(0, 0.15, size=2) * size
            t = np.linspace(0, 2 * np.pi * rng.uniform(1.5, 3.0), 60)
            loop = centre + np.stack([rng.uniform(15, 35) * np.cos(t), rng.uniform(4, 10) * np.sin(3 * t)], 1) * k
            layers2d.add_line(att, loop, rng.uniform(1.5, 3.5) * k, rng.uniform(0.5, 1.5))
    if rng.random() < config.beads_probability:
        pitch = rng.uniform(30, 80) * k
        origin = rng.uniform(0, pitch, size=2)
        radius = rng.uniform(2.0, 6.0) * k
        value = rng.uniform(0.3, 1.5)
        for gx in np.arange(origin[0], size, pitch):
            for gy in np.arange(origin[1], size, pitch):
                layers2d.add_disc(att, (gx, gy), radius, value)
    for _ in range(count(rng, config.markers)):
        layers2d.add_disc(att, rng.uniform(0.05, 0.95, size=2) * size, rng.uniform(1.5, 5.0) * k,
                          rng.uniform(0.4, 1.5))


def inpainted_strips(size: int, rng: np.random.Generator, config: RealismConfig) -> np.ndarray:
    """Where burned-in lines were removed from an exported frame: (S, S) uint8, 255 on the strips to refill."""
    mask = np.zeros((size, size), np.uint8)
    for _ in range(count(rng, config.inpainted_strips)):
        centre = rng.uniform(0.15, 0.85, size=2) * size
        angle = np.radians(rng.uniform(-config.inpainted_angle_deg, config.inpainted_angle_deg))
        direction = 2 * size * np.array([np.cos(angle), np.sin(angle)])
        width = max(1, int(round(uniform(rng, config.inpainted_strip_px) * size / 1024)))
        a, b = (tuple(int(v) for v in np.round(centre + sign * direction)) for sign in (-1, 1))
        cv2.line(mask, a, b, 255, width, cv2.LINE_8)
    return mask


def burned_in_overlay(size: int, rng: np.random.Generator, config: RealismConfig) -> tuple[np.ndarray, np.ndarray]:
    """Display graphics burned into an exported frame: (brightness floor, speck gain), both (S, S) float32 on
    the displayed gray values: straight bright lines across the frame (calipers, epipolar or reference lines,
    some doubled), dark specks along them (where an overlay was erased), and a few lines of text."""
    k = size / 1024
    bright = np.zeros((size, size), np.float32)
    specks = np.ones((size, size), np.float32)
    for _ in range(count(rng, config.overlay_lines)):
        centre = rng.uniform(0.2, 0.8, size=2) * size
        angle = rng.uniform(0, np.pi)
        direction = np.array([np.cos(angle), np.sin(angle)])
        ends = [centre - 2 * size * direction, centre + 2 * size * direction]
        width = max(1, int(round(uniform(rng, config.overlay_line_px) * k)))
        level = float(rng.uniform(0.75, 1.0))
        offsets = [0.0] if rng.random() < 0.6 else [-1.0, 1.0]
        normal = np.array([-direction[1], direction[0]]) * rng.uniform(3, 8) * k
        for off in offsets:
            a, b = (np.round(e + off * normal).astype(int) for e in ends)
            cv2.line(bright, tuple(int(v) for v in a), tuple(int(v) for v in b), level, width, cv2.LINE_AA)
        for t in rng.uniform(-0.7, 0.7, size=int(rng.integers(0, 40))) * size:
            x, y = np.round(centre + t * direction).astype(int)
            cv2.circle(specks, (int(x), int(y)), max(1, int(rng.uniform(1, 4) * k)), float(rng.uniform(0.3, 0.8)), -1)
    lines = int(rng.integers(0, 4))
    if lines:
        text_layer = np.zeros((size, size), np.uint8)  # cv2 draws text on 8-bit images only
        for _ in range(lines):
            text = "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVXZ0123456789:./- "), size=int(rng.integers(4, 14))))
            origin = (int(rng.uniform(0.02, 0.6) * size), int(rng.uniform(0.04, 0.98) * size))
            cv2.putText(text_layer, text, origin, cv2.FONT_HERSHEY_SIMPLEX, rng.uniform(0.6, 1.4) * k * 1.5,
                        int(rng.integers(200, 256)), max(1, int(round(2 * k))), cv2.LINE_AA)
        np.maximum(bright, text_layer.astype(np.float32) / 255.0, out=bright)
    return bright, specks
