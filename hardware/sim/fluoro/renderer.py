"""Bi-planar fluoroscopy renderer with exact ground truth.

Per anatomy (constructor): cone-beam views on the arch (hardware/sim/fluoro/projection.py), the contrast path
length through the lumen per view (contrast.py), and a randomised background anatomy (background.py).
Per frame (`render`): the guidewire drawn anti-aliased by supersampling, its distal `tip_opaque_mm` more
radiopaque; attenuation -> photons (Beer-Lambert, randomised dose and vignetting) -> detector blur ->
quantum (Poisson-like, Gaussian approximation) + electronic noise -> log display with a jittered window.
Dark = more attenuation, as on a fluoroscopy monitor.

Ground truth per view: the projected wire centreline in pixels (CVAT convention, see projection.py), tip
first, cut where it first leaves the image. It is the very polyline the wire is drawn from.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.fluoro.background import background_attenuation
from hardware.sim.fluoro.contrast import build_lumen_volume, path_length_map
from hardware.sim.fluoro.projection import (
    VIEW_NAMES,
    ViewGeometry,
    arch_isocentre_mm,
    cut_polyline_to_image,
    make_view,
)

REFERENCE_SIZE_PX = 256  # dose and blur parameters are given for this image size
_KNEE_GREY = 40.0  # display value at the knee of the tone curve (start of the dark shoulder)
_WHITE_GREY = 240.0  # display value of the brightest background


@dataclass(frozen=True)
class FluoroConfig:
    """Imaging chain settings (fixed per renderer)."""

    source_to_isocentre_mm: float = 750.0  # focal spot to isocentre
    source_to_detector_mm: float = 1100.0  # focal spot to detector plane
    detector_fov_mm: float = 220.0  # side of the square field at the detector (150 mm at the isocentre)
    isocentre_mm: tuple[float, float, float] | None = None  # None: on the arch (projection.arch_isocentre_mm)
    wire_diameter_mm: float = 0.89  # 0.035 inch guidewire
    tip_opaque_mm: float = 30.0  # distal length drawn more radiopaque
    supersample: int | None = None  # wire supersampling factor; None: enough for >= 8 fine pixels of width
    contrast_map_max_px: int = 512  # lumen path length is ray-marched at most at this size, then upsampled
    ray_step_mm: float = 0.5  # ray-marching step for the lumen path length
    voxel_mm: float = 1.0  # lumen voxel size

    def __post_init__(self) -> None:
        if not 0 < self.source_to_isocentre_mm < self.source_to_detector_mm:
            raise ValueError("FluoroConfig: need 0 < source_to_isocentre_mm < source_to_detector_mm")
        for name in ("detector_fov_mm", "wire_diameter_mm", "ray_step_mm", "voxel_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FluoroConfig: {name} must be > 0, got {getattr(self, name)}")
        if self.tip_opaque_mm < 0:
            raise ValueError(f"FluoroConfig: tip_opaque_mm must be >= 0, got {self.tip_opaque_mm}")
        if self.supersample is not None and not 1 <= self.supersample <= 8:
            raise ValueError(f"FluoroConfig: supersample must be in [1, 8], got {self.supersample}")
        if not 32 <= self.contrast_map_max_px <= 4096:
            raise ValueError(f"FluoroConfig: contrast_map_max_px must be in [32, 4096], got {self.contrast_map_max_px}")


@dataclass(frozen=True)
class FrameParams:
    """Per-frame acquisition settings (randomised by `sample`)."""

    dose_photons: float = 800.0  # mean detected photons per pixel (256 px frame) behind the mean background
    contrast_per_mm: float = 0.035  # iodine attenuation per mm of lumen (when contrast is on)
    wire_attenuation: float = 0.45  # shaft attenuation at full pixel coverage
    tip_ratio: float = 1.8  # radiopaque tip attenuation / shaft attenuation
    blur_px: float = 0.6  # detector blur sigma (256 px frame; scaled with the size)
    electronic_sigma: float = 3.0  # electronic noise std, photons
    vignette: float = 0.25  # extra attenuation at the image corners
    window_offset: float = 0.0  # display window shift (fraction of the window)
    window_gain: float = 1.0  # display contrast factor
    noise: bool = True  # False: no quantum or electronic noise (tests, previews)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> FrameParams:
        return cls(
            dose_photons=float(np.exp(rng.uniform(np.log(250.0), np.log(3000.0)))),
            contrast_per_mm=float(rng.uniform(0.022, 0.05)),
            wire_attenuation=float(rng.uniform(0.35, 0.6)),
            tip_ratio=float(rng.uniform(1.5, 2.2)),
            blur_px=float(rng.uniform(0.35, 0.9)),
            electronic_sigma=float(rng.uniform(1.0, 5.0)),
            vignette=float(rng.uniform(0.1, 0.4)),
            window_offset=float(rng.uniform(-0.08, 0.08)),
            window_gain=float(rng.uniform(0.85, 1.2)),
        )


    def jittered(self, rng: np.random.Generator) -> FrameParams:
        """Small frame-to-frame variation around these settings (one acquisition run: the automatic dose
        control and the contrast bolus drift a little, the imaging chain stays the same)."""
        return dataclasses.replace(
            self,
            dose_photons=float(self.dose_photons * np.exp(rng.normal(0.0, 0.08))),
            contrast_per_mm=float(self.contrast_per_mm * np.exp(rng.normal(0.0, 0.05))),
            window_offset=float(self.window_offset + rng.normal(0.0, 0.01)),
        )


@dataclass(frozen=True)
class RenderedView:
    image: np.ndarray  # (H, W) uint8
    wire_px: np.ndarray  # (K, 2) float pixels, tip first, cut at the image border; (0, 2) if the tip is outside
    tip_in_view: bool
    wire_visible: bool | None = None  # realistic.py: False when no part of the wire is in the visible field


def view_geometries(tree: VesselTree, views: Sequence[str] = ("ap", "lat"), size_px: int = 256,
                    config: FluoroConfig | None = None) -> dict[str, ViewGeometry]:
    """The cone-beam views a FluoroRenderer uses for `tree` (no rendering set-up): project points with
    `geometries[view].project(points_mm)` exactly as the renderer does."""
    cfg = config or FluoroConfig()
    iso = np.asarray(cfg.isocentre_mm if cfg.isocentre_mm is not None else arch_isocentre_mm(tree), float)
    return {
        name: make_view(name, iso, int(size_px), source_to_isocentre_mm=cfg.source_to_isocentre_mm,
                        source_to_detector_mm=cfg.source_to_detector_mm, detector_fov_mm=cfg.detector_fov_mm)
        for name in views
    }


class FluoroRenderer:
    """Renders bi-planar fluoroscopy frames of a guidewire inside one anatomy."""

    def __init__(
        self,
        tree: VesselTree,
        views: Sequence[str] = ("ap", "lat"),
        size_px: int = 256,
        seed: int = 0,
        config: FluoroConfig | None = None,
    ) -> None:
        self.config = config or FluoroConfig()
        cfg = self.config
        views = tuple(views)
        if not views:
            raise ValueError("FluoroRenderer: need at least one view")
        for name in views:
            if name not in VIEW_NAMES:
                raise ValueError(f"FluoroRenderer: unknown view {name!r}; choose from {', '.join(VIEW_NAMES)}")
        if not 16 <= int(size_px) <= 1024:
            raise ValueError(f"FluoroRenderer: size_px must be in [16, 1024], got {size_px}")
        self.size_px = int(size_px)
        self.tree = tree
        self.seed = int(seed)
        self.views: dict[str, ViewGeometry] = view_geometries(tree, views, self.size_px, cfg)
        iso = np.asarray(next(iter(self.views.values())).isocentre_mm, float)
        self.isocentre_mm = iso
        any_view = next(iter(self.views.values()))
        reach = 0.5 * any_view.fov_mm_at_isocentre * 1.25 + 20.0
        volume = build_lumen_volume(tree, voxel_mm=cfg.voxel_mm, region_min_mm=iso - reach,
                                    region_max_mm=iso + reach)
        march_px = min(self.size_px, cfg.contrast_map_max_px)
        self.lumen_mm: dict[str, np.ndarray] = {}  # view -> (H, W) float32 path length through the lumen
        for name, view in self.views.items():
            length = path_length_map(volume, view.with_size(march_px), step_mm=cfg.ray_step_mm)
            if march_px != self.size_px:
                length = cv2.resize(length, (self.size_px, self.size_px), interpolation=cv2.INTER_LINEAR)
            self.lumen_mm[name] = np.ascontiguousarray(length, dtype=np.float32)
        self.background: dict[str, np.ndarray] = background_attenuation(tree, self.views, self.seed)
        c = (np.arange(self.size_px, dtype=np.float32) + 0.5) / self.size_px - 0.5
        self._radius2 = (2.0 * (c[None, :] ** 2 + c[:, None] ** 2)).astype(np.float32)  # 1 at the corners
        # Display window per view: the background's brightest part -> white, a typical contrast-filled
        # aorta -> the knee of the tone curve (darker overlaps go into its soft shoulder).
        self._window: dict[str, tuple[float, float, float]] = {}
        for name in self.views:
            bg = self.background[name]
            white = float(np.percentile(bg, 0.5)) - 0.05
            knee = float(np.percentile(bg + 0.035 * self.lumen_mm[name], 99.5)) + 0.3
            self._window[name] = (white, max(knee, white + 0.3), float(bg.mean()))
        bank_rng = np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, 0x0415E]))
        self._noise_bank = bank_rng.standard_normal((2 * self.size_px, 2 * self.size_px), dtype=np.float32)
        iso_px_per_mm = any_view.mm_to_px_at(cfg.source_to_isocentre_mm)
        self.wire_width_px = cfg.wire_diameter_mm * iso_px_per_mm
        self.supersample = cfg.supersample or int(np.clip(np.ceil(8.0 / self.wire_width_px), 1, 4))

    # --- geometry helpers -------------------------------------------------------------------------------
    @property
    def view_names(self) -> tuple[str, ...]:
        return tuple(self.views)

    def project(self, view: str, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) mm -> (N, 2) pixels in `view`."""
        return self._view(view).project(np.asarray(points_mm, float).reshape(-1, 3))

    def target_px(self, view: str, point_mm: np.ndarray) -> np.ndarray:
        """A 3D target point (3,) mm -> (2,) pixels in `view` (may lie outside the image)."""
        return self.project(view, np.asarray(point_mm, float).reshape(1, 3))[0]

    def ground_truth(self, view: str, wire_mm: np.ndarray) -> np.ndarray:
        """(N, 3) tip-first wire -> (K, 2) pixels, tip first, cut at the image border."""
        return cut_polyline_to_image(self.project(view, wire_mm), (self.size_px, self.size_px))

    def _view(self, view: str) -> ViewGeometry:
        try:
            return self.views[view]
        except KeyError:
            raise ValueError(f"FluoroRenderer: no view {view!r} (have {', '.join(self.views)})") from None

    # --- rendering --------------------------------------------------------------------------------------
    def _gaussian_noise(self, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 standard normal noise: the sum of two random windows (offsets from `rng`) of a
        fixed bank of iid normals, divided by sqrt(2). Exactly Gaussian and iid within a frame, ~30x
        cheaper than drawing 65k normals; 10^10 window pairs make repeats between frames negligible."""
        size = self.size_px
        i = rng.integers(0, self._noise_bank.shape[0] - size + 1, size=4)
        a = self._noise_bank[i[0]:i[0] + size, i[1]:i[1] + size]
        b = self._noise_bank[i[2]:i[2] + size, i[3]:i[3] + size]
        out = a + b
        out *= np.float32(np.sqrt(0.5))
        return out

    def render(
        self,
        wire_mm: np.ndarray,
        contrast: bool,
        rng: np.random.Generator,
        params: FrameParams | None = None,
        views: Sequence[str] | None = None,
    ) -> dict[str, RenderedView]:
        """Render every view (or `views`). `wire_mm` (N, 3) is the wire centreline, tip first.

        `params` None draws one FrameParams from `rng` for the frame (shared by the views, as one
        acquisition); the noise is drawn from `rng` too, so a fixed rng state gives identical frames."""
        wire = np.asarray(wire_mm, dtype=np.float64)
        if wire.ndim != 2 or wire.shape[1] != 3 or len(wire) < 2:
            raise ValueError(f"FluoroRenderer.render: wire_mm must have shape (N>=2, 3), got {wire.shape}")
        if not np.isfinite(wire).all():
            raise ValueError("FluoroRenderer.render: wire_mm contains NaN or inf")
        if params is None:
            params = FrameParams.sample(rng)
        split = self._tip_split(wire)
        names = tuple(views) if views is not None else self.view_names
        return {name: self._render_view(name, wire, split, bool(contrast), params, rng) for name in names}

    def _tip_split(self, wire: np.ndarray) -> tuple[int, np.ndarray]:
        """Index k and point p so that wire[:k] + [p] is the distal tip_opaque_mm of the wire."""
        seg = np.linalg.norm(np.diff(wire, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        limit = self.config.tip_opaque_mm
        if arc[-1] <= limit:
            return len(wire), wire[-1]
        k = int(np.searchsorted(arc, limit, side="right"))  # arc[k-1] <= limit < arc[k]
        s = (limit - arc[k - 1]) / max(1e-12, arc[k] - arc[k - 1])
        return k, wire[k - 1] + s * (wire[k] - wire[k - 1])

    def _wire_attenuation(self, view: ViewGeometry, px: np.ndarray, split: tuple[int, np.ndarray],
                          params: FrameParams) -> tuple[np.ndarray, tuple[int, int]] | None:
        """Anti-aliased wire attenuation patch (h, w) float32 and its top-left corner (x0, y0), or None.
        `px` (N, 2) is the projected wire, tip first."""
        size = self.size_px
        k, p_split = split
        p_split_px = view.project(p_split[None])[0]
        finite = np.isfinite(px).all(axis=1)
        if not finite.any():
            return None
        lo = np.floor(np.nanmin(px[finite], axis=0)).astype(int) - 2
        hi = np.ceil(np.nanmax(px[finite], axis=0)).astype(int) + 3
        x0, y0 = max(0, lo[0]), max(0, lo[1])
        x1, y1 = min(size, hi[0]), min(size, hi[1])
        if x1 <= x0 or y1 <= y0:
            return None
        f = self.supersample
        canvas = np.zeros(((y1 - y0) * f, (x1 - x0) * f), np.uint8)
        origin = np.array([x0, y0], float)
        thickness = max(1, int(round(self.wire_width_px * f)))
        shaft_value = 100
        tip_value = int(min(255, round(shaft_value * params.tip_ratio)))

        def to_canvas(points: np.ndarray) -> np.ndarray:
            pts = points[np.isfinite(points).all(axis=1)]
            return np.round(((pts - origin) * f - 0.5) * 16.0).astype(np.int32)

        shaft = np.vstack([p_split_px[None], px[k:]]) if k < len(px) else np.zeros((0, 2))
        tip = np.vstack([px[:k], p_split_px[None]])
        if len(shaft) >= 2:
            cv2.polylines(canvas, [to_canvas(shaft)], False, shaft_value, thickness, cv2.LINE_AA, shift=4)
        if len(tip) >= 2:
            cv2.polylines(canvas, [to_canvas(tip)], False, tip_value, thickness, cv2.LINE_AA, shift=4)
        if f > 1:
            patch = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        else:
            patch = canvas
        return patch.astype(np.float32) * np.float32(params.wire_attenuation / shaft_value), (x0, y0)

    def _render_view(self, name: str, wire: np.ndarray, split: tuple[int, np.ndarray], contrast: bool,
                     params: FrameParams, rng: np.random.Generator) -> RenderedView:
        view = self._view(name)
        size = self.size_px
        scale = size / REFERENCE_SIZE_PX
        att = self.background[name] + np.float32(params.vignette) * self._radius2  # (H, W) float32
        if contrast:
            att += np.float32(params.contrast_per_mm) * self.lumen_mm[name]
        wire_px = view.project(wire)  # (N, 2)
        patch = self._wire_attenuation(view, wire_px, split, params)
        if patch is not None:
            values, (x0, y0) = patch
            att[y0:y0 + values.shape[0], x0:x0 + values.shape[1]] += values
        white, knee, mean = self._window[name]
        dose = params.dose_photons / scale  # fewer photons per pixel for smaller pixels
        photons = np.exp(np.float32(mean) - att)  # relative to the mean background
        photons *= np.float32(dose)
        if params.blur_px > 0:
            photons = cv2.GaussianBlur(photons, (0, 0), params.blur_px * scale)
        if params.noise:
            sigma = np.sqrt(photons + np.float32(params.electronic_sigma ** 2))
            photons += sigma * self._gaussian_noise(rng)
        np.maximum(photons, 0.5, out=photons)
        # Estimated attenuation a = mean + log(dose) - log(N). Tone curve: linear from WHITE_GREY at
        # `white` to KNEE_GREY at `knee`, then a soft shoulder y -> K^2 / (2K - y) towards 0 (same slope at
        # the knee) so dense contrast overlaps stay graded and the wire stays visible on them.
        gain = (_WHITE_GREY - _KNEE_GREY) / (knee - white) * params.window_gain
        a0 = white + params.window_offset * (knee - white)
        image = np.log(photons)
        image *= np.float32(gain)  # y = WHITE - gain * (a - a0) = gain * log N + const
        image += np.float32(_WHITE_GREY - gain * (mean + np.log(dose) - a0))
        k = np.float32(_KNEE_GREY)
        low = np.minimum(image, k)
        np.maximum(image, k, out=image)
        image -= k
        low *= np.float32(-1.0)
        low += np.float32(2.0 * _KNEE_GREY)
        image += np.float32(_KNEE_GREY ** 2) / low
        np.clip(image, 0.0, 255.0, out=image)
        image = image.astype(np.uint8)
        gt = cut_polyline_to_image(wire_px, (size, size))
        return RenderedView(image, gt, bool(len(gt) > 0))
