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
- **imaging**: dose (quantum noise), electronic noise, blur, the system's noise filter, display window and gamma, vignetting, a round
  detector field with black outside, 8/12/16-bit output, JPEG compression;
- **what real frames add**: a wire seen in dashes (hidden or burnt out in stretches; its ground truth stays
  whole), burned-in display graphics (bright straight lines with dark specks, text) of exported frames, the
  strips where such graphics were removed by inpainting, and the system's edge enhancement (unsharp mask).

Frames are rendered at `render_size_px` (1024, the size of a real capture) and reduced to the dataset size
with the same area filter the shape model's preprocessing uses. A share of frames has no wire at all (the
shape model must learn to say so). Every knob is a field of RealismConfig, loadable from JSON.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.polyline import arc_lengths
from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro import layers2d
from hardware.sim.fluoro.background import background_attenuation
from hardware.sim.fluoro.projection import VIEW_NAMES, ViewGeometry, arch_isocentre_mm
from hardware.sim.fluoro.realism_config import RealismConfig
from hardware.sim.fluoro.realistic_scene import (
    burned_in_overlay,
    distractors,
    inpainted_strips,
    phantom_layers,
    posed_view,
    projected_vessels,
    uniform,
)
from hardware.sim.fluoro.renderer import RenderedView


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
    overlay: tuple[np.ndarray, np.ndarray] | None = None  # burned-in graphics: (brightness floor, speck gain), (S, S)
    inpainted: np.ndarray | None = None  # (S, S) uint8, 255 where removed graphics were refilled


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
            lumen = phantom_layers(att, self.tree, view, rng, cfg)
        else:
            small = dataclasses.replace(view, size_px=min(512, size))
            base = background_attenuation(self.tree, {name: small}, int(rng.integers(2 ** 31)))[name]
            att = cv2.resize(base, (size, size), interpolation=cv2.INTER_LINEAR)
            lumen = np.zeros_like(att)
            for pts, r in projected_vessels(self.tree, view):  # contrast in the lumen: a filled tube per vessel
                layers2d.add_lumen(lumen, pts, r, 1.0)
        distractors(att, scene, rng, cfg)
        circle = None
        if rng.random() < cfg.circle_probability:
            r = uniform(rng, cfg.circle_radius) * size
            centre = 0.5 * size + rng.uniform(-0.04, 0.04, size=2) * size
            circle = (float(centre[0]), float(centre[1]), float(r))
        imaging = {
            "dose": float(np.exp(rng.uniform(np.log(cfg.dose_photons[0]), np.log(cfg.dose_photons[1])))),
            "electronic": uniform(rng, cfg.electronic_sigma),
            "blur": uniform(rng, cfg.blur_px) * size / 1024,
            "gamma": uniform(rng, cfg.gamma),
            "low": uniform(rng, cfg.window_low_pct),
            "high": uniform(rng, cfg.window_high_pct),
            "vignette": uniform(rng, cfg.vignette),
            "bits": int(rng.choice(cfg.bit_depths)),
            "jpeg": int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
            if rng.random() < cfg.jpeg_probability else 0,
            "contrast_density": float(rng.uniform(0.01, 0.03)) * size / 1024,  # per px of lumen chord
            "wire_width": uniform(rng, cfg.wire_width_px) * size / 1024,
            "wire_attenuation": uniform(rng, cfg.wire_attenuation),
            "tip_ratio": uniform(rng, cfg.tip_ratio),
            "noise_reduction": uniform(rng, cfg.noise_reduction_px) * size / 1024
            if rng.random() < cfg.noise_reduction_probability else 0.0,
            "dashes": (uniform(rng, cfg.wire_dash_px) * size / 1024, uniform(rng, cfg.wire_gap_px) * size / 1024)
            if rng.random() < cfg.wire_gap_probability else None,
            "edge_enhance": (uniform(rng, cfg.edge_enhance_px) * size / 1024, uniform(rng, cfg.edge_enhance_amount))
            if cfg.edge_enhance_probability > 0 and rng.random() < cfg.edge_enhance_probability else None,
        }
        overlay = burned_in_overlay(size, rng, cfg) if rng.random() < cfg.overlay_probability else None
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
        # Drawn last, and nothing drawn when off, so the frames of an older config's seed stay the same.
        inpainted = inpainted_strips(size, rng, cfg) \
            if cfg.inpainted_probability > 0 and rng.random() < cfg.inpainted_probability else None
        if rng.random() >= cfg.contrast_probability:
            lumen = None  # this view shows no contrast even in an episode with contrast
        return _ViewScene(view, scene, att, lumen, circle, imaging, gain.astype(np.float32),
                          (rows[pick], cols[pick]), float(np.median(att[rows[pick], cols[pick]])), overlay,
                          inpainted)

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
            arc = arc_lengths(wire)
            k = int(np.searchsorted(arc, cfg.tip_opaque_mm))
            value = im["wire_attenuation"] * float(np.exp(rng.normal(0, 0.05)))
            dashes = im["dashes"]
            phase = rng.uniform(0.0, sum(dashes)) if dashes is not None else 0.0

            def shown(points: np.ndarray) -> list[np.ndarray]:  # shaft and tip start together: the same gaps
                return [points] if dashes is None else layers2d.dashed(points, *dashes, phase)

            for piece in shown(wire_px):
                layers2d.add_line(att, piece, im["wire_width"], value)
            if k >= 2 and im["tip_ratio"] > 1.0:
                for piece in shown(wire_px[:k]):
                    layers2d.add_line(att, piece, im["wire_width"], value * (im["tip_ratio"] - 1.0))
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
        if im["noise_reduction"] > 0:
            photons = cv2.GaussianBlur(photons, (0, 0), im["noise_reduction"])
        log = cv2.log(photons)
        sample = log[scene.inside_sample]
        low, high = np.percentile(sample, [im["low"], im["high"]])
        gray = (log - np.float32(low)) * np.float32(1.0 / max(1e-3, high - low))
        np.clip(gray, 1e-6, 1.0, out=gray)
        gray = cv2.pow(gray, float(im["gamma"]))
        if im.get("edge_enhance") is not None:
            sigma, amount = im["edge_enhance"]
            gray = cv2.addWeighted(gray, 1.0 + amount, cv2.GaussianBlur(gray, (0, 0), sigma), -amount, 0.0)
            np.clip(gray, 0.0, 1.0, out=gray)
        gray *= scene.field_gain
        if scene.overlay is not None:
            bright, specks = scene.overlay
            np.maximum(gray, bright, out=gray)
            gray *= specks
        if scene.inpainted is not None:
            gray = cv2.inpaint(gray, scene.inpainted, 3, cv2.INPAINT_NS)  # (Telea misreads float frames in [0, 1])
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
