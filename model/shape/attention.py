"""Attention maps for the console: final layer, heads fused by max, lowest `discard_ratio` dropped,
mapped from the patch grid back onto the frame (docs/design.md).

- Encoder: the final encoder layer's self-attention (h, N, N) -> max over heads -> per query row, the lowest
  `discard_ratio` share of weights set to zero -> mean over queries = how much each patch is attended to.
- Decoder: the final decoder layer's cross-attention of the query that placed each token (h, N) -> max over
  heads -> lowest share dropped -> one map per token.
Each map is resized (bilinear) from the G x G grid to the frame and scaled to [0, 1] (divided by its maximum).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

DEFAULT_DISCARD_RATIO = 0.8


def fuse_heads(weights: torch.Tensor, head_axis: int = 0) -> torch.Tensor:
    """Maximum over the head axis (e.g. (h, N, N) -> (N, N))."""
    return weights.max(dim=head_axis).values


def discard_lowest(weights: torch.Tensor, discard_ratio: float) -> torch.Tensor:
    """Zero the lowest `discard_ratio` share of each row (last axis); the rest is kept as it is."""
    if not 0.0 <= discard_ratio < 1.0:
        raise ValueError(f"discard_ratio must be in [0, 1), got {discard_ratio}")
    count = int(weights.shape[-1] * discard_ratio)
    if count == 0:
        return weights
    threshold = weights.kthvalue(count, dim=-1, keepdim=True).values
    return torch.where(weights > threshold, weights, torch.zeros_like(weights))


def grid_to_frame(grid_maps: np.ndarray, frame_hw: tuple[int, int]) -> np.ndarray:
    """(K, G, G) -> (K, H, W) float32 in [0, 1], each map divided by its maximum (zeros stay zeros)."""
    height, width = frame_hw
    out = np.zeros((grid_maps.shape[0], height, width), dtype=np.float32)
    for i, grid in enumerate(grid_maps):
        resized = cv2.resize(grid.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
        peak = float(resized.max())
        if peak > 0:
            out[i] = np.clip(resized / peak, 0.0, 1.0)
    return out


def encoder_attention_map(
    weights: torch.Tensor, grid_size: int, frame_hw: tuple[int, int], discard_ratio: float = DEFAULT_DISCARD_RATIO
) -> np.ndarray:
    """Final encoder layer attention (h, N, N) of one frame -> (H, W) float32 in [0, 1]."""
    fused = discard_lowest(fuse_heads(weights.float(), head_axis=0), discard_ratio)  # (N, N)
    received = fused.mean(dim=0)  # (N,) attention each patch receives
    return grid_to_frame(received.reshape(1, grid_size, grid_size).cpu().numpy(), frame_hw)[0]


def cross_attention_maps(
    weights: torch.Tensor, grid_size: int, frame_hw: tuple[int, int], discard_ratio: float = DEFAULT_DISCARD_RATIO
) -> np.ndarray:
    """Cross-attention per token (n, h, N) of one frame -> (n, H, W) float32 in [0, 1]."""
    fused = discard_lowest(fuse_heads(weights.float(), head_axis=1), discard_ratio)  # (n, N)
    return grid_to_frame(fused.reshape(-1, grid_size, grid_size).cpu().numpy(), frame_hw)
