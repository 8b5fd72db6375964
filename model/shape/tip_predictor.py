"""SplineFormer's tip predictor: the first token (t_0, x_0, y_0) from a small CNN (model/shape/network.py), and
optionally the wire segmentation map from the same fused 1/4-resolution features (one extra conv)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class TipPredictor(nn.Module):
    """Strided CNN -> heatmap at 1/4 resolution -> soft-argmax tip (x, y) in [0, 1]; linear head -> t_0.

    Down to 1/16 for context (dilated convolutions), then back up to 1/4 with a skip connection so the
    heatmap keeps fine detail; the expectation over the softmax gives sub-pixel coordinates.

    `wire_head=True` adds one 3x3 conv on the fused features: per-cell wire logits (B, S/4, S/4).
    """

    def __init__(self, channels: int, wire_head: bool = False) -> None:
        super().__init__()
        c = channels
        self.stem = nn.Sequential(_conv(1, c // 2, stride=2), _conv(c // 2, c, stride=2))  # 1/4
        self.down = nn.Sequential(_conv(c, 2 * c, stride=2), _conv(2 * c, 2 * c, stride=2))  # 1/16
        self.context = nn.Sequential(_conv(2 * c, 2 * c, dilation=2), _conv(2 * c, 2 * c, dilation=4))
        self.fuse = nn.Sequential(nn.Conv2d(3 * c, c, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True), _conv(c, c))
        self.heatmap = nn.Conv2d(c, 1, 3, padding=1)
        self.knot = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(inplace=True), nn.Linear(c, 1))
        self.wire = nn.Conv2d(c, 1, 3, padding=1) if wire_head else None  # created last: old inits unchanged

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image (B, 1, S, S) -> first token (B, 3) = (t_0, x_0, y_0) and heatmap probabilities (B, S/4, S/4)."""
        first, prob, _ = self.predict(image)
        return first, prob

    def predict(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """forward() plus the wire logits (B, S/4, S/4) float32 (None without a wire head)."""
        fine = self.stem(image)  # (B, c, S/4, S/4)
        coarse = self.context(self.down(fine))  # (B, 2c, S/16, S/16)
        up = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        fused = self.fuse(torch.cat([fine, up], dim=1))
        if self.wire is None:
            logits, wire = self.heatmap(fused)[:, 0], None  # (B, h, w)
        else:  # both 1-channel heads in one conv: a 2-channel conv costs about what a 1-channel one does
            weight = torch.cat([self.heatmap.weight, self.wire.weight])
            both = F.conv2d(fused, weight, torch.cat([self.heatmap.bias, self.wire.bias]), padding=1)
            logits, wire = both[:, 0], both[:, 1].float()
        batch, height, width = logits.shape
        prob = logits.float().reshape(batch, -1).softmax(dim=-1).reshape(batch, height, width)
        # Cell centres in normalised image coordinates.
        ys = (torch.arange(height, device=image.device, dtype=prob.dtype) + 0.5) / height
        xs = (torch.arange(width, device=image.device, dtype=prob.dtype) + 0.5) / width
        x0 = (prob.sum(dim=1) * xs).sum(dim=-1)
        y0 = (prob.sum(dim=2) * ys).sum(dim=-1)
        t0 = torch.sigmoid(self.knot(coarse.mean(dim=(2, 3))).float())[:, 0]
        return torch.stack([t0, x0, y0], dim=-1), prob, wire
