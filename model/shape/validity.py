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

The line-response measures (sampling along the curve, support, gaps, competing line) are in
model/shape/line_support.py; the rules, the refinement safeguard and `judge` are here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.polyline import arc_lengths
from model.shape.bspline import BSplineCurve, basis_functions_numpy
from model.shape.line_support import (
    MIN_SEPARATION_PX,
    SUPPORT_SAMPLES,
    SUPPORT_Z,
    CurveEvidence,
    LineImage,
    evenly_spaced_evidence,
    evenly_spaced_support,
    inside_frame,
    resample_by_length,
)
from model.shape.refine import RefineConfig, end_on_border, sample_bilinear

# ---------------------------------------------------------------- thresholds (model-frame pixels)

MIN_SUPPORT = 0.6  # share of the curve on a line: good sim predictions p1 0.75, no-wire sim frames p95 0.42
MAX_GAP_FRACTION = 0.2  # longest unsupported run, share of the frame side (51 px at 256): good sim curves p99 40 px
MAX_GAP_SHARE = 0.3  # ... or share of the curve's own length: good sim curves p95 0.26, half-on-the-wire p5 0.30
MIN_GAP_PX = 12.0  # ... when at least this long (a few px of a short curve's end are not a lost wire)
LOST_MIN_SUPPORT = 0.3  # a long gap after this much support is a lost wire, not "no wire" (both are invalid)
MAX_AMBIGUOUS = 0.5  # share of the curve with two such lines (line_support.COMPETITOR_RATIO) beside it: good sim predictions <= 0.09
MAX_FAR_FRACTION = 0.25  # share moved beyond the refinement's reach (sum of its search widths): sim never > 0
MAX_SKIPPED_FRACTION = 0.5  # share of the curve where the refinement went past a nearer line: good sim <= 0.28
SUPPORT_LOSS = 0.15  # refined support this much below the network curve's own: the refinement made it worse
PRESENCE_MIN = 0.5  # presence probability: below even odds the network itself says there is no wire
MIN_WIRE_MAP = 0.4  # mean wire probability along the curve: a calibrated head gives ~1 on the wire, ~0 off it;
#                     0.4 leaves room for the 4x coarser grid at the wire's edges (not tuned: no trained head yet)


@dataclass(frozen=True)
class Verdict:
    valid: bool
    reason: str  # "" when valid
    support: float | None = None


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
    return _refinement_check(image, sampled, evenly_spaced_evidence(image, sampled.refined, max(config.search_px)), config)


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
    arc = arc_lengths(dense)
    if arc[-1] <= 0:
        return u, dense
    s = np.linspace(0.0, arc[-1], len(u))
    return np.interp(s, arc, u), np.stack([np.interp(s, arc, dense[:, 0]), np.interp(s, arc, dense[:, 1])], axis=1)


def _refinement_check(image: LineImage, sampled: _Sampled, refined_evidence: CurveEvidence,
                      config: RefineConfig) -> RefinementCheck:
    # The network curve's own support matters only where the refined one could lie SUPPORT_LOSS below it.
    could_lose = refined_evidence.support < 1.0 - SUPPORT_LOSS
    network_support = evenly_spaced_support(image, sampled.network) if could_lose else float("nan")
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
    inside = inside_frame(points, (frame_size_px, frame_size_px))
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
          presence: float | None = None, wire_probability: np.ndarray | None = None,
          line_image: LineImage | None = None) -> Judgement:
    """All the checks on one prediction; `gray` is the (S, S) model frame, both curves in its pixels.

    `refined` is None when no refinement ran (the network curve is judged as it is); it has the network curve's
    knots. `presence` is sigmoid(presence_logit) and `wire_probability` the (h, w) sigmoid of the wire logits,
    from a network with a wire head (None without one). `line_image`: LineImage.of(gray, refine_config) where
    the caller has it already."""
    size = int(max(gray.shape))
    image = LineImage.of(gray, refine_config) if line_image is None else line_image
    search = max(refine_config.search_px)
    sampled = _Sampled.of(network, refined, refine_config, image.shape)
    final, check = network, None
    if refined is not None:
        evidence = lines = evenly_spaced_evidence(image, sampled.refined, search)
        check = _refinement_check(image, sampled, evidence, refine_config)
        if check.accepted:
            final = refined
        else:
            evidence = evenly_spaced_evidence(image, sampled.network, search)
    else:
        evidence = lines = evenly_spaced_evidence(image, sampled.network, search)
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
