"""Inference API for the console and the policy: a frame of any size/dtype/channels in, the guidewire spline,
tip, EOS confidence, attention maps and pooled features out (in the INPUT frame's pixel coordinates).

    predictor = ShapePredictor.load()            # the shipped static/splineformer_small.* on the CPU
    prediction = predictor.predict(frame)        # (H, W) or (H, W, 1|3|4), uint8 / uint16 / float
    prediction.curve_px, prediction.tip_px, prediction.cross_attention, prediction.pooled_features

Frames are converted to one channel (the mean of the colour channels, so RGB and BGR give the same result;
an alpha channel is dropped), scaled to [0, 1] (uint8 / 255, uint16 / 65535, floats as they are when within
[0, 1], else / 255), resized to the model's square input and normalised to [-1, 1]. Non-square frames are
resized anisotropically and the outputs are mapped back with separate x and y scales.

`valid` says whether the spline may be trusted: a usable curve (finite, ended within max_tokens, at least 2 %
of the frame long, tip inside), and the image evidence of model/shape/validity.py in the model frame: a thin
dark line under most of the curve without a long gap, no second line about as strong beside it, a refinement
that did not jump onto another line (then the network's own curve is returned, invalid), and, for a network
with a wire head, its presence probability and wire map agreeing. `reason` says which rule failed.

A network whose curve comes from its wire map (`curve_source="wire_map"`, the real preset) runs no token
decoder: its tokens are the B-spline fitted to the map's traced wire (model/shape/wire_trace.py), refined and
checked as above; its presence is the map's mean probability along that wire, `eos_confidence` the same
number, and its attention rows are the tip heatmap (row 0) and the wire map (every other control point).
A map with no wire long enough gives `valid: false`, "no wire in the wire map".
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.defaults import SHAPE_CHECKPOINT
from model.shape.attention import (
    DEFAULT_DISCARD_RATIO,
    cross_attention_maps,
    encoder_attention_map,
    grid_to_frame,
)
from model.shape.bspline import tokens_to_curve
from model.shape.fast_path import fast_model
from model.shape.field_of_view import field_mask
from model.shape.line_support import LineImage
from model.shape.network import Generation
from model.shape.refine import RefineConfig, refine_tokens
from model.shape.validity import judge, sigmoid, to_frame, wire_probability_map
from model.shape.wire_trace import WireTrace, trace_wire

DEFAULT_REFINE = RefineConfig()  # frozen: safe to share

CURVE_SAMPLES = 200
MAX_RIVAL_RATIO = 0.5  # a second entering path of the wire map with this share of the wire's evidence: ambiguous
MAX_CONTINUATION_FRACTION = 20 / 1024  # a fainter line going on this far past a traced tip (share of the frame): the
#   tip may lie further on (simulator validation frames: 1 of 35 good valid predictions, 29 of 136 bad ones)


@dataclass(frozen=True)
class ShapePrediction:
    """One frame's spline and what the console shows next to it. Pixel arrays are in the input frame."""

    tokens: np.ndarray  # (n, 3) float32 (t, x, y) in [0, 1] of the model frame
    control_points_px: np.ndarray  # (n, 2) float64 (x, y) input pixels
    knots: np.ndarray  # (n + 4,) float64 clamped knot vector in [0, 1]
    curve_px: np.ndarray  # (M, 2) float64 dense polyline, tip first, input pixels
    tip_px: np.ndarray  # (2,) float64 (x, y) input pixels
    eos_confidence: float  # sigmoid(EOS) after the last token
    valid: bool  # False when the spline should not be trusted (see reason)
    reason: str  # "" when valid, else why not
    encoder_attention: np.ndarray | None  # (H, W) float32 in [0, 1] (or attention_hw); None when attention=False
    cross_attention: np.ndarray | None  # (n, H, W) float32 in [0, 1], row 0 = tip heatmap; None when attention=False
    pooled_features: np.ndarray  # (d,) float32 mean-pooled encoder output (policy input)
    latency_ms: float  # wall time of this prediction (share of the batch for predict_batch)
    presence: float | None = None  # sigmoid(presence_logit): a wire in the frame; None without a wire head
    wire_map: np.ndarray | None = None  # (H, W) float32 wire probability in the input frame; None without a wire head
    support: float | None = None  # share of the curve on a thin dark line (validity.py); None when not checked
    trace: WireTrace | None = None  # the wire-map trace of a curve_source "wire_map" model (model frame px)


