"""SplineFormer training loss (the paper's equation, padding masked) plus a tip term.

    L = lambda_a * (MSE(knots) + MSE(control points))
      + lambda_b * BCE(EOS)
      + lambda_c * MSE(curve samples at t_k uniform in [t_p, t_{m-p}])
      + lambda_tip * (L1(tip) + heatmap cross-entropy)

All token quantities are normalised to [0, 1]. Row i of the predicted sequence is the tip predictor's first
token for i = 0 and the decoder's prediction (teacher forced on tokens 0..i-1) for i >= 1. Padded rows
(mask False) contribute nothing: their targets and predictions are never read.

A model with a wire head (outputs `presence_logit`, `wire_logits`) adds, for every frame,

      lambda_presence * BCE(presence_logit, has_wire)
    + lambda_wire * (BCE(wire_logits, wire target; positive weight wire_pos_weight) + soft Dice)

where the wire target is the ground-truth polyline rasterised on the 1/4-resolution grid as a line
`wire_width_cells` wide (coverage in [0, 1]; all zero on a frame without a wire, `wire_target_maps`), and
takes the terms above over the frames with a wire only (means over those frames; a batch without one adds
zero for them, never NaN). Without a wire head the loss is exactly the one above.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from model.shape.bspline import DEGREE, evaluate_torch, sample_parameters_torch


@dataclass(frozen=True)
class LossWeights:
    lambda_a: float = 1000.0  # token MSE (knots and control points, normalised units)
    lambda_b: float = 1.0  # end-of-sequence BCE
    lambda_c: float = 1000.0  # curve-sample MSE
    lambda_tip: float = 1.0  # tip: 100 * L1 (normalised) + heatmap cross-entropy
    curve_samples: int = 20  # t_k per curve for the curve term
    heatmap_sigma_cells: float = 1.0  # Gaussian target width on the tip heatmap grid
    # Wire head only (models without it ignore these):
    lambda_presence: float = 1.0  # BCE of presence_logit against "the frame has a wire", every frame
    lambda_wire: float = 1.0  # wire segmentation: weighted BCE + soft Dice on wire_logits, every frame
    wire_pos_weight: float = 10.0  # BCE weight of wire cells (a wire covers about 1-2 % of the cells)
    wire_width_cells: float = 1.5  # width of the rasterised ground-truth line on the 1/4-resolution grid

    def __post_init__(self) -> None:
        if self.wire_pos_weight <= 0 or self.wire_width_cells <= 0:
            raise ValueError("wire_pos_weight and wire_width_cells must be > 0")
        for name in ("lambda_a", "lambda_b", "lambda_c", "lambda_tip", "lambda_presence", "lambda_wire"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.curve_samples < 2:
            raise ValueError(f"curve_samples must be >= 2, got {self.curve_samples}")

    def to_dict(self) -> dict:
        return asdict(self)


def predicted_sequence(outputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, L, 3): row 0 from the tip predictor, row i >= 1 from the decoder's row i-1."""
    return torch.cat([outputs["first"][:, None, :].to(outputs["next"].dtype), outputs["next"][:, :-1]], dim=1)


