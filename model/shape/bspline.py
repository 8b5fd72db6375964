"""Cubic B-spline core: fit a guidewire polyline, evaluate (numpy and batched torch), sample, rasterise,
and convert to and from SplineFormer token sequences (docs/design.md).

Knot vectors are clamped: `p + 1` equal knots at each end. A curve with `n` control points has `n + 4` knots
for degree 3. The parameter is cumulative arc length in pixels along the annotated polyline.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from scipy.interpolate import make_lsq_spline
from scipy.spatial import cKDTree

from common.polyline import arc_lengths

DEGREE = 3
MAX_CONTROL_POINTS = 23
MIN_POINT_SPACING_PX = 2.0
# Annotated points may lie up to this far outside the frame (rounding at the border); beyond, the input is wrong.
IMAGE_BORDER_TOLERANCE_PX = 1.0


class SplineFitError(ValueError):
    """A polyline that cannot be turned into a spline; the message names the frame and the problem."""


@dataclass(frozen=True)
class BSplineCurve:
    knots: np.ndarray  # (n + DEGREE + 1,) float64, clamped, non-decreasing
    control_points: np.ndarray  # (n, 2) float64 pixels (x, y)
    degree: int = DEGREE

    @property
    def t_start(self) -> float:
        return float(self.knots[self.degree])

    @property
    def t_end(self) -> float:
        return float(self.knots[-self.degree - 1])

    def evaluate(self, u: np.ndarray) -> np.ndarray:
        """Points (S, 2) at parameters u (S,)."""
        return evaluate_numpy(self.knots, self.control_points, u, self.degree)

    def sample(self, num: int = 20) -> np.ndarray:
        """Points (num, 2) at t_k = t_p + k / (num - 1) * (t_{m-p} - t_p), k = 0..num-1."""
        return self.evaluate(np.linspace(self.t_start, self.t_end, num))

    @property
    def length_px(self) -> float:
        points = self.sample(200)
        return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


@dataclass(frozen=True)
class FitResult:
    curve: BSplineCurve
    fit_error_px: float  # RMS distance from the annotated points to the fitted curve
    control_points: int


def _check_knots(knots: np.ndarray, n_control: int, degree: int) -> None:
    if knots.ndim != 1 or knots.shape[0] != n_control + degree + 1:
        raise ValueError(f"need {n_control + degree + 1} knots for {n_control} control points, got {knots.shape}")
    if np.any(np.diff(knots) < 0):
        raise ValueError("knots must be non-decreasing")


def basis_functions_numpy(knots: np.ndarray, u: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """Cox-de Boor basis N_{i,p}(u) as a (S, n) matrix. The right end t_{m-p} belongs to the last span."""
    knots = np.asarray(knots, dtype=np.float64)
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    n_basis0 = knots.shape[0] - 1
    t_end = knots[-degree - 1]
    left, right = knots[:-1], knots[1:]
    basis = ((u[:, None] >= left) & (u[:, None] < right)).astype(np.float64)  # (S, m)
    # u == t_end belongs to the last span that starts before it (left limit), so the end point is defined.
    last_span = np.nonzero(left < t_end)[0][-1]
    at_end = u >= t_end
    basis[at_end] = 0.0
    basis[at_end, last_span] = 1.0
    for p in range(1, degree + 1):
        count = n_basis0 - p
        denom_l = knots[p : p + count] - knots[:count]
        denom_r = knots[p + 1 : p + 1 + count] - knots[1 : 1 + count]
        with np.errstate(divide="ignore", invalid="ignore"):
            w_l = np.where(denom_l > 0, (u[:, None] - knots[:count]) / np.where(denom_l > 0, denom_l, 1), 0.0)
            w_r = np.where(
                denom_r > 0, (knots[p + 1 : p + 1 + count] - u[:, None]) / np.where(denom_r > 0, denom_r, 1), 0.0
            )
        basis = w_l * basis[:, :count] + w_r * basis[:, 1 : 1 + count]
    return basis


def evaluate_numpy(knots: np.ndarray, control_points: np.ndarray, u: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """Curve points (S, D) at parameters u (S,) for control points (n, D)."""
    control_points = np.asarray(control_points, dtype=np.float64)
    knots = np.asarray(knots, dtype=np.float64)
    _check_knots(knots, control_points.shape[0], degree)
    return basis_functions_numpy(knots, u, degree) @ control_points


def basis_functions_torch(knots: torch.Tensor, u: torch.Tensor, degree: int = DEGREE) -> torch.Tensor:
    """Batched Cox-de Boor basis: knots (B, n + degree + 1), u (B, S) -> (B, S, n)."""
    n_basis0 = knots.shape[-1] - 1
    left, right = knots[:, None, :-1], knots[:, None, 1:]  # (B, 1, m)
    uu = u[:, :, None]  # (B, S, 1)
    basis = ((uu >= left) & (uu < right)).to(knots.dtype)  # (B, S, m)
    # u == t_end belongs to the last span that starts before it (left limit), so the end point is defined.
    t_end = knots[:, -degree - 1]  # (B,)
    idx = torch.arange(n_basis0, device=knots.device)
    starts_before_end = knots[:, :-1] < t_end[:, None]  # (B, m)
    last = torch.where(starts_before_end, idx, torch.full_like(idx, -1)).max(dim=-1).values.clamp(min=0)  # (B,)
    at_end = u >= t_end[:, None]  # (B, S)
    end_basis = torch.nn.functional.one_hot(last, n_basis0).to(knots.dtype)[:, None, :]  # (B, 1, m)
    basis = torch.where(at_end[:, :, None], end_basis.expand_as(basis), basis)
    for p in range(1, degree + 1):
        count = n_basis0 - p
        denom_l = knots[:, p : p + count] - knots[:, :count]  # (B, count)
        denom_r = knots[:, p + 1 : p + 1 + count] - knots[:, 1 : 1 + count]
        safe_l = torch.where(denom_l > 0, denom_l, torch.ones_like(denom_l))[:, None, :]
        safe_r = torch.where(denom_r > 0, denom_r, torch.ones_like(denom_r))[:, None, :]
        w_l = torch.where(denom_l[:, None, :] > 0, (uu - knots[:, None, :count]) / safe_l, torch.zeros_like(safe_l))
        w_r = torch.where(
            denom_r[:, None, :] > 0, (knots[:, None, p + 1 : p + 1 + count] - uu) / safe_r, torch.zeros_like(safe_r)
        )
        basis = w_l * basis[..., :count] + w_r * basis[..., 1 : 1 + count]
    return basis  # (B, S, n)


def evaluate_torch(knots: torch.Tensor, control_points: torch.Tensor, u: torch.Tensor, degree: int = DEGREE) -> torch.Tensor:
    """Batched, differentiable: knots (B, n+degree+1), control_points (B, n, D), u (B, S) -> (B, S, D)."""
    if knots.shape[-1] != control_points.shape[-2] + degree + 1:
        raise ValueError(f"knots {tuple(knots.shape)} do not match control points {tuple(control_points.shape)}")
    return basis_functions_torch(knots, u, degree) @ control_points


def sample_parameters_torch(knots: torch.Tensor, lengths: torch.Tensor, num: int, degree: int = DEGREE) -> torch.Tensor:
    """u (B, num) uniform in [t_p, t_{m-p}] for padded knot rows; lengths (B,) = real control points per row."""
    batch = torch.arange(knots.shape[0], device=knots.device)
    t_start = knots[:, degree]
    t_end = knots[batch, lengths.long()]  # index n of a row with n control points is t_{m-p}
    steps = torch.linspace(0.0, 1.0, num, device=knots.device, dtype=knots.dtype)
    return t_start[:, None] + steps[None, :] * (t_end - t_start)[:, None]


# ---------------------------------------------------------------- fitting


def _clean_polyline(points_px: np.ndarray, image_size_px: tuple[int, int] | None, frame: str) -> np.ndarray:
    points = np.asarray(points_px, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise SplineFitError(f"frame {frame!r}: points must be (K, 2), got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise SplineFitError(f"frame {frame!r}: points contain NaN or infinity")
    if image_size_px is not None:
        width, height = image_size_px
        tol = IMAGE_BORDER_TOLERANCE_PX
        outside = (points[:, 0] < -tol) | (points[:, 0] > width + tol) | (points[:, 1] < -tol) | (points[:, 1] > height + tol)
        if np.any(outside):
            bad = points[outside][0]
            raise SplineFitError(
                f"frame {frame!r}: {int(outside.sum())} point(s) outside the {width}x{height} image, e.g. ({bad[0]:.1f}, {bad[1]:.1f})"
            )
        points = np.clip(points, 0.0, [width, height])
    # Drop points closer than MIN_POINT_SPACING_PX to the last kept one; keep the tip and the far end.
    kept = [points[0]]
    for point in points[1:]:
        if np.linalg.norm(point - kept[-1]) >= MIN_POINT_SPACING_PX:
            kept.append(point)
    if len(kept) > 1:
        kept[-1] = points[-1]
    kept = np.asarray(kept)
    if len(kept) < 2:
        raise SplineFitError(f"frame {frame!r}: fewer than 2 distinct points (curve of zero length)")
    return kept


def _densify(points: np.ndarray, min_points: int) -> np.ndarray:
    """Insert points along straight segments until there are at least `min_points` (for very short polylines)."""
    u = arc_lengths(points)
    u_new = np.union1d(u, np.linspace(0.0, u[-1], min_points))
    return np.stack([np.interp(u_new, u, points[:, 0]), np.interp(u_new, u, points[:, 1])], axis=1)


def _rms_distance(points: np.ndarray, curve: BSplineCurve) -> float:
    dense = curve.evaluate(np.linspace(curve.t_start, curve.t_end, 600))
    # Distance to the densely sampled curve, refined by projecting onto the nearest segment.
    tree = cKDTree(dense)
    _, index = tree.query(points)
    best = np.full(len(points), np.inf)
    for offset in (-1, 0):
        i0 = np.clip(index + offset, 0, len(dense) - 2)
        a, b = dense[i0], dense[i0 + 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", points - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return float(np.sqrt(np.mean(best**2)))


def _lsq_fit(points: np.ndarray, u: np.ndarray, n_control: int) -> BSplineCurve:
    """Least squares with interior knots by averaging (Piegl & Tiller): every knot span holds data points."""
    n_points = len(u)
    positions = np.arange(1, n_control - DEGREE) * (n_points - 1) / (n_control - DEGREE)
    interior = np.interp(positions, np.arange(n_points), u)
    knots = np.concatenate([[u[0]] * (DEGREE + 1), interior, [u[-1]] * (DEGREE + 1)])
    spline = make_lsq_spline(u, points, knots, k=DEGREE)
    return BSplineCurve(knots=np.asarray(spline.t, dtype=np.float64), control_points=np.asarray(spline.c, dtype=np.float64))


def fit_polyline(
    points_px: np.ndarray,
    *,
    max_control_points: int = MAX_CONTROL_POINTS,
    image_size_px: tuple[int, int] | None = None,
    tolerance_px: float = 0.5,
    control_spacing_px: float | None = None,
    frame: str = "",
) -> FitResult:
    """Least-squares cubic fit of a tip-first polyline (K, 2), arc-length parameter, clamped knots.

    The number of control points grows from 4 until the RMS error is within `tolerance_px`, the bound is
    reached, or there are no more points to support more control points. The curve starts at the tip.
    With `control_spacing_px`, it starts from one control point per that much arc length instead (plus
    one), so the control polygon hugs the wire and the count follows the visible length; the network's
    training targets use this (a tolerance alone gives 4-5 far-off control points on smooth wires).
    """
    if max_control_points < DEGREE + 1:
        raise ValueError(f"max_control_points must be at least {DEGREE + 1}")
    points = _clean_polyline(points_px, image_size_px, frame)
    annotated = np.asarray(points_px, dtype=np.float64)
    if image_size_px is not None:
        annotated = np.clip(annotated, 0.0, image_size_px)
    if arc_lengths(points)[-1] < MIN_POINT_SPACING_PX:
        raise SplineFitError(f"frame {frame!r}: curve of zero length")
    if len(points) < 2 * (DEGREE + 1):
        points = _densify(points, 2 * (DEGREE + 1))
    u = arc_lengths(points)
    if control_spacing_px is not None and control_spacing_px <= 0:
        raise ValueError(f"control_spacing_px must be positive, got {control_spacing_px}")
    start = DEGREE + 1
    if control_spacing_px is not None:
        start = max(start, min(max_control_points, int(np.ceil(u[-1] / control_spacing_px)) + 1))
    if len(points) < 2 * start:  # enough support for `start` control points
        points = _densify(points, 2 * start)
        u = arc_lengths(points)
    best: FitResult | None = None
    for n_control in range(start, min(max_control_points, len(points) - 1) + 1):
        try:
            curve = _lsq_fit(points, u, n_control)
        except (ValueError, np.linalg.LinAlgError):
            break  # Schoenberg-Whitney fails: the points cannot support more control points
        error = _rms_distance(annotated, curve)
        if best is None or error < best.fit_error_px:
            best = FitResult(curve=curve, fit_error_px=error, control_points=n_control)
        if error <= tolerance_px:
            break
    if best is None:
        raise SplineFitError(f"frame {frame!r}: least-squares fit failed for {len(points)} points")
    return best


# ---------------------------------------------------------------- rasterising


def curve_to_polyline(curve: BSplineCurve, num: int = 100) -> np.ndarray:
    """Dense polyline (num, 2) along the curve, tip first."""
    return curve.sample(num)


def rasterize_curve(points_px: np.ndarray, size_px: tuple[int, int], thickness_px: int = 1) -> np.ndarray:
    """(H, W) uint8 mask (0/255) of a polyline drawn with the given thickness.

    Coordinates follow the CVAT convention of the annotations: pixel (col, row) covers [col, col + 1), so its
    centre is at col + 0.5 (OpenCV draws with pixel centres at integers, hence the half-pixel shift).
    """
    width, height = size_px
    mask = np.zeros((height, width), dtype=np.uint8)
    shift = 4  # sub-pixel precision for cv2
    pts = np.round((np.asarray(points_px, dtype=np.float64) - 0.5) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [pts], isClosed=False, color=255, thickness=int(thickness_px), lineType=cv2.LINE_8, shift=shift)
    return mask


# ---------------------------------------------------------------- tokens


def curve_to_tokens(curve: BSplineCurve, image_size_px: tuple[int, int]) -> np.ndarray:
    """Token rows (n, 3) = (t[i+4] / t_end, x_i / W, y_i / H), all in [0, 1]."""
    width, height = image_size_px
    t = curve.knots[DEGREE + 1 :] / curve.knots[-1]
    xy = curve.control_points / np.array([width, height], dtype=np.float64)
    return np.concatenate([t[:, None], xy], axis=1).astype(np.float32)


def tokens_to_curve(tokens: np.ndarray, image_size_px: tuple[int, int]) -> BSplineCurve:
    """Inverse of curve_to_tokens (knots rescaled to [0, 1]: the curve's shape does not depend on their scale)."""
    tokens = np.asarray(tokens, dtype=np.float64)
    if tokens.ndim != 2 or tokens.shape[1] != 3 or tokens.shape[0] < DEGREE + 1:
        raise ValueError(f"need at least {DEGREE + 1} token rows of (t, x, y), got shape {tokens.shape}")
    width, height = image_size_px
    t = np.maximum.accumulate(np.clip(tokens[:, 0], 0.0, None))  # knots must not decrease
    t[-DEGREE - 1 :] = t[-1]  # clamped end
    knots = np.concatenate([np.zeros(DEGREE + 1), t])
    if knots[-1] <= 0:
        raise ValueError("token knots are all zero: no curve")
    return BSplineCurve(knots=knots, control_points=tokens[:, 1:] * np.array([width, height]))


def pad_tokens(sequences: list[np.ndarray], max_len: int = MAX_CONTROL_POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack token rows: tokens (B, L, 3), eos targets (B, L) with 1 at the last real token, mask (B, L) True = real."""
    batch = len(sequences)
    tokens = np.zeros((batch, max_len, 3), dtype=np.float32)
    eos = np.zeros((batch, max_len), dtype=np.float32)
    mask = np.zeros((batch, max_len), dtype=bool)
    for i, seq in enumerate(sequences):
        n = len(seq)
        if n > max_len:
            raise ValueError(f"sequence {i} has {n} tokens, more than max_len={max_len}")
        tokens[i, :n] = seq
        eos[i, n - 1] = 1.0
        mask[i, :n] = True
    return tokens, eos, mask