def to_gray_unit(image: np.ndarray) -> np.ndarray:
    """Any supported frame -> (H, W) float32 in [0, 1]; a frame that cannot be used raises ValueError."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"frame must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"frame is empty (shape {image.shape})")
    if image.ndim == 3 and image.shape[2] in (1, 3, 4):
        channels = image[..., :3] if image.shape[2] == 4 else image
    elif image.ndim == 2:
        channels = image[..., None]
    else:
        raise ValueError(f"frame must be (H, W) or (H, W, 1|3|4), got shape {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ValueError(f"frame is too small ({image.shape[1]}x{image.shape[0]}), need at least 16x16")
    if image.dtype == np.bool_ or not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise ValueError(f"frame dtype {image.dtype} is not supported (use uint8, uint16 or float)")
    gray = channels.astype(np.float32).mean(axis=2)
    if not np.all(np.isfinite(gray)):
        raise ValueError("frame contains NaN or infinity")
    if image.dtype == np.uint8:
        gray /= 255.0
    elif image.dtype == np.uint16:
        gray /= 65535.0
    elif np.issubdtype(image.dtype, np.integer) or gray.max() > 1.0:
        gray /= 255.0
    if float(gray.max() - gray.min()) < 1e-6:
        raise ValueError(f"frame is constant (every pixel {float(gray.flat[0]):.4g}): nothing to see")
    return np.clip(gray, 0.0, 1.0)


def _resized(gray: np.ndarray, size_px: int) -> np.ndarray:
    """(H, W) float32 -> (S, S): area average when shrinking, bilinear when enlarging."""
    if gray.shape == (size_px, size_px):
        return gray
    shrink = gray.shape[0] > size_px or gray.shape[1] > size_px
    return cv2.resize(gray, (size_px, size_px), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def model_input(image: np.ndarray, size_px: int) -> np.ndarray:
    """Any supported frame -> the network's (S, S) float32 input in [-1, 1] (ValueError as to_gray_unit).

    A 2-D uint8 or uint16 frame (every live source's) is shrunk before it is scaled: the same numbers
    (within float rounding) at a sixteenth of the float work for a 1024 frame at 256."""
    if (isinstance(image, np.ndarray) and image.ndim == 2 and image.dtype in (np.uint8, np.uint16)
            and min(image.shape) >= 16):
        low, high = cv2.minMaxLoc(image)[:2]
        if high > low:
            full_scale = 255.0 if image.dtype == np.uint8 else 65535.0
            gray = _resized(image.astype(np.float32), size_px)
            return gray * np.float32(2.0 / full_scale) - np.float32(1.0)  # (g / full_scale - 0.5) / 0.5
    return (_resized(to_gray_unit(image), size_px) - 0.5) / 0.5  # any other frame (and the errors)


class ShapePredictor:
    """Wraps a SplineFormer in eval mode; thread-unsafe (one inference thread owns it)."""

    def __init__(
        self,
        model,
        document: dict | None = None,
        device: str = "cpu",
        discard_ratio: float = DEFAULT_DISCARD_RATIO,
        checkpoint_path: Path | None = None,
        refine: RefineConfig | None = DEFAULT_REFINE,
        image_check: bool = True,
        fast: bool = False,
    ):
        model = model.to(device).eval()
        self.model = fast_model(model) if fast else model  # model/shape/fast_path.py: int8 encoder, folded convs
        self.refine = refine  # None: the network's spline as it is (model/shape/refine.py)
        self.image_check = image_check  # False: `valid` from the curve alone, without the image evidence
        self.checkpoint_path = checkpoint_path
        self.document = document or {}
        self.device = torch.device(device)
        self.discard_ratio = discard_ratio
        self.config = model.config

    @classmethod
    def load(
        cls, path: str | Path | None = None, device: str = "cpu", refine: RefineConfig | None = DEFAULT_REFINE,
        image_check: bool = True, fast: bool = False,
    ) -> ShapePredictor:
        """From a checkpoint (default: the shipped static/splineformer_small.safetensors); `fast`: the CPU fast
        path of model/shape/fast_path.py (outputs within its tested tolerance of the float model)."""
        if path is None:
            path = SHAPE_CHECKPOINT
        model, document = load_checkpoint(path, device=device)
        if document["model"] != "splineformer":
            raise ValueError(f"checkpoint {path} holds a {document['model']!r} model, not a SplineFormer")
        return cls(model, document, device, checkpoint_path=Path(path), refine=refine, image_check=image_check,
                   fast=fast)

    @property
    def image_size_px(self) -> int:
        return self.config.image_size_px

    def preprocess(self, image: np.ndarray) -> torch.Tensor:
        """(H, W[, C]) frame -> (1, S, S) float32 in [-1, 1]."""
        return torch.from_numpy(model_input(image, self.image_size_px))[None]

    def predict(self, image: np.ndarray, attention: bool = True) -> ShapePrediction:
        return self.predict_batch([image], attention=attention)[0]

    @torch.inference_mode()
    def predict_batch(self, images: list[np.ndarray], attention: bool = True,
                      attention_hw: tuple[int, int] | None = None) -> list[ShapePrediction]:
        """Batched prediction; each frame may have its own size. The attention maps cover the frame at its own
        size, or at `attention_hw` (H, W) where given (the console's 64 x 64: maps of a 1024 frame made at full
        size cost more than the model itself)."""
        if len(images) == 0:
            return []
        start = time.perf_counter()
        batch = torch.stack([self.preprocess(image) for image in images]).to(self.device)
        traced = getattr(self.config, "curve_source", "decoder") == "wire_map"
        generation = self._map_generation(batch, attention) if traced else self.model.generate(batch, need_weights=attention)
        pooled = self.model.pooled_features(generation.memory).float().cpu().numpy()
        tokens = generation.tokens.float().cpu().numpy()
        lengths = generation.lengths.cpu().numpy()
        eos = generation.eos_prob.float().cpu().numpy()
        presence_logits = _network_output(generation, "presence_logit")  # (B,) with a wire head, else None
        wire_logits = _network_output(generation, "wire_logits")  # (B, S/4, S/4) with a wire head, else None
        results = []
        for i, image in enumerate(images):
            height, width = image.shape[:2]
            n = int(lengths[i])
            presence = None if presence_logits is None else float(sigmoid(float(presence_logits[i])))
            wire_grid = None if wire_logits is None else wire_probability_map(wire_logits[i])
            network, eos_confidence = tokens[i, :n], float(eos[i, n - 1])
            invalid_because = None  # a verdict that comes before the curve's own rules
            trace = None
            if traced:
                frame = batch[i, 0].float().cpu().numpy()  # (S, S) in [-1, 1]
                line_image = LineImage.of(frame, self.refine or DEFAULT_REFINE)  # the tracker's and the check's
                trace = trace_wire(wire_grid, generation.tip_heatmap[i].float().cpu().numpy(), self.image_size_px,
                                   self.config.max_tokens, field_inside=field_mask((frame + 1.0) / 2.0),
                                   line_image=line_image)
                if trace is None:  # a point at the CNN's tip stands for the curve
                    presence = eos_confidence = float(wire_grid.max())
                    own = np.repeat(network[:1], 4, axis=0)
                    own[:, 0] = np.linspace(0.25, 1.0, 4)
                    checked, invalid_because = None, f"no wire in the wire map (peak {presence:.2f})"
                else:
                    network, presence = trace.tokens, trace.mean_probability
                    eos_confidence = presence
                    own, checked = self._refine_and_check(frame, network, presence, wire_grid, line_image)
                    if not trace.enters_field:
                        invalid_because = "the traced wire does not reach the X-ray field's edge"
                    elif trace.tip_at_edge:
                        invalid_because = "the traced line runs from the field's edge to its edge: no tip inside the field"
                    elif trace.continues_px >= MAX_CONTINUATION_FRACTION * self.image_size_px:
                        invalid_because = ("the tip may lie further on: a fainter line continues past it "
                                           f"({trace.continues_px * width / self.image_size_px:.0f} px)")
                    elif trace.rival_ratio >= MAX_RIVAL_RATIO:
                        invalid_because = ("ambiguous: another line enters the field about as strongly as the wire "
                                           f"({trace.rival_ratio:.0%} of its wire-map evidence)")
            else:
                own, checked = self._refine_and_check(batch[i, 0].cpu().numpy(), network, presence, wire_grid)
            prediction = self._one(own, eos_confidence, (height, width), pooled[i], generation, i, attention,
                                   checked, wire_grid if traced else None, invalid_because, attention_hw)
            results.append(replace(prediction, presence=presence, wire_map=None if wire_grid is None
                                   else to_frame(wire_grid, (height, width)), trace=trace))
        elapsed_ms = (time.perf_counter() - start) * 1000.0 / len(images)
        return [_with_latency(r, elapsed_ms) for r in results]

    def _map_generation(self, batch: torch.Tensor, attention: bool) -> Generation:
        """Encoder and tip CNN, no token decoder (curve_source "wire_map"): tokens hold the tip alone."""
        memory, encoder_weights = self.model.encode(batch, need_weights=attention)
        first, heatmap, wire = self.model.tip.predict(batch)
        ones = torch.ones(len(batch), 1, device=batch.device)
        return Generation(first[:, None, :].to(memory.dtype), ones[:, 0].long(), ones, heatmap, memory, None,
                          encoder_weights, None, wire)

    def _refine_and_check(self, gray: np.ndarray, network: np.ndarray, presence: float | None,
                          wire_grid: np.ndarray | None, line_image: LineImage | None = None
                          ) -> tuple[np.ndarray, tuple[bool, str, float | None] | None]:
        """Network tokens (n, 3) -> the tokens to report and the image verdict (valid, reason, support), or None
        where the image is not checked (image_check off, or a non-finite curve); `line_image`: the frame's
        LineImage where the caller made it already."""
        if not np.all(np.isfinite(network)):
            return network, None
        if not self.image_check:
            return (network if self.refine is None else refine_tokens(gray, network, self.refine)), None
        config = DEFAULT_REFINE if self.refine is None else self.refine  # its wire scale serves the check too
        refined = None if self.refine is None else refine_tokens(gray, network, self.refine)
        size = (gray.shape[1], gray.shape[0])
        judgement = judge(gray, tokens_to_curve(network, size),
                          None if refined is None else tokens_to_curve(refined, size), config,
                          presence=presence, wire_probability=wire_grid, line_image=line_image)
        keep_refined = refined is not None and judgement.refinement is not None and judgement.refinement.accepted
        return (refined if keep_refined else network), (judgement.valid, judgement.reason, judgement.support)

    def _one(self, tokens, eos_confidence, frame_hw, pooled, generation, i, attention, checked,
             wire_grid: np.ndarray | None = None, invalid_because: str | None = None,
             attention_hw: tuple[int, int] | None = None) -> ShapePrediction:
        """`wire_grid`: the wire map of a curve_source "wire_map" model (no decoder: no EOS rule, map rows);
        `invalid_because`: the prediction is invalid for this reason, whatever its curve."""
        height, width = frame_hw
        curve = tokens_to_curve(tokens, (width, height))  # tokens are in [0, 1]: scale straight to the input
        knots = curve.knots / curve.knots[-1] if curve.knots[-1] > 0 else curve.knots
        points = curve.sample(CURVE_SAMPLES)
        valid, reason = True, ""
        if invalid_because is not None:
            valid, reason = False, invalid_because
        elif not np.all(np.isfinite(points)):
            valid, reason = False, "spline has non-finite points"
        elif (wire_grid is None and len(tokens) >= self.config.max_tokens
              and eos_confidence <= self.config.eos_threshold):
            valid, reason = False, f"no end of sequence within {self.config.max_tokens} tokens"
        elif np.linalg.norm(np.diff(points, axis=0), axis=1).sum() < 0.02 * max(width, height):
            valid, reason = False, "curve is shorter than 2% of the frame"
        else:
            tip = points[0]
            if not (-1.0 <= tip[0] <= width + 1.0 and -1.0 <= tip[1] <= height + 1.0):
                valid, reason = False, "tip lies outside the frame"
            elif checked is not None:
                valid, reason = checked[0], checked[1]
        encoder_map = cross_maps = None
        if attention:
            grid, maps_hw = self.config.grid_size, attention_hw or frame_hw
            encoder_map = encoder_attention_map(generation.encoder_attention[i], grid, maps_hw, self.discard_ratio)
            n = len(tokens)
            heat = generation.tip_heatmap[i].float().cpu().numpy()[None]  # token 0 comes from the tip CNN
            if wire_grid is None:
                cross = cross_attention_maps(generation.cross_attention[i, :n], grid, maps_hw, self.discard_ratio)
            else:  # the map every control point was traced on
                cross = np.repeat(grid_to_frame(wire_grid[None], maps_hw), n, axis=0)
            cross[0] = grid_to_frame(heat, maps_hw)[0]
            cross_maps = cross
        return ShapePrediction(
            tokens=tokens.astype(np.float32),
            control_points_px=curve.control_points,
            knots=knots,
            curve_px=points,
            tip_px=points[0].copy(),
            eos_confidence=eos_confidence,
            valid=valid,
            reason=reason,
            encoder_attention=encoder_map,
            cross_attention=cross_maps,
            pooled_features=pooled.astype(np.float32),
            latency_ms=0.0,
            support=None if checked is None else checked[2],
        )


def _with_latency(prediction: ShapePrediction, latency_ms: float) -> ShapePrediction:
    return replace(prediction, latency_ms=latency_ms)


def _network_output(generation, name: str):
    """An optional output of the network (the wire head's `presence_logit`, `wire_logits`): a Generation field or
    a dict key; None where the network has no such output."""
    value = generation.get(name) if isinstance(generation, Mapping) else getattr(generation, name, None)
    return None if value is None else value.detach().float().cpu().numpy()

