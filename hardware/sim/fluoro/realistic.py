"""Frames that cover real fluoroscopy: the simulator's wire in randomised views, phantoms, distractors and
imaging chains (`splineformer simulate --realism CONFIG`).

The first renderer (renderer.py) draws every frame the same way: AP or lateral view, the wire entering from
the bottom, a patient-like background. Real frames differ (docs/design.md §8, "Real frames"): the wire enters
from any border, 1-5 px wide at 1024 and often faint, over overlapping silicone tubes in a phantom, inside a
round detector field, beside other thin dark lines. This renderer draws, per episode and view:

- a **view pose**: C-arm angulation (LAO/RAO, cranial/caudal), detector roll about the beam (any angle),
  a mirrored read-out, zoom (field of view) and table pan; all exact 3-D geometry, so the ground truth is the
  projected wire, cut where it leaves the visible field;
- a **scene**: "phantom" (the vessel tree as hollow silicone tubes, more tubes of many widths, tank and box
  edges, screws, a ruler) or "patient" (spine, ribs, heart, lungs, diaphragm from background.py, contrast in
  the lumen at times);
- **distractors**: catheters and sheaths, ECG leads and electrodes, sternal wires, markers, calibration beads;
- **imaging**: dose (quantum noise), electronic noise, blur, display window and gamma, vignetting, a round
  detector field with black outside, 8/12/16-bit output, JPEG compression.

Frames are rendered at `render_size_px` (1024, the size of a real capture) and reduced to the dataset size
with the same area filter the shape model's preprocessing uses. A share of frames has no wire at all (the
shape model must learn to say so). Every knob is a field of RealismConfig, loadable from JSON.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro import layers2d
from hardware.sim.fluoro.background import background_attenuation
from hardware.sim.fluoro.projection import VIEW_NAMES, ViewGeometry, arch_isocentre_mm, make_view
from hardware.sim.fluoro.renderer import RenderedView

Range = tuple[float, float]


@dataclass(frozen=True)
class RealismConfig:
    """Every randomised setting of the realistic renderer; (lo, hi) pairs are uniform ranges.

    Sizes are in pixels of a `render_size_px` frame unless named otherwise."""

    render_size_px: int = 1024  # frames are drawn at this size, then area-reduced to the dataset size
    # View pose (per episode and view).
    angulation_deg: float = 25.0  # LAO/RAO and cranial/caudal tilt, uniform in +-this
    roll_deg: Range = (0.0, 360.0)  # detector rotation about the beam
    mirror_probability: float = 0.5  # read-out mirrored left-right
    zoom: Range = (0.8, 1.6)  # field of view = 220 mm / zoom at the detector
    pan_mm: float = 35.0  # isocentre moved up to this far across the beam
    # Scene.
    phantom_probability: float = 0.6  # else a patient background
    phantom_tubes: tuple[int, int] = (3, 14)  # extra silicone tubes besides the vessel tree
    phantom_tube_diameter_px: Range = (14.0, 150.0)
    phantom_wall_fraction: Range = (0.06, 0.2)  # wall thickness / radius
    phantom_density: Range = (0.04, 0.25)  # attenuation of a wall chord one radius long
    tank_edges: tuple[int, int] = (0, 3)  # straight water-tank / box edges
    screws: tuple[int, int] = (0, 3)
    ruler_probability: float = 0.25
    contrast_probability: float = 0.3  # lumen filled with contrast (patient) or water/contrast (phantom)
    # Distractors (both scenes).
    catheters: tuple[int, int] = (0, 2)  # catheters and sheaths: tubes 4-10 px wide
    leads: tuple[int, int] = (0, 3)  # ECG leads: thin lines like the wire, from the border
    electrodes: tuple[int, int] = (0, 3)
    sternal_wires: tuple[int, int] = (0, 3)  # patient scenes only
    beads_probability: float = 0.15  # a grid of calibration beads
    markers: tuple[int, int] = (0, 4)  # small radiopaque dots
    # Guidewire.
    wire_width_px: Range = (1.0, 5.0)
    wire_attenuation: Range = (0.08, 0.5)  # faint .. strong (line integral at full coverage)
    tip_ratio: Range = (1.0, 2.2)  # radiopaque tip / shaft attenuation
    tip_opaque_mm: float = 30.0
    no_wire_probability: float = 0.12  # frames drawn without the wire (ground truth: no wire)
    # Imaging chain (per episode, jittered per frame).
    dose_photons: Range = (80.0, 2500.0)  # mean photons per pixel of a 1024 frame (log-uniform)
    electronic_sigma: Range = (0.5, 6.0)
    blur_px: Range = (0.4, 2.2)
    gamma: Range = (0.65, 1.5)
    window_low_pct: Range = (0.0, 3.0)  # display window: these percentiles of the frame -> black / white
    window_high_pct: Range = (97.0, 100.0)
    vignette: Range = (0.0, 0.45)
    circle_probability: float = 0.7  # a round detector field, black outside
    circle_radius: Range = (0.44, 0.56)  # radius / frame side
    bit_depths: tuple[int, ...] = (8, 8, 12, 16)  # drawn uniformly; 12-bit values are stored << 4 in uint16
    jpeg_probability: float = 0.25  # 8-bit frames only
    jpeg_quality: tuple[int, int] = (40, 95)

    def __post_init__(self) -> None:
        if not 64 <= self.render_size_px <= 2048:
            raise ValueError(f"realism: render_size_px must be in [64, 2048], got {self.render_size_px}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_probability") and not 0.0 <= value <= 1.0:
                raise ValueError(f"realism: {f.name} must be in [0, 1], got {value}")
            if isinstance(value, tuple) and len(value) == 2 and f.name != "bit_depths" and value[0] > value[1]:
                raise ValueError(f"realism: {f.name} range is reversed: {list(value)}")
        bad = [b for b in self.bit_depths if b not in (8, 12, 16)]
        if not self.bit_depths or bad:
            raise ValueError(f"realism: bit_depths must be drawn from 8, 12, 16, got {list(self.bit_depths)}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "realism config") -> RealismConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(names)})")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from error

    @classmethod
    def load(cls, path: str | Path) -> RealismConfig:
        """A JSON file holding any subset of the fields; "default" gives the defaults."""
        if str(path) == "default":
            return cls()
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"realism config {p}: no such file") from None
        except json.JSONDecodeError as error:
            raise ValueError(f"realism config {p}: not valid JSON ({error})") from None
        if not isinstance(data, dict):
            raise ValueError(f"realism config {p}: expected a JSON object of settings")
        return cls.from_dict(data, where=f"realism config {p}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _uniform(rng: np.random.Generator, pair: Range) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def _count(rng: np.random.Generator, pair: tuple[int, int]) -> int:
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
    roll = _uniform(rng, config.roll_deg)
    beam, u, v = axes
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    u, v = c * u + s * v, -s * u + c * v
    if rng.random() < config.mirror_probability:
        u = -u
    pan = rng.uniform(-config.pan_mm, config.pan_mm, size=2)
    iso = np.asarray(isocentre_mm, float) + pan[0] * u + pan[1] * v
    return ViewGeometry(name, tuple(iso), tuple(beam), tuple(u), tuple(v), int(size_px),
                        base.source_to_isocentre_mm, base.source_to_detector_mm,
                        base.detector_fov_mm / _uniform(rng, config.zoom))


@dataclass
class _ViewScene:
    view: ViewGeometry
    scene: str  # "phantom" | "patient"
    attenuation: np.ndarray  # (S, S) float32 everything but the wire
    lumen: np.ndarray | None  # (S, S) float32 contrast attenuation (added when the episode has contrast)
    circle: tuple[float, float, float] | None  # (cx, cy, r) px of the detector field
    imaging: dict = field(default_factory=dict)
    field_gain: np.ndarray | None = None  # (S, S) float32 vignetting x soft-edged detector field
    inside_sample: tuple | None = None  # indices of ~20k pixels inside the detector field (display window)
    median_attenuation: float = 0.0


def _phantom_layers(att: np.ndarray, tree: VesselTree, view: ViewGeometry, rng: np.random.Generator,
                    config: RealismConfig) -> np.ndarray:
    """Silicone phantom: the vessel tree as hollow tubes, more tubes, tank edges, screws, a ruler.
    Returns the lumen-only map (for contrast or water inside the vessel tree)."""
    size = view.size_px
    lumen = np.zeros_like(att)
    wall = _uniform(rng, config.phantom_wall_fraction)
    density = _uniform(rng, config.phantom_density)
    for vessel in tree.vessels.values():
        pts = view.project(np.asarray(vessel.centerline_mm, float))
        if not np.isfinite(pts).all() or len(pts) < 2:
            continue
        depth = float(np.mean(view.depth_mm(np.asarray(vessel.centerline_mm, float))))
        radius_px = float(np.median(vessel.radius_mm)) * view.mm_to_px_at(depth)
        # The wall outside the lumen: outer radius = lumen radius / (1 - wall fraction).
        outer = radius_px / max(0.5, 1.0 - wall)
        layers2d.add_shell_tube(att, pts, outer, outer - radius_px, density)
        layers2d.add_shell_tube(lumen, pts, radius_px, radius_px, 0.0, lumen_density=1.0)
    for _ in range(_count(rng, config.phantom_tubes)):
        start, heading = layers2d.border_start(rng, size, margin_px=20)
        diameter = float(np.exp(rng.uniform(*np.log(config.phantom_tube_diameter_px))))
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.4, 1.6) * size, 1.0 / (3 * size),
                                    step_px=max(2.0, size / 200))
        layers2d.add_shell_tube(att, path, 0.5 * diameter, 0.5 * diameter * _uniform(rng, config.phantom_wall_fraction),
                                density * rng.uniform(0.6, 1.4), lumen_density=rng.uniform(0.0, 0.15))
    for _ in range(_count(rng, config.tank_edges)):
        layers2d.add_edge(att, rng.uniform(0.05, 0.95, size=2) * size, rng.uniform(0, 2 * np.pi),
                          rng.uniform(-0.3, 0.4), rng.uniform(0.0, 0.5), rng.uniform(1.0, 5.0) * size / 1024)
    for _ in range(_count(rng, config.screws)):
        layers2d.add_screw(att, rng.uniform(0.1, 0.9, size=2) * size, rng.uniform(0, 2 * np.pi),
                           rng.uniform(20, 60) * size / 1024, rng.uniform(1.0, 3.0))
    if rng.random() < config.ruler_probability:
        layers2d.add_ruler(att, rng.uniform(0.05, 0.5, size=2) * size, rng.uniform(0, 2 * np.pi),
                           rng.uniform(0.3, 0.8) * size, rng.uniform(10, 25) * size / 1024, rng.uniform(0.5, 1.5))
    return lumen


def _distractors(att: np.ndarray, scene: str, rng: np.random.Generator, config: RealismConfig) -> None:
    """Thin dark lines and dots that are not the guidewire."""
    size = att.shape[0]
    k = size / 1024
    for _ in range(_count(rng, config.catheters)):
        start, heading = layers2d.border_start(rng, size, margin_px=10)
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.3, 1.0) * size, 1.0 / (2 * size), 3.0 * k)
        radius = rng.uniform(2.0, 5.0) * k
        layers2d.add_shell_tube(att, path, radius, radius * rng.uniform(0.3, 0.7), rng.uniform(0.3, 1.0),
                                lumen_density=rng.uniform(0.0, 0.3))
    for _ in range(_count(rng, config.leads)):
        start, heading = layers2d.border_start(rng, size, margin_px=10)
        path = layers2d.smooth_path(rng, start, heading, rng.uniform(0.3, 1.2) * size, 1.0 / size, 3.0 * k)
        layers2d.add_line(att, path, rng.uniform(1.0, 4.0) * k, _uniform(rng, config.wire_attenuation))
    for _ in range(_count(rng, config.electrodes)):
        centre = rng.uniform(0.05, 0.95, size=2) * size
        layers2d.add_disc(att, centre, rng.uniform(10, 28) * k, rng.uniform(0.2, 0.8), ring=True)
        layers2d.add_disc(att, centre, rng.uniform(2, 5) * k, rng.uniform(0.5, 1.5))
    if scene == "patient":
        for _ in range(_count(rng, config.sternal_wires)):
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
    for _ in range(_count(rng, config.markers)):
        layers2d.add_disc(att, rng.uniform(0.05, 0.95, size=2) * size, rng.uniform(1.5, 5.0) * k,
                          rng.uniform(0.4, 1.5))


def _inside_field(p: np.ndarray, size_px: int, circle: tuple[float, float, float] | None) -> np.ndarray:
    """(..., 2) points -> bool (...): inside the square frame and, when there is one, the detector circle."""
    ok = np.isfinite(p).all(axis=-1) & (p[..., 0] >= 0) & (p[..., 0] <= size_px) \
        & (p[..., 1] >= 0) & (p[..., 1] <= size_px)
    if circle is not None:
        cx, cy, r = circle
        ok &= (p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2 <= r * r
    return ok


def _cut_to_field(points_px: np.ndarray, size_px: int, circle: tuple[float, float, float] | None) -> np.ndarray:
    """Tip-first polyline -> the part from the tip to where it first leaves the visible field (the square frame
    and, when there is one, the detector circle); (0, 2) when the tip itself is outside."""
    pts = np.asarray(points_px, float).reshape(-1, 2)

    def inside(p: np.ndarray) -> np.ndarray:
        return _inside_field(p, size_px, circle)

    if len(pts) == 0:
        return np.zeros((0, 2))
    ok = inside(pts)
    if not ok[0]:
        return np.zeros((0, 2))
    out = np.flatnonzero(~ok)
    if len(out) == 0:
        return pts.copy()
    k = int(out[0])
    a, b = pts[k - 1], pts[k]
    if not np.isfinite(b).all():
        return pts[:k].copy()
    lo, hi = 0.0, 1.0
    for _ in range(30):  # bisection for the exit point on the field's edge
        mid = 0.5 * (lo + hi)
        if inside(a + mid * (b - a)):
            lo = mid
        else:
            hi = mid
    return np.vstack([pts[:k], (a + lo * (b - a))[None]])


class RealisticRenderer:
    """Realistic frames of a guidewire inside one anatomy: a random pose, scene and imaging chain per view,
    fixed for the renderer's life (one procedure), jittered frame to frame."""

    def __init__(self, tree: VesselTree, views: Sequence[str] = ("ap", "lat"), size_px: int = 512,
                 seed: int = 0, config: RealismConfig | None = None) -> None:
        self.config = config or RealismConfig()
        cfg = self.config
        for name in views:
            if name not in VIEW_NAMES:
                raise ValueError(f"RealisticRenderer: unknown view {name!r}; choose from {', '.join(VIEW_NAMES)}")
        if not 16 <= int(size_px) <= cfg.render_size_px:
            raise ValueError(f"RealisticRenderer: size_px must be in [16, {cfg.render_size_px}], got {size_px}")
        self.size_px = int(size_px)
        self.tree = tree
        self.seed = int(seed)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0x4EA1]))
        iso = arch_isocentre_mm(tree)
        self.scenes: dict[str, _ViewScene] = {}
        for name in views:
            self.scenes[name] = self._make_scene(name, iso, rng)

    @property
    def view_names(self) -> tuple[str, ...]:
        return tuple(self.scenes)

    def project(self, view: str, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) mm -> (N, 2) pixels of the dataset-size frame."""
        scale = self.size_px / self.config.render_size_px
        return self.scenes[view].view.project(np.asarray(points_mm, float).reshape(-1, 3)) * scale

    def target_px(self, view: str, point_mm: np.ndarray) -> np.ndarray:
        return self.project(view, np.asarray(point_mm, float).reshape(1, 3))[0]

    def _make_scene(self, name: str, iso: np.ndarray, rng: np.random.Generator) -> _ViewScene:
        cfg = self.config
        size = cfg.render_size_px
        view = posed_view(name, iso, size, rng, cfg)
        scene = "phantom" if rng.random() < cfg.phantom_probability else "patient"
        lumen = None
        if scene == "phantom":
            att = np.zeros((size, size), np.float32)
            yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size - 0.5
            g = rng.uniform(-0.3, 0.3, size=2)
            att += (g[0] * xx + g[1] * yy).astype(np.float32)
            lumen = _phantom_layers(att, self.tree, view, rng, cfg)
        else:
            small = dataclasses.replace(view, size_px=min(512, size))
            base = background_attenuation(self.tree, {name: small}, int(rng.integers(2 ** 31)))[name]
            att = cv2.resize(base, (size, size), interpolation=cv2.INTER_LINEAR)
            lumen = np.zeros_like(att)
            for vessel in self.tree.vessels.values():  # contrast in the lumen: a filled tube per vessel
                pts = view.project(np.asarray(vessel.centerline_mm, float))
                if np.isfinite(pts).all() and len(pts) >= 2:
                    depth = float(np.mean(view.depth_mm(np.asarray(vessel.centerline_mm, float))))
                    r = float(np.median(vessel.radius_mm)) * view.mm_to_px_at(depth)
                    layers2d.add_shell_tube(lumen, pts, r, r, 0.0, lumen_density=1.0)
        _distractors(att, scene, rng, cfg)
        circle = None
        if rng.random() < cfg.circle_probability:
            r = _uniform(rng, cfg.circle_radius) * size
            centre = 0.5 * size + rng.uniform(-0.04, 0.04, size=2) * size
            circle = (float(centre[0]), float(centre[1]), float(r))
        imaging = {
            "dose": float(np.exp(rng.uniform(np.log(cfg.dose_photons[0]), np.log(cfg.dose_photons[1])))),
            "electronic": _uniform(rng, cfg.electronic_sigma),
            "blur": _uniform(rng, cfg.blur_px) * size / 1024,
            "gamma": _uniform(rng, cfg.gamma),
            "low": _uniform(rng, cfg.window_low_pct),
            "high": _uniform(rng, cfg.window_high_pct),
            "vignette": _uniform(rng, cfg.vignette),
            "bits": int(rng.choice(cfg.bit_depths)),
            "jpeg": int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
            if rng.random() < cfg.jpeg_probability else 0,
            "contrast_density": float(rng.uniform(0.01, 0.03)) * size / 1024,  # per px of lumen chord
            "wire_width": _uniform(rng, cfg.wire_width_px) * size / 1024,
            "wire_attenuation": _uniform(rng, cfg.wire_attenuation),
            "tip_ratio": _uniform(rng, cfg.tip_ratio),
        }
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
        if circle is not None:
            cx, cy, r = circle
        else:
            cx = cy = 0.5 * size
            r = 0.5 * size * np.sqrt(2.0)
        dist = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
        gain = 1.0 - np.float32(imaging["vignette"]) * np.clip((dist / r) ** 2, 0.0, 1.0)
        if circle is not None:  # soft-edged black outside the detector field
            gain *= np.clip((r - dist) / 3.0, 0.0, 1.0)
        rows, cols = np.nonzero(dist <= r)
        pick = rng.choice(len(rows), size=min(len(rows), 20000), replace=False)
        return _ViewScene(view, scene, att, lumen, circle, imaging, gain.astype(np.float32),
                          (rows[pick], cols[pick]), float(np.median(att[rows[pick], cols[pick]])))

    def render(self, wire_mm: np.ndarray, contrast: bool, rng: np.random.Generator, params=None,
               views: Sequence[str] | None = None) -> dict[str, RenderedView]:
        """Render every view (or `views`); `wire_mm` (N, 3) tip first. Frames drawn without the wire (a
        `no_wire_probability` share) come back with an empty ground truth and `tip_in_view` False.
        `params` is accepted for the FluoroRenderer interface and ignored (settings are per scene)."""
        wire = np.asarray(wire_mm, dtype=np.float64)
        if wire.ndim != 2 or wire.shape[1] != 3 or len(wire) < 2 or not np.isfinite(wire).all():
            raise ValueError(f"RealisticRenderer.render: wire_mm must be finite with shape (N>=2, 3), got {wire.shape}")
        names = tuple(views) if views is not None else self.view_names
        return {name: self._render_view(self.scenes[name], wire, bool(contrast), rng) for name in names}

    def _render_view(self, scene: _ViewScene, wire: np.ndarray, contrast: bool, rng: np.random.Generator
                     ) -> RenderedView:
        cfg = self.config
        size = cfg.render_size_px
        im = scene.imaging
        att = scene.attenuation.copy()
        if contrast and scene.lumen is not None:
            att += np.float32(im["contrast_density"] * rng.uniform(0.8, 1.2)) * scene.lumen
        draw_wire = rng.random() >= cfg.no_wire_probability
        wire_px = scene.view.project(wire)
        if draw_wire:
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wire, axis=0), axis=1))])
            k = int(np.searchsorted(arc, cfg.tip_opaque_mm))
            value = im["wire_attenuation"] * float(np.exp(rng.normal(0, 0.05)))
            layers2d.add_line(att, wire_px, im["wire_width"], value)
            if k >= 2 and im["tip_ratio"] > 1.0:
                layers2d.add_line(att, wire_px[:k], im["wire_width"], value * (im["tip_ratio"] - 1.0))
        image = self._imaging(att, scene, rng)
        gt = _cut_to_field(wire_px, size, scene.circle) if draw_wire else np.zeros((0, 2))
        scale = self.size_px / size
        if self.size_px != size:
            image = cv2.resize(image, (self.size_px, self.size_px), interpolation=cv2.INTER_AREA)
        visible = draw_wire and bool(_inside_field(wire_px, size, scene.circle).any())
        return RenderedView(image, gt * scale, bool(len(gt) > 0), visible)

    def _imaging(self, att: np.ndarray, scene: _ViewScene, rng: np.random.Generator) -> np.ndarray:
        """Attenuation -> detected photons -> blur, noise -> log display window, gamma, field, bit depth."""
        im = scene.imaging
        dose = im["dose"] * float(np.exp(rng.normal(0, 0.08)))
        photons = cv2.exp(np.float32(scene.median_attenuation) - att)  # cv2: several times numpy's speed
        photons *= np.float32(dose)
        if im["blur"] > 0.05:
            photons = cv2.GaussianBlur(photons, (0, 0), im["blur"])
        sigma = cv2.sqrt(photons + np.float32(im["electronic"] ** 2))
        photons += sigma * rng.standard_normal(photons.shape, dtype=np.float32)
        np.maximum(photons, 0.5, out=photons)
        log = cv2.log(photons)
        sample = log[scene.inside_sample]
        low, high = np.percentile(sample, [im["low"], im["high"]])
        gray = (log - np.float32(low)) * np.float32(1.0 / max(1e-3, high - low))
        np.clip(gray, 1e-6, 1.0, out=gray)
        gray = cv2.pow(gray, float(im["gamma"]))
        gray *= scene.field_gain
        bits = im["bits"]
        if bits == 8:
            out = np.round(gray * 255.0).astype(np.uint8)
            if im["jpeg"]:
                ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, im["jpeg"]])
                out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if ok else out
            return out
        levels = (1 << bits) - 1
        out = np.round(gray * levels).astype(np.uint16)
        return out << (16 - bits) if bits < 16 else out
