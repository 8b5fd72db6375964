"""Output heads shared by the navigation policies: how network outputs become `a in [-1,1]^2` and the loss.

- "tanh": two outputs through tanh, mean-squared error (plain regression).
- "bins": each action component is a classification over fixed bin centres in [-1, 1] (soft labels split
  between the two nearest centres, cross-entropy). The action is the probability-weighted mean of the
  most likely bin and its two neighbours, so the policy commits to one mode. This matters for rotation:
  when the tip bend points away from where it should, turning left and turning right both work and the
  expert picks either; a regression averages the two into "do not turn" and the wire stalls.
"""

from __future__ import annotations

import numpy as np

HEADS = ("tanh", "bins")


def bin_centres(count: int) -> np.ndarray:
    """(count,) evenly spaced centres from -1 to 1."""
    return np.linspace(-1.0, 1.0, int(count))


def output_size(head: str, translation_bins: int, rotation_bins: int) -> int:
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    return 2 if head == "tanh" else int(translation_bins) + int(rotation_bins)


def soft_targets(values, count: int):
    """values (B,) in [-1, 1] -> (B, count) probabilities on the two nearest centres (linear split)."""
    import torch

    pos = (values.clamp(-1.0, 1.0) + 1.0) * 0.5 * (count - 1)  # (B,) in [0, count-1]
    lo = pos.floor().long().clamp(0, count - 1)
    hi = (lo + 1).clamp(max=count - 1)
    w_hi = pos - lo.float()
    out = torch.zeros(values.shape[0], count, dtype=values.dtype)
    out.scatter_add_(1, lo[:, None], (1.0 - w_hi)[:, None])
    out.scatter_add_(1, hi[:, None], w_hi[:, None])
    return out


def decode_bins(logits):
    """(B, K) logits -> (B,) action: weighted mean over the argmax bin and its neighbours."""
    import torch

    count = logits.shape[1]
    centres = torch.linspace(-1.0, 1.0, count, dtype=logits.dtype)
    probs = torch.softmax(logits, dim=1)
    k = probs.argmax(dim=1, keepdim=True)  # (B, 1)
    idx = torch.arange(count)[None, :]
    near = ((idx - k).abs() <= 1).to(probs.dtype)
    p = probs * near
    return (p * centres[None, :]).sum(1) / p.sum(1).clamp_min(1e-9)


def decode(raw, head: str, translation_bins: int, rotation_bins: int):
    """Network output (B, output_size) -> actions (B, 2) in [-1, 1]."""
    import torch

    if head == "tanh":
        return torch.tanh(raw)
    t = decode_bins(raw[:, :translation_bins])
    r = decode_bins(raw[:, translation_bins:translation_bins + rotation_bins])
    return torch.stack([t, r], dim=1)


def loss(raw, targets, head: str, translation_bins: int, rotation_bins: int, rotation_weight: float = 1.0):
    """Mean loss of network output (B, output_size) against expert actions (B, 2)."""
    import torch

    if head == "tanh":
        weights = torch.tensor([1.0, rotation_weight], dtype=raw.dtype)
        return ((torch.tanh(raw) - targets) ** 2 * weights).mean()
    lt = raw[:, :translation_bins]
    lr = raw[:, translation_bins:translation_bins + rotation_bins]
    ce_t = -(soft_targets(targets[:, 0], translation_bins) * torch.log_softmax(lt, 1)).sum(1).mean()
    ce_r = -(soft_targets(targets[:, 1], rotation_bins) * torch.log_softmax(lr, 1)).sum(1).mean()
    return (ce_t + rotation_weight * ce_r) / (1.0 + rotation_weight)
