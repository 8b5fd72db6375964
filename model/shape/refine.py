"""Image refinement of a predicted spline: snap it onto the dark wire ridge and end it on the frame border.

The network places control points from 16x16-pixel patches; the wire is about one pixel wide, so its
curves come out a few pixels to one side of the wire. This step keeps the network's knots and moves its
control points, a few least-squares passes:

1. ridge image: difference of Gaussians (wide minus narrow), large on thin dark lines;
2. along the normal of each curve sample, the strongest ridge within +-`search_px` (narrower each pass);
3. weighted least squares for the control points (same knots) through those points, pulled toward the
   previous control points by `stiffness` where the ridge is weak;
4. the last control point moved along the end direction onto the frame border: the wire runs back to the
   access site, so it always leaves the field of view (every simulator frame and the CVAT frames do);
   switch off with `end_on_border=False` for frames where the wire ends inside.

The result is still one cubic B-spline (the same knots, as many control points), so everything downstream
(tokens, curve, overlay, policy state) is unchanged. Cost: about 3 ms per 256x256 frame.
The search widths were chosen on a validation set from unseen anatomy seeds (800000-800003), not on the
test set: 4 px wide passes left the median curve distance at 2.2 px, 12 px ones bring it to 0.1 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from model.shape.bspline import BSplineCurve, basis_functions_numpy, curve_to_tokens, tokens_to_curve


@dataclass(frozen=True)
class RefineConfig:
    search_px: tuple[float, ...] = (12.0, 8.0, 5.0, 3.0, 1.5)  # normal search half-width of each pass, px
    step_px: float = 0.25  # spacing of the candidate offsets along the normal
    samples: int = 120  # curve samples per pass
    stiffness: float = 0.05  # weight pulling control points toward where they were
    narrow_sigma_px: float = 0.8  # difference of Gaussians: the wire's own scale ...
    wide_sigma_px: float = 2.5  # ... minus its surroundings
    end_on_border: bool = True  # move the far end onto the frame border

    def __post_init__(self) -> None:
        if not self.search_px or min(self.search_px) <= 0:
            raise ValueError(f"RefineConfig.search_px needs positive widths, got {self.search_px}")
        if self.step_px <= 0 or self.samples < 8 or self.stiffness < 0:
            raise ValueError("RefineConfig: step_px > 0, samples >= 8 and stiffness >= 0 are required")
        if not 0 < self.narrow_sigma_px < self.wide_sigma_px:
            raise ValueError("RefineConfig: need 0 < narrow_sigma_px < wide_sigma_px")


def ridge_response(gray: np.ndarray, config: RefineConfig) -> np.ndarray:
    """(H, W) image (any scale, dark wire) -> (H, W) float32, large on thin dark lines."""
    image = np.asarray(gray, dtype=np.float32)
    if image.ndim != 2:
        raise ValueError(f"ridge_response needs a (H, W) gray image, got shape {image.shape}")
    wide = cv2.GaussianBlur(image, (0, 0), config.wide_sigma_px)
    narrow = cv2.GaussianBlur(image, (0, 0), config.narrow_sigma_px)
    return wide - narrow


def sample_bilinear(image: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Values of (H, W) at points (..., 2) in the CVAT convention (pixel centres at +0.5), edges clamped."""
    height, width = image.shape
    x = np.clip(points_px[..., 0] - 0.5, 0.0, width - 1.001)
    y = np.clip(points_px[..., 1] - 0.5, 0.0, height - 1.001)
    x0 = x.astype(np.intp)
    y0 = y.astype(np.intp)
    fx, fy = x - x0, y - y0
    flat = np.ascontiguousarray(image).ravel()  # flat `take`s: the same values, ~1.7x faster than 2-D indexing
    index = y0 * width + x0
    top = flat.take(index) * (1 - fx) + flat.take(index + 1) * fx
    bottom = flat.take(index + width) * (1 - fx) + flat.take(index + width + 1) * fx
    return top * (1 - fy) + bottom * fy


def end_on_border(control_px: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """Control points (n, 2) with the last one moved along (last - second last) onto the frame border."""
    width, height = size_px
    before, last = control_px[-2], control_px[-1]
    direction = last - before
    norm = float(np.linalg.norm(direction))
    inside = 0.0 <= before[0] <= width and 0.0 <= before[1] <= height
    if norm < 1e-6 or not inside:
        return control_px
    direction = direction / norm
    reach = []
    for axis, limit in ((0, width), (1, height)):
        if direction[axis] > 1e-9:
            reach.append((limit - before[axis]) / direction[axis])
        elif direction[axis] < -1e-9:
            reach.append(-before[axis] / direction[axis])
    moved = control_px.copy()
    moved[-1] = before + min(reach) * direction
    return moved


def refine_curve(gray: np.ndarray, curve: BSplineCurve, config: RefineConfig | None = None) -> BSplineCurve:
    """The curve (pixels of `gray`, (H, W)) snapped onto the wire ridge; same knots and number of points."""
    config = config or RefineConfig()
    height, width = np.asarray(gray).shape[:2]
    ridge = ridge_response(gray, config)
    control = curve.control_points.astype(np.float64)
    if config.end_on_border:
        control = end_on_border(control, (width, height))
    u = np.linspace(curve.t_start, curve.t_end, config.samples)
    basis = basis_functions_numpy(curve.knots, u, curve.degree)  # (S, n)
    eye = np.eye(basis.shape[1])
    for half_px in config.search_px:
        points = basis @ control  # (S, 2)
        tangent = np.gradient(points, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-9
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # (S, 2)
        offsets = np.arange(-half_px, half_px + 1e-9, config.step_px)  # (D,)
        candidates = points[:, None, :] + offsets[None, :, None] * normal[:, None, :]  # (S, D, 2)
        response = sample_bilinear(ridge, candidates)  # (S, D)
        best = response.argmax(axis=1)
        strength = np.clip(response[np.arange(len(u)), best] - np.median(response, axis=1), 0.0, None)
        weight = (strength / (strength.max() + 1e-9))[:, None]  # (S, 1)
        targets = points + offsets[best][:, None] * normal
        lhs = basis.T @ (weight * basis) + config.stiffness * eye
        rhs = basis.T @ (weight * targets) + config.stiffness * control
        control = np.linalg.solve(lhs, rhs)
        if config.end_on_border:
            control = end_on_border(control, (width, height))
    return BSplineCurve(knots=curve.knots, control_points=control, degree=curve.degree)


def refine_tokens(gray: np.ndarray, tokens: np.ndarray, config: RefineConfig | None = None) -> np.ndarray:
    """Token rows (n, 3) in [0, 1] of the frame `gray` (H, W) -> refined token rows (n, 3) float32."""
    height, width = np.asarray(gray).shape[:2]
    refined = refine_curve(gray, tokens_to_curve(tokens, (width, height)), config)
    out = curve_to_tokens(refined, (width, height))
    out[:, 0] = np.asarray(tokens, dtype=np.float32)[:, 0]  # knots exactly as predicted
    return out
