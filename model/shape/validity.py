"""Is the predicted wire really in the image? The evidence behind a ShapePrediction's `valid` flag.

The network draws a wire on every frame, also on frames without one, and its end-of-sequence confidence says
nothing about that (static/MODEL_CARD_splineformer.md). These checks look at the image under the final curve,
in the model's input frame (S x S, where the refinement works too), and at the wire head's outputs when the
network has one. Pure numpy / cv2 / scipy, at about the refinement's own cost (~3 ms per 256 px frame).

1. Image support. The line response (`profile_z`: how much darker the frame, blurred at the wire's scale, is
   than SIDE_PX to either side, the smaller of the two, so that an edge does not count) is sampled along the
   normals of 200 points spread evenly along the curve, averaged along the curve over SMOOTH_PX and divided by
   the robust spread (1.4826 x MAD) of the same averaged response over the frame (`LineImage`). A point is
   supported when the best value within +-SUPPORT_TOLERANCE_PX exceeds SUPPORT_Z. `support` is the supported
   share of the curve's length inside the frame; the longest unsupported run (isolated hits and misses voted
   away over SMOOTH_SAMPLES) is the gap. A gap longer than MAX_GAP_FRACTION of the frame side, or than
   MAX_GAP_SHARE of the curve (and at least MIN_GAP_PX), after at least LOST_MIN_SUPPORT of support: "wire
   lost along the curve"; else support below MIN_SUPPORT: "no wire under the curve". A random curve on a
   noisy, textured frame stays below MIN_SUPPORT: the refinement can bend a spline onto a few noise peaks,
   not along most of its length, and an edge (bone, a contrast-filled vessel) is not a line.
2. Competing line. Along each point's normal, within the refinement's widest search, the two strongest local
   maxima at least MIN_SEPARATION_PX apart; where both are supported and the weaker reaches COMPETITOR_RATIO of
   the stronger, the point is ambiguous: the refinement may snap onto either, or end between them. Ambiguous
   on more than MAX_AMBIGUOUS of the curve: "ambiguous" (checked before the support: there are lines there).
3. Refinement safeguard (`refinement_verdict`). The refined and the network curve share their knots, so they
   are compared at equal parameters: the network curve's offset along the refined curve's normal is how far the
   refinement moved it. Moved further than the refinement can reach (the sum of its search widths) on more than
   MAX_FAR_FRACTION, or past a supported line lying nearer the network curve on more than MAX_SKIPPED_FRACTION:
   it jumped to another line; the network curve is kept and the prediction is invalid ("refinement moved onto
   another line"). Refined support more than SUPPORT_LOSS below the network curve's own: the refinement is
   dropped and the network curve judged instead.
4. Network signals (a network built with `wire_head`): presence probability below PRESENCE_MIN is "no wire";
   the mean wire probability along the curve below MIN_WIRE_MAP is "no wire under the curve".

Thresholds were chosen on simulator frames: the shipped model on validation anatomies 800000-800007 (777
frames, every 4th step of `splineformer simulate --seed 800000 --episodes 8 --every 4`), the same anatomies
rendered without a wire (96 frames), random, displaced and half-on-the-wire curves refined on them, and on
drawn synthetic cases; never on the real frames of shared/data/real/, which only report what the rule does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import uniform_filter1d

from model.shape.bspline import BSplineCurve, basis_functions_numpy
from model.shape.refine import RefineConfig, end_on_border, sample_bilinear

# ---------------------------------------------------------------- thresholds (model-frame pixels)

SUPPORT_SAMPLES = 200  # points along the curve: < 1.5 px apart on a full-length wire at 256 px
SUPPORT_TOLERANCE_PX = 1.0  # the refined curve lies within about 0.5 px of the wire; 1 px leaves slack, no more
PROFILE_STEP_PX = 0.5  # spacing of the samples along the normal (a 1 px wire blurred at 0.8 px is ~2 px wide)
SIDE_PX = 2.5  # a line is darker than the image this far to both sides (an edge only than one side)
SMOOTH_PX = 6.0  # response averaged along the curve over this length: ~1.7x less noise, a wire keeps its height
SUPPORT_Z = 3.0  # robust sigmas: along sim wires the median is 6-21, under curves on no-wire sim frames about 1
MIN_SUPPORT = 0.6  # share of the curve on a line: good sim predictions p1 0.75, no-wire sim frames p95 0.42
SMOOTH_SAMPLES = 7  # majority vote over about 5 px of curve, so one noisy point neither opens nor closes a gap
MAX_GAP_FRACTION = 0.2  # longest unsupported run, share of the frame side (51 px at 256): good sim curves p99 40 px
MAX_GAP_SHARE = 0.3  # ... or share of the curve's own length: good sim curves p95 0.26, half-on-the-wire p5 0.30
MIN_GAP_PX = 12.0  # ... when at least this long (a few px of a short curve's end are not a lost wire)
LOST_MIN_SUPPORT = 0.3  # a long gap after this much support is a lost wire, not "no wire" (both are invalid)
MIN_SEPARATION_PX = 3.0  # a second peak nearer than this is the same line (its side lobes lie at ~2.5 px)
COMPETITOR_RATIO = 0.7  # a second line at least this strong counts as "about as strong"
MAX_AMBIGUOUS = 0.5  # share of the curve with two such lines beside it: good sim predictions <= 0.09
MAX_FAR_FRACTION = 0.25  # share moved beyond the refinement's reach (sum of its search widths): sim never > 0
MAX_SKIPPED_FRACTION = 0.5  # share of the curve where the refinement went past a nearer line: good sim <= 0.28
SUPPORT_LOSS = 0.15  # refined support this much below the network curve's own: the refinement made it worse
PRESENCE_MIN = 0.5  # presence probability: below even odds the network itself says there is no wire
MIN_WIRE_MAP = 0.4  # mean wire probability along the curve: a calibrated head gives ~1 on the wire, ~0 off it;
#                     0.4 leaves room for the 4x coarser grid at the wire's edges (not tuned: no trained head yet)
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


@dataclass(frozen=True)
class Verdict:
    valid: bool
    reason: str  # "" when valid
    support: float | None = None


def resample_by_length(points: np.ndarray, num: int = SUPPORT_SAMPLES) -> np.ndarray:
    """(M, 2) polyline -> (num, 2) points evenly spaced along its length."""
    points = np.asarray(points, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if arc[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    s = np.linspace(0.0, arc[-1], num)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=1)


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
    return _evidence(image, resample_by_length(curve_px), search_px)


def _inside(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    height, width = shape
    return (points[:, 0] >= 0) & (points[:, 0] <= width) & (points[:, 1] >= 0) & (points[:, 1] <= height)


def _evidence(image: LineImage, points: np.ndarray, search_px: float) -> CurveEvidence:
    """curve_evidence of points (K, 2) already spaced evenly along the curve."""
    spacing = float(np.linalg.norm(points[1] - points[0])) if len(points) > 1 else 0.0
    inside = _inside(points, image.shape)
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


def _support(image: LineImage, points: np.ndarray) -> float:
    """Only the support share of points (K, 2) spaced evenly along a curve (a narrow profile: cheap)."""
    inside = _inside(points, image.shape)
    if inside.sum() < 2:
        return 0.0
    points = points[inside]
    offsets = np.arange(-SUPPORT_TOLERANCE_PX, SUPPORT_TOLERANCE_PX + 1e-9, PROFILE_STEP_PX)
    return float(np.mean(profile_z(image, points, _normals(points), offsets).max(axis=1) > SUPPORT_Z))


@dataclass(frozen=True)
class RefinementCheck:
    accepted: bool  # keep the refined curve
    jumped: bool  # not accepted because it moved onto another line (the prediction is then invalid)
    moved_px: float  # 90th percentile of how far the refinement moved the curve along its normal
    far_fraction: float  # share of the curve moved further than the refinement can reach
    skipped_fraction: float  # share of the curve where it went past a nearer supported line
    network_support: float  # the network curve's own support (nan where not needed: refined support >= 0.85)


def refinement_verdict(image: LineImage, network: BSplineCurve, refined: BSplineCurve,
                       config: RefineConfig) -> RefinementCheck:
    """Whether the refinement of `network` into `refined` (the same knots) may be trusted (module docstring, 3)."""
    sampled = _Sampled.of(network, refined, config, image.shape)
    return _refinement_check(image, sampled, _evidence(image, sampled.refined, max(config.search_px)), config)


@dataclass(frozen=True)
class _Sampled:
    """Both curves at SUPPORT_SAMPLES points from one B-spline basis (they share their knots): the refined curve
    evenly along its length, the network curve with its far end on the border (the refinement's first step) at
    the same parameters, and the network curve as it is, evenly along its own length."""

    refined: np.ndarray | None  # (K, 2)
    base_at_refined: np.ndarray | None  # (K, 2) where the refined points started from
    network: np.ndarray  # (K, 2)

    @classmethod
    def of(cls, network: BSplineCurve, refined: BSplineCurve | None, config: RefineConfig,
           shape: tuple[int, int]) -> _Sampled:
        u = np.linspace(network.t_start, network.t_end, SUPPORT_SAMPLES)
        basis = basis_functions_numpy(network.knots, u, network.degree)
        network_even = _even(basis @ network.control_points, u)[1]
        if refined is None:
            return cls(None, None, network_even)
        if not np.array_equal(network.knots, refined.knots):
            raise ValueError("the refined curve must keep the network curve's knots")
        base = network.control_points
        if config.end_on_border:  # the refinement's first step, not a move onto anything
            base = end_on_border(base, (shape[1], shape[0]))
        even_u, refined_even = _even(basis @ refined.control_points, u)
        base_dense = basis @ base
        base_at = np.stack([np.interp(even_u, u, base_dense[:, 0]), np.interp(even_u, u, base_dense[:, 1])], axis=1)
        return cls(refined_even, base_at, network_even)


def _even(dense: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curve points (N, 2) at parameters u -> parameters and points (N, 2) evenly spaced along its length."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    if arc[-1] <= 0:
        return u, dense
    s = np.linspace(0.0, arc[-1], len(u))
    return np.interp(s, arc, u), np.stack([np.interp(s, arc, dense[:, 0]), np.interp(s, arc, dense[:, 1])], axis=1)


def _refinement_check(image: LineImage, sampled: _Sampled, refined_evidence: CurveEvidence,
                      config: RefineConfig) -> RefinementCheck:
    # The network curve's own support matters only where the refined one could lie SUPPORT_LOSS below it.
    could_lose = refined_evidence.support < 1.0 - SUPPORT_LOSS
    network_support = _support(image, sampled.network) if could_lose else float("nan")
    lost = could_lose and refined_evidence.support < network_support - SUPPORT_LOSS
    if refined_evidence.profile is None:
        return RefinementCheck(not lost, False, 0.0, 0.0, 0.0, network_support)
    points, normal, offsets, z, inside = refined_evidence.profile
    offset = np.einsum("ij,ij->i", sampled.base_at_refined[inside] - points, normal)  # where the network curve was
    moved = np.abs(offset)
    far_fraction = float(np.mean(moved > sum(config.search_px)))  # each pass moves a point at most its width
    # A supported line at least MIN_SEPARATION_PX nearer to where the network curve was than the refined curve.
    peak = np.zeros_like(z, dtype=bool)
    peak[:, 1:-1] = (z[:, 1:-1] >= z[:, :-2]) & (z[:, 1:-1] >= z[:, 2:])
    nearer = np.abs(offsets[None, :] - offset[:, None]) < moved[:, None] - MIN_SEPARATION_PX
    skipped = (peak & nearer & (z > SUPPORT_Z)).any(axis=1) & (moved > MIN_SEPARATION_PX)
    skipped_fraction = float(np.mean(skipped))
    jumped = far_fraction > MAX_FAR_FRACTION or skipped_fraction > MAX_SKIPPED_FRACTION
    return RefinementCheck(not (jumped or lost), jumped, float(np.percentile(moved, 90)), far_fraction,
                           skipped_fraction, network_support)


def wire_map_support(wire_probability: np.ndarray, curve_px: np.ndarray, frame_size_px: int) -> float:
    """Mean wire probability (a (h, w) grid over the whole model frame) along the curve (model-frame pixels)."""
    grid_h, grid_w = wire_probability.shape
    points = resample_by_length(curve_px)
    inside = _inside(points, (frame_size_px, frame_size_px))
    if not inside.any():
        return 0.0
    scaled = points[inside] * np.array([grid_w / frame_size_px, grid_h / frame_size_px])
    return float(sample_bilinear(np.asarray(wire_probability, np.float32), scaled).mean())


def sigmoid(x) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


def ambiguity_reason(evidence: CurveEvidence) -> str:
    return f"ambiguous: a second line within {evidence.competitor_px:.0f} px on {evidence.ambiguous:.0%} of the curve"


def image_verdict(evidence: CurveEvidence, frame_size_px: int) -> Verdict:
    """The image rules (module docstring 1 and 2) on a curve's evidence."""
    if evidence.ambiguous > MAX_AMBIGUOUS:
        return Verdict(False, ambiguity_reason(evidence), evidence.support)
    gap = evidence.longest_gap_px
    lost = gap > MAX_GAP_FRACTION * frame_size_px or (gap >= MIN_GAP_PX and gap > MAX_GAP_SHARE * evidence.length_px)
    if evidence.support < MIN_SUPPORT and not (lost and evidence.support >= LOST_MIN_SUPPORT):
        return Verdict(False, f"no wire under the curve (support {evidence.support:.2f})", evidence.support)
    if lost:
        return Verdict(False, f"wire lost along the curve ({gap:.0f} px unsupported, "
                              f"support {evidence.support:.2f})", evidence.support)
    return Verdict(True, "", evidence.support)


@dataclass(frozen=True)
class Judgement:
    """The validity check of one prediction, in the model frame."""

    curve: BSplineCurve  # the curve to report: the refined one, or the network's when the refinement was dropped
    valid: bool
    reason: str
    support: float | None
    presence: float | None
    wire_support: float | None
    refinement: RefinementCheck | None
    evidence: CurveEvidence  # of `curve`


def judge(gray: np.ndarray, network: BSplineCurve, refined: BSplineCurve | None, refine_config: RefineConfig,
          presence: float | None = None, wire_probability: np.ndarray | None = None) -> Judgement:
    """All the checks on one prediction; `gray` is the (S, S) model frame, both curves in its pixels.

    `refined` is None when no refinement ran (the network curve is judged as it is); it has the network curve's
    knots. `presence` is sigmoid(presence_logit) and `wire_probability` the (h, w) sigmoid of the wire logits,
    from a network with a wire head (None without one)."""
    size = int(max(gray.shape))
    image = LineImage.of(gray, refine_config)
    search = max(refine_config.search_px)
    sampled = _Sampled.of(network, refined, refine_config, image.shape)
    final, check = network, None
    if refined is not None:
        evidence = lines = _evidence(image, sampled.refined, search)
        check = _refinement_check(image, sampled, evidence, refine_config)
        if check.accepted:
            final = refined
        else:
            evidence = _evidence(image, sampled.network, search)
    else:
        evidence = lines = _evidence(image, sampled.network, search)
    wire_support = None if wire_probability is None else wire_map_support(wire_probability, final.sample(200), size)

    def result(valid: bool, reason: str) -> Judgement:
        return Judgement(final, valid, reason, evidence.support, presence, wire_support, check, evidence)

    if presence is not None and presence < PRESENCE_MIN:
        return result(False, f"no wire (presence {presence:.2f})")
    if lines.ambiguous > MAX_AMBIGUOUS:  # two equal lines: any jump between them is the ambiguity's doing
        return result(False, ambiguity_reason(lines))
    if check is not None and check.jumped:
        return result(False, f"refinement moved onto another line ({check.moved_px:.0f} px)")
    verdict = image_verdict(evidence, size)
    if verdict.valid and wire_support is not None and wire_support < MIN_WIRE_MAP:
        return result(False, f"no wire under the curve (wire map {wire_support:.2f})")
    return result(verdict.valid, verdict.reason)


def wire_probability_map(wire_logits) -> np.ndarray | None:
    """(h, w) logits (numpy or torch) -> float32 probabilities; None stays None."""
    if wire_logits is None:
        return None
    if hasattr(wire_logits, "detach"):
        wire_logits = wire_logits.detach().float().cpu().numpy()
    return sigmoid(wire_logits).astype(np.float32)


def to_frame(grid: np.ndarray, frame_hw: tuple[int, int]) -> np.ndarray:
    """A (h, w) map over the whole model frame -> (H, W) float32 over the input frame (bilinear)."""
    height, width = frame_hw
    return cv2.resize(np.asarray(grid, np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
