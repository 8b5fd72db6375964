"""Per-view features of the spline policy's state: `ViewState` (what the shape model says about one view) and
the functions that turn it into numbers (`encode_view`, `angle_features`, `route_features`).

Positions enter in image-width units centred on the image (x2, so a frame spans [-1, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.polyline import resample_even
from hardware.sim.anatomy.route import ROUTE_SPACING_MM
from model.policy.config import PolicyConfig


@dataclass(frozen=True)
class ViewState:
    """What the shape model (or, as a stand-in, the simulator's ground truth) says about one view."""

    curve_px: np.ndarray  # (S, 2) points along the wire, tip first, pixels
    image_size_px: tuple[int, int]  # (W, H)
    target_px: np.ndarray  # (2,) target site in this view, pixels
    eos_confidence: float = 1.0
    valid: bool = True
    pooled: np.ndarray | None = None  # (d,) pooled encoder features, None when unavailable
    route_px: np.ndarray | None = None  # (R, 2) planned route in this view (hardware/sim/anatomy/route.py), or None

    @staticmethod
    def from_prediction(prediction, image_size_px: tuple[int, int], target_px, route_px=None) -> ViewState:
        """From a model.shape.predictor.ShapePrediction (curve_px, tip_px, eos_confidence, valid, pooled_features)."""
        curve = np.asarray(prediction.curve_px, dtype=np.float64).reshape(-1, 2)
        tip = np.asarray(prediction.tip_px, dtype=np.float64).reshape(2)
        if curve.shape[0] == 0 or not np.all(np.isfinite(curve)):
            curve = tip[None, :]
        elif np.linalg.norm(curve[0] - tip) > np.linalg.norm(curve[-1] - tip):
            curve = curve[::-1]
        pooled = getattr(prediction, "pooled_features", None)
        return ViewState(
            curve_px=curve,
            image_size_px=(int(image_size_px[0]), int(image_size_px[1])),
            target_px=np.asarray(target_px, dtype=np.float64).reshape(2),
            eos_confidence=float(getattr(prediction, "eos_confidence", 1.0)),
            valid=bool(getattr(prediction, "valid", True)),
            pooled=None if pooled is None else np.asarray(pooled, dtype=np.float32).reshape(-1),
            route_px=None if route_px is None else np.asarray(route_px, dtype=np.float64).reshape(-1, 2),
        )


def resample_from_tip(curve_px: np.ndarray, spacing_px: float, count: int) -> np.ndarray:
    """`count` points at arc length 0, spacing, 2*spacing, ... from the tip; past the end the last point."""
    curve = np.asarray(curve_px, dtype=np.float64).reshape(-1, 2)
    if curve.shape[0] == 1:
        return np.repeat(curve, count, axis=0)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(np.arange(count) * spacing_px, cum[-1])
    return np.stack([np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])], axis=1)  # (count, 2)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.zeros(2)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def angle_features(near_px: np.ndarray, target_px: np.ndarray, scale_px: float) -> np.ndarray:
    """(13,) from the tip-sampled points (T, 2): directions of the tip (first segment), of the shaft (the
    farthest sampled segment) and from the tip to the target, the signed sine / cosine between each pair
    (tip-shaft = the bend as seen in this view; target-shaft; target-tip) and the tip-target distance."""
    tip = near_px[0]
    tip_dir = _unit(near_px[0] - near_px[1])
    k = len(near_px)
    shaft_dir = _unit(near_px[max(k - 3, 0)] - near_px[k - 1])
    if not shaft_dir.any():
        shaft_dir = tip_dir
    to_target = target_px - tip
    target_dir = _unit(to_target)
    return np.array([
        *tip_dir, *shaft_dir, *target_dir,
        _cross(shaft_dir, tip_dir), float(shaft_dir @ tip_dir),
        _cross(shaft_dir, target_dir), float(shaft_dir @ target_dir),
        _cross(tip_dir, target_dir), float(tip_dir @ target_dir),
        float(np.linalg.norm(to_target)) / scale_px * 2.0,
    ])


def encode_view(view: ViewState, config: PolicyConfig) -> np.ndarray:
    """(per_view_dim,) features of one view; positions in image-width units, centred on the image."""
    w, h = view.image_size_px
    scale = float(max(w, h))
    centre = np.array([w / 2.0, h / 2.0])
    curve = np.asarray(view.curve_px, dtype=np.float64).reshape(-1, 2)
    tip = curve[0]
    near = resample_from_tip(curve, config.tip_spacing * w, config.tip_points)  # (T, 2)
    body = resample_even(curve, config.body_points)  # (B, 2)
    target = np.asarray(view.target_px, dtype=np.float64).reshape(2)
    parts = [
        (tip - centre) / scale * 2.0,
        ((near - tip) / (config.tip_spacing * w * config.tip_points)).reshape(-1),
        ((body - centre) / scale * 2.0).reshape(-1),
        (target - tip) / scale * 2.0,
        (target - centre) / scale * 2.0,
        [float(view.eos_confidence), 1.0 if view.valid else 0.0],
    ]
    if config.angle_features:
        parts.append(angle_features(near, target, scale))
    return np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts]).astype(np.float32)


def route_features(views: list[ViewState], config: PolicyConfig,
                   spacing_mm: float = ROUTE_SPACING_MM) -> np.ndarray:
    """(route_dim,) where the tip is relative to the planned route. The route's projections are index-aligned
    across views (the same 3-D point at the same index), so the nearest route point is found in all views at
    once: a tip that looks on the route in one plane but lies off it in the other (dropped into a side branch
    seen end-on) is off the route."""
    routes, tips, scales = [], [], []
    for view in views:
        if view.route_px is None or len(view.route_px) < 2:
            raise ValueError("this policy needs the planned route (route_px) in every view")
        routes.append(np.asarray(view.route_px, np.float64).reshape(-1, 2))
        tips.append(np.asarray(view.curve_px[0], np.float64))
        scales.append(float(max(view.image_size_px)))
    n = min(len(r) for r in routes)
    d2 = sum(((r[:n] - t) / s) ** 2 for r, t, s in zip(routes, tips, scales, strict=True)).sum(axis=1)  # (n,)
    i = int(np.argmin(d2))
    parts = []
    for route, tip, scale in zip(routes, tips, scales, strict=True):
        parts.append((tip - route[i]) / scale * 2.0)
        ahead = route[min(i + 2, n - 1)] - route[max(i - 2, 0)]
        parts.append(_unit(ahead))
        for d in config.route_lookahead_mm:
            j = min(i + int(round(d / spacing_mm)), n - 1)
            parts.append((route[j] - tip) / scale * 2.0)
    parts.append([math.sqrt(float(d2[i])) * 2.0, i / max(n - 1, 1), (n - 1 - i) * spacing_mm / 100.0])
    return np.concatenate([np.asarray(p, np.float64).reshape(-1) for p in parts]).astype(np.float32)