def padded_knots(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Token rows (B, L, 3) + mask (B, L) -> clamped knots (B, L + 4).

    Knots never decrease (running maximum), the last 4 real rows and all padded rows take the last real
    knot (clamped end), so padded control points have zero basis on [t_p, t_{m-p}].
    """
    lengths = mask.sum(dim=1)  # (B,)
    t = torch.cummax(tokens[..., 0].clamp(min=0.0), dim=1).values  # (B, L)
    last = t.gather(1, (lengths - 1).clamp(min=0)[:, None])  # (B, 1)
    index = torch.arange(t.shape[1], device=t.device)[None, :]
    t = torch.where(index >= (lengths[:, None] - DEGREE - 1), last, t)
    return torch.cat([t.new_zeros(t.shape[0], DEGREE + 1), t], dim=1)


def sample_curves(tokens: torch.Tensor, mask: torch.Tensor, num: int) -> torch.Tensor:
    """(B, num, 2) normalised curve points at t_k uniform in [t_p, t_{m-p}] of each row's own knots."""
    knots = padded_knots(tokens, mask)
    points = tokens[..., 1:] * mask[..., None]
    u = sample_parameters_torch(knots, mask.sum(dim=1), num)
    return evaluate_torch(knots, points, u)


def heatmap_cross_entropy(heatmap: torch.Tensor, tip_xy: torch.Tensor, sigma_cells: float) -> torch.Tensor:
    """Mean cross-entropy of heatmap probabilities (B, h, w) against a Gaussian at tip_xy (B, 2) in [0, 1]."""
    batch, height, width = heatmap.shape
    ys = torch.arange(height, device=heatmap.device, dtype=heatmap.dtype) + 0.5
    xs = torch.arange(width, device=heatmap.device, dtype=heatmap.dtype) + 0.5
    cx = tip_xy[:, 0, None, None] * width
    cy = tip_xy[:, 1, None, None] * height
    target = torch.exp(-((xs[None, None, :] - cx) ** 2 + (ys[None, :, None] - cy) ** 2) / (2 * sigma_cells**2))
    target = target / target.sum(dim=(1, 2), keepdim=True).clamp(min=1e-12)
    return -(target * torch.log(heatmap.clamp(min=1e-9))).sum(dim=(1, 2)).mean()


def wire_target_maps(
    polylines: list[np.ndarray], cells: int, width_cells: float = 1.5, supersample: int = 6
) -> torch.Tensor:
    """Ground-truth wire maps (B, cells, cells) float32 in [0, 1]: each polyline (K, 2) in normalised (x, y)
    image coordinates ((0, 2): no wire, an all-zero map) drawn as a band `width_cells` wide at `supersample`
    times the grid and area-averaged, so a cell holds the share of it the band covers. Cell (i, j) covers
    [i, i+1) x [j, j+1) in grid units, the pixel convention of the frames (docs/design.md)."""
    fine = cells * supersample
    shift = 4
    width = max(1, int(round(width_cells * supersample)))
    width += 1 - width % 2  # cv2 draws odd widths: thickness t >= 3 covers t + 2 pixels, at any angle
    thickness = max(1, width - 2) if width >= 3 else 1
    maps = np.zeros((len(polylines), cells, cells), np.float32)
    for i, line in enumerate(polylines):
        line = np.asarray(line, np.float64).reshape(-1, 2)
        if not len(line):
            continue
        canvas = np.zeros((fine, fine), np.uint8)
        # cv2 puts pixel centres on integers: continuous coordinate u is cv2 coordinate u - 0.5.
        points = np.round((line * fine - 0.5) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(canvas, [points], False, 1, thickness=thickness, lineType=cv2.LINE_8, shift=shift)
        maps[i] = cv2.resize(canvas.astype(np.float32), (cells, cells), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(maps)


def wire_segmentation_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(weighted BCE over every cell, mean soft Dice loss per frame) of logits against targets (B, h, w)."""
    weight = torch.tensor(pos_weight, device=logits.device, dtype=logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, target, pos_weight=weight)
    prob = torch.sigmoid(logits)
    overlap = (prob * target).sum(dim=(1, 2))
    dice = 1.0 - (2.0 * overlap + 1.0) / (prob.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1.0)  # +1: no NaN on empty
    return bce, dice.mean()


TOKEN_PARTS = ("knot_mse", "point_mse", "eos_bce", "curve_mse", "tip_l1", "tip_ce")


def spline_loss(
    outputs: dict[str, torch.Tensor],
    tokens: torch.Tensor,  # (B, L, 3) ground truth, [0, 1]
    eos: torch.Tensor,  # (B, L) 1 at the last real token
    mask: torch.Tensor,  # (B, L) bool, True = real
    weights: LossWeights | None = None,
    *,
    has_wire: torch.Tensor | None = None,  # (B,) bool; wire head only (default: frames with real tokens)
    wire_target: torch.Tensor | None = None,  # (B, S/4, S/4) wire_target_maps; needed with a wire head
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss (scalar) and its parts (floats, for logging)."""
    weights = weights or LossWeights()
    mask = mask.bool()
    if "presence_logit" not in outputs:
        return _token_loss(outputs, tokens, eos, mask, weights)
    real = mask.any(dim=1)
    has_wire = real if has_wire is None else has_wire.to(device=mask.device, dtype=torch.bool)
    if bool((real & ~has_wire).any()):
        raise ValueError("a frame without a wire has real target tokens")
    if wire_target is None:
        raise ValueError("a model with a wire head needs wire_target (loss.wire_target_maps)")
    presence_bce = F.binary_cross_entropy_with_logits(outputs["presence_logit"].float(), has_wire.float())
    wire_bce, wire_dice = wire_segmentation_loss(
        outputs["wire_logits"].float(), wire_target.to(outputs["wire_logits"].device).float(), weights.wire_pos_weight
    )
    rows = has_wire.nonzero()[:, 0]
    if len(rows):
        keys = ("first", "next", "eos_logits", "tip_heatmap")
        token_total, parts = _token_loss({k: outputs[k][rows] for k in keys}, tokens[rows], eos[rows], mask[rows], weights)
    else:  # zero, but still on every head's graph (DDP expects a gradient for every parameter)
        token_total = sum(outputs[k].float().sum() for k in ("first", "next", "eos_logits", "tip_heatmap")) * 0.0
        parts = dict.fromkeys(TOKEN_PARTS, 0.0)
    total = token_total + weights.lambda_presence * presence_bce + weights.lambda_wire * (wire_bce + wire_dice)
    parts.update({
        "loss": float(total.detach()),
        "presence_bce": float(presence_bce.detach()),
        "wire_bce": float(wire_bce.detach()),
        "wire_dice": float(wire_dice.detach()),
        "wire_frames": int(len(rows)),
    })
    return total, parts


def tip_and_wire_loss(
    first: torch.Tensor,  # (B, 3) the tip predictor's first token
    heatmap: torch.Tensor,  # (B, h, w) tip heatmap probabilities
    wire_logits: torch.Tensor,  # (B, h, w)
    tokens: torch.Tensor,  # (B, L, 3) ground truth; row 0 holds the tip
    has_wire: torch.Tensor,  # (B,) bool
    wire_target: torch.Tensor,  # (B, h, w) wire_target_maps
    weights: LossWeights | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of the CNN alone (training `parts="wire"`): the tip terms over the frames with a wire plus the
    wire-map terms over every frame, weighted as in spline_loss."""
    weights = weights or LossWeights()
    wire_bce, wire_dice = wire_segmentation_loss(wire_logits.float(), wire_target.float(), weights.wire_pos_weight)
    rows = has_wire.nonzero()[:, 0]
    if len(rows):
        tip_l1 = (first[rows, 1:].float() - tokens[rows, 0, 1:].float()).abs().mean()
        tip_ce = heatmap_cross_entropy(heatmap[rows].float(), tokens[rows, 0, 1:].float(), weights.heatmap_sigma_cells)
    else:
        tip_l1 = tip_ce = (first.float().sum() + heatmap.float().sum()) * 0.0
    total = weights.lambda_tip * (100.0 * tip_l1 + tip_ce) + weights.lambda_wire * (wire_bce + wire_dice)
    return total, {"loss": float(total.detach()), "tip_l1": float(tip_l1.detach()), "tip_ce": float(tip_ce.detach()),
                   "wire_bce": float(wire_bce.detach()), "wire_dice": float(wire_dice.detach()), "wire_frames": len(rows)}


def _token_loss(
    outputs: dict[str, torch.Tensor], tokens: torch.Tensor, eos: torch.Tensor, mask: torch.Tensor, weights: LossWeights
) -> tuple[torch.Tensor, dict[str, float]]:
    """The spline, EOS, curve and tip terms over frames that all hold a wire."""
    if bool((mask.sum(dim=1) < DEGREE + 1).any()):
        raise ValueError("every target sequence needs at least 4 tokens")
    tokens = tokens.float()
    predicted = predicted_sequence(outputs).float()
    maskf = mask.float()
    count = maskf.sum()
    # Padded rows: zero the error so their predictions and targets (whatever they hold) do not matter.
    sq = (predicted - tokens) ** 2 * maskf[..., None]  # (B, L, 3)
    knot_mse = sq[..., 0].sum() / count
    point_mse = sq[..., 1:].sum() / (2 * count)
    eos_terms = F.binary_cross_entropy_with_logits(outputs["eos_logits"].float(), eos.float(), reduction="none")
    eos_bce = (eos_terms * maskf).sum() / count
    pred_tokens = torch.where(mask[..., None], predicted, torch.zeros_like(predicted))
    true_tokens = torch.where(mask[..., None], tokens, torch.zeros_like(tokens))
    curve_mse = ((sample_curves(pred_tokens, mask, weights.curve_samples) - sample_curves(true_tokens, mask, weights.curve_samples)) ** 2).mean()
    tip_l1 = (outputs["first"][:, 1:].float() - tokens[:, 0, 1:]).abs().mean()
    tip_ce = heatmap_cross_entropy(outputs["tip_heatmap"].float(), tokens[:, 0, 1:], weights.heatmap_sigma_cells)
    total = (
        weights.lambda_a * (knot_mse + point_mse)
        + weights.lambda_b * eos_bce
        + weights.lambda_c * curve_mse
        + weights.lambda_tip * (100.0 * tip_l1 + tip_ce)
    )
    parts = {
        "loss": float(total.detach()),
        "knot_mse": float(knot_mse.detach()),
        "point_mse": float(point_mse.detach()),
        "eos_bce": float(eos_bce.detach()),
        "curve_mse": float(curve_mse.detach()),
        "tip_l1": float(tip_l1.detach()),
        "tip_ce": float(tip_ce.detach()),
    }
    return total, parts
