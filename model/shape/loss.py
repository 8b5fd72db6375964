"""SplineFormer training loss (the paper's equation, padding masked) plus a tip term.

    L = lambda_a * (MSE(knots) + MSE(control points))
      + lambda_b * BCE(EOS)
      + lambda_c * MSE(curve samples at t_k uniform in [t_p, t_{m-p}])
      + lambda_tip * (L1(tip) + heatmap cross-entropy)

All token quantities are normalised to [0, 1]. Row i of the predicted sequence is the tip predictor's first
token for i = 0 and the decoder's prediction (teacher forced on tokens 0..i-1) for i >= 1. Padded rows
(mask False) contribute nothing: their targets and predictions are never read.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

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

    def __post_init__(self) -> None:
        for name in ("lambda_a", "lambda_b", "lambda_c", "lambda_tip"):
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


def spline_loss(
    outputs: dict[str, torch.Tensor],
    tokens: torch.Tensor,  # (B, L, 3) ground truth, [0, 1]
    eos: torch.Tensor,  # (B, L) 1 at the last real token
    mask: torch.Tensor,  # (B, L) bool, True = real
    weights: LossWeights | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss (scalar) and its parts (floats, for logging)."""
    weights = weights or LossWeights()
    mask = mask.bool()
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
