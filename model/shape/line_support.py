"""The line response under a curve: how strongly the image shows a thin dark line along it (model/shape/validity.py
turns these measures into its verdicts; its docstring, points 1 and 2, describes them).

The frame is blurred at the wire's scale and its response's median and robust spread (1.4826 x MAD) taken over
the whole frame (`LineImage`); the response is sampled along the normals of points spread evenly along a curve
(`profile_z`, two-sided: darker than both sides, so an edge does not count), and gives the curve's support,
longest unsupported gap and competing line (`curve_evidence`). All in the model's input frame's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import uniform_filter1d

from common.polyline import resample_even
from model.shape.refine import RefineConfig, sample_bilinear

# ---------------------------------------------------------------- measures (model-frame pixels)

SUPPORT_SAMPLES = 200  # points along the curve: < 1.5 px apart on a full-length wire at 256 px
SUPPORT_TOLERANCE_PX = 1.0  # the refined curve lies within about 0.5 px of the wire; 1 px leaves slack, no more
PROFILE_STEP_PX = 0.5  # spacing of the samples along the normal (a 1 px wire blurred at 0.8 px is ~2 px wide)
SIDE_PX = 2.5  # a line is darker than the image this far to both sides (an edge only than one side)
SMOOTH_PX = 6.0  # response averaged along the curve over this length: ~1.7x less noise, a wire keeps its height
SUPPORT_Z = 3.0  # robust sigmas: along sim wires the median is 6-21, under curves on no-wire sim frames about 1
SMOOTH_SAMPLES = 7  # majority vote over about 5 px of curve, so one noisy point neither opens nor closes a gap
MIN_SEPARATION_PX = 3.0  # a second peak nearer than this is the same line (its side lobes lie at ~2.5 px)
COMPETITOR_RATIO = 0.7  # a second line at least this strong counts as "about as strong"
SIGMA_FLOOR = 1e-3  # robust spread never below this (frame in [-1, 1]): flat or quantised regions have MAD 0


@dataclass(frozen=True)
class CurveEvidence:
    """What the image says about one curve (model-frame pixels)."""

    support: float  # supported share of the in-frame curve length, [0, 1]
    longest_gap_px: float  # longest unsupported run along the curve
    ambiguous: float  # share of the curve with two about equally strong lines along its normal, [0, 1]
    competitor_px: float  # median distance between those two lines (0 when none)
    length_px: float  # in-frame curve length
    z: np.ndarray  # (K,) line response (robust sigmas) at each in-frame sample
    profile: tuple | None = None  # (points (K, 2), normals (K, 2), offsets (D,), z (K, D), inside mask): reused


def resample_by_length(points: np.ndarray, num: int = SUPPORT_SAMPLES) -> np.ndarray:
    """(M, 2) polyline -> (num, 2) points evenly spaced along its length."""
    return resample_even(points, num)


def _normals(points: np.ndarray) -> np.ndarray:
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-9
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _robust(values: np.ndarray) -> tuple[float, float]:
    """(median, 1.4826 x median absolute deviation) of the values."""
    median = float(np.median(values))
    return median, 1.4826 * float(np.median(np.abs(values - median)))


@dataclass(frozen=True)
class LineImage:
    """The model frame prepared for the checks: blurred at the wire's own scale (the refinement's narrow
    Gaussian), and the median and robust spread of the line response over the whole frame (`profile_z`)."""

    blurred: np.ndarray  # (S, S) float32
    median: float
    sigma: float

    @classmethod
    def of(cls, gray: np.ndarray, config: RefineConfig) -> LineImage:
        """The background statistics: the line response across the columns, averaged over SMOOTH_PX down
        them, and the same across the rows, on every 4th line and every 2nd pixel (8,000 samples each way);
        exactly flat pixels (a saturated or masked area, e.g. outside a round detector field) are left out:
        they are no evidence of the noise."""
        blurred = cv2.GaussianBlur(np.asarray(gray, dtype=np.float32), (0, 0), config.narrow_sigma_px)
        box = (1, max(1, int(round(SMOOTH_PX / 2))))  # along every second line: SMOOTH_PX
        samples = []
        for image in (blurred[::2], np.ascontiguousarray(blurred.T[::2])):  # across columns, then across rows
            left = 0.5 * (image[:, 0:-5] + image[:, 1:-4])  # SIDE_PX (2.5 px) to one side, from two pixels
            right = 0.5 * (image[:, 5:] + image[:, 4:-1])
            response = np.minimum(left, right) - 0.5 * (image[:, 2:-3] + image[:, 3:-2])
            smooth = cv2.blur(response, box)[::2, ::2]  # every 4th line, every 2nd pixel: 8k samples
            flat = cv2.blur(np.abs(response), box)[::2, ::2] <= 1e-7
            samples.append(smooth[~flat])
        values = np.concatenate(samples)
        median, sigma = _robust(values) if values.size else (0.0, 0.0)
        return cls(blurred, median, max(sigma, SIGMA_FLOOR))

    @property
    def shape(self) -> tuple[int, int]:
        return self.blurred.shape


def profile_z(image: LineImage, points: np.ndarray, normal: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(K, D) line response along the normals of a curve's points (K, 2) at `offsets` (spaced PROFILE_STEP_PX),
    in robust sigmas of the frame's.

    The response at an offset is how much darker the image is there than SIDE_PX to either side, the smaller
    of the two: a thin dark line is darker than both sides, a dark-to-bright edge than one side only. It is
    averaged along the curve over about SMOOTH_PX (a line is coherent along its length, noise is not), as the
    frame's statistics were (LineImage.of), so the two compare."""
    side = int(round(SIDE_PX / PROFILE_STEP_PX))
    wide = np.concatenate([offsets[0] - PROFILE_STEP_PX * np.arange(side, 0, -1), offsets,
                           offsets[-1] + PROFILE_STEP_PX * np.arange(1, side + 1)])
    values = sample_bilinear(image.blurred, points[:, None, :] + wide[None, :, None] * normal[:, None, :])
    count = len(offsets)
    profile = np.minimum(values[:, :count], values[:, 2 * side:]) - values[:, side:side + count]  # (K, D)
    spacing = float(np.linalg.norm(np.diff(points, axis=0), axis=1).mean()) if len(points) > 1 else 1.0
    window = int(np.clip(round(SMOOTH_PX / max(spacing, 1e-6)), 1, len(points)))
    if window > 1:
        profile = uniform_filter1d(profile, window, axis=0, mode="nearest")
    return (profile - image.median) / image.sigma


def _runs(flags: np.ndarray) -> int:
    """Length of the longest run of True."""
    best = run = 0
    for flag in flags:
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def _majority(flags: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(flags) < window:
        return flags
    kernel = np.ones(window) / window
    return np.convolve(flags.astype(np.float64), kernel, mode="same") >= 0.5


def curve_evidence(image: LineImage, curve_px: np.ndarray, search_px: float) -> CurveEvidence:
    """Support, longest gap and competing lines of a curve (any (M, 2) polyline in the model frame's pixels);
    `search_px`: how far along the normals to look for competing lines (the refinement's widest search)."""
    return evenly_spaced_evidence(image, resample_by_length(curve_px), search_px)


def inside_frame(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    height, width = shape
    return (points[:, 0] >= 0) & (points[:, 0] <= width) & (points[:, 1] >= 0) & (points[:, 1] <= height)


def evenly_spaced_evidence(image: LineImage, points: np.ndarray, search_px: float) -> CurveEvidence:
    """curve_evidence of points (K, 2) already spaced evenly along the curve."""
    spacing = float(np.linalg.norm(points[1] - points[0])) if len(points) > 1 else 0.0
    inside = inside_frame(points, image.shape)
    points = points[inside]
    if len(points) < 2 or spacing <= 0:
        return CurveEvidence(0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(0))
    offsets = np.arange(-search_px, search_px + 1e-9, PROFILE_STEP_PX)
    normal = _normals(points)
    z = profile_z(image, points, normal, offsets)
    near = np.abs(offsets) <= SUPPORT_TOLERANCE_PX + 1e-9
    own = z[:, near].max(axis=1)
    supported = own > SUPPORT_Z
    gap_samples = _runs(~_majority(supported, SMOOTH_SAMPLES))
    # Competing lines: the two strongest local maxima of each normal profile, at least MIN_SEPARATION_PX apart.
    # Where the curve lies on one of two equal lines, or between them (where the refinement ends when both pull
    # equally), both count; the curve's own position does not matter.
    peak = np.full_like(z, -np.inf)
    inner = (z[:, 1:-1] >= z[:, :-2]) & (z[:, 1:-1] >= z[:, 2:])
    peak[:, 1:-1] = np.where(inner, z[:, 1:-1], -np.inf)
    rows = np.arange(len(points))
    first = peak.argmax(axis=1)
    first_z = peak[rows, first]
    others = np.where(np.abs(offsets[None, :] - offsets[first][:, None]) >= MIN_SEPARATION_PX, peak, -np.inf)
    second = others.argmax(axis=1)
    second_z = others[rows, second]
    competing = (second_z > SUPPORT_Z) & (second_z >= COMPETITOR_RATIO * first_z)
    separation = np.abs(offsets[first] - offsets[second])
    return CurveEvidence(
        support=float(supported.mean()),
        longest_gap_px=gap_samples * spacing,
        ambiguous=float(competing.mean()),
        competitor_px=float(np.median(separation[competing])) if competing.any() else 0.0,
        length_px=spacing * (len(points) - 1),
        z=own,
        profile=(points, normal, offsets, z, inside),
    )


def evenly_spaced_support(image: LineImage, points: np.ndarray) -> float:
    """Only the support share of points (K, 2) spaced evenly along a curve (a narrow profile: cheap)."""
    inside = inside_frame(points, image.shape)
    if inside.sum() < 2:
        return 0.0
    points = points[inside]
    offsets = np.arange(-SUPPORT_TOLERANCE_PX, SUPPORT_TOLERANCE_PX + 1e-9, PROFILE_STEP_PX)
    return float(np.mean(profile_z(image, points, _normals(points), offsets).max(axis=1) > SUPPORT_Z))
