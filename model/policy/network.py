"""The spline policy's networks: `PolicyNet` (normalise -> MLP -> action head) and `EnsembleNet` (members
trained apart, action probabilities averaged). `build_network(config)` picks one.

The action head (model/policy/action_head.py: binned classification by default, or tanh regression) gives
`a in [-1,1]^2` (translation, rotation; hardware.robot units). The input normalisation statistics are
buffers, so they are saved with the weights.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from model.policy.action_head import decode, output_size
from model.policy.action_head import loss as head_loss
from model.policy.config import PolicyConfig


class PolicyNet(nn.Module):
    """One MLP on the normalised compact state plus a small projection of the normalised pooled features."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.config = cfg
        self.register_buffer("compact_mean", torch.zeros(cfg.compact_dim))
        self.register_buffer("compact_std", torch.ones(cfg.compact_dim))
        width_in = cfg.compact_dim
        if cfg.pooled_dim:
            self.register_buffer("pooled_mean", torch.zeros(cfg.pooled_total))
            self.register_buffer("pooled_std", torch.ones(cfg.pooled_total))
            self.pooled = nn.Sequential(nn.Linear(cfg.pooled_total, cfg.pooled_proj), nn.Tanh())
            width_in += cfg.pooled_proj
        layers: list = []
        for i in range(cfg.layers):
            layers += [nn.Linear(width_in if i == 0 else cfg.hidden, cfg.hidden), nn.GELU(),
                       nn.Dropout(cfg.dropout)]
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Linear(cfg.hidden, output_size(cfg.head, cfg.translation_bins, cfg.rotation_bins))

    def forward(self, compact, pooled=None):  # compact (B, C), pooled (B, P) -> raw head output (B, O)
        x = (compact - self.compact_mean) / self.compact_std
        if self.config.pooled_dim:
            if pooled is None:
                raise ValueError("this policy needs pooled features")
            p = (pooled - self.pooled_mean) / self.pooled_std
            x = torch.cat([x, self.pooled(p)], dim=1)
        return self.head(self.mlp(x))

    def actions(self, compact, pooled=None):  # -> (B, 2) in [-1, 1]
        cfg = self.config
        return decode(self.forward(compact, pooled), cfg.head, cfg.translation_bins, cfg.rotation_bins)

    def loss(self, raw, targets, rotation_weight: float = 1.0):
        cfg = self.config
        return head_loss(raw, targets, cfg.head, cfg.translation_bins, cfg.rotation_bins, rotation_weight)

    def set_normalisation(self, compact: np.ndarray, pooled: np.ndarray | None = None) -> None:
        """Set input statistics from training inputs compact (N, C), pooled (N, P)."""
        self.compact_mean.copy_(torch.as_tensor(compact.mean(0), dtype=torch.float32))
        self.compact_std.copy_(torch.as_tensor(compact.std(0) + 1e-3, dtype=torch.float32))
        if self.config.pooled_dim and pooled is not None:
            self.pooled_mean.copy_(torch.as_tensor(pooled.mean(0), dtype=torch.float32))
            self.pooled_std.copy_(torch.as_tensor(pooled.std(0) + 1e-3, dtype=torch.float32))


class EnsembleNet(nn.Module):
    """Members trained apart on the same inputs; the action comes from their averaged probabilities
    (bins: the mean of each member's softmax; tanh: the mean action). Each member keeps its own input
    normalisation. Trained member by member (train-policy), joined with `combine_policies`."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.config = cfg
        member = replace(cfg, ensemble=1)
        self.members = nn.ModuleList([PolicyNet(member) for _ in range(cfg.ensemble)])

    def forward(self, compact, pooled=None):  # -> (B, O) raw output that decodes to the averaged action
        raws = torch.stack([m(compact, pooled) for m in self.members])  # (M, B, O)
        cfg = self.config
        if cfg.head == "tanh":
            return torch.atanh(torch.tanh(raws).mean(0).clamp(-1 + 1e-6, 1 - 1e-6))
        t = cfg.translation_bins
        log_p = torch.cat([torch.log_softmax(raws[..., :t], -1), torch.log_softmax(raws[..., t:], -1)], -1)
        return torch.logsumexp(log_p, 0) - math.log(len(self.members))  # log of the mean probabilities

    def actions(self, compact, pooled=None):  # -> (B, 2) in [-1, 1]
        cfg = self.config
        return decode(self.forward(compact, pooled), cfg.head, cfg.translation_bins, cfg.rotation_bins)

    def loss(self, raw, targets, rotation_weight: float = 1.0):
        raise ValueError("an ensemble policy is not trained as a whole: train its members, then combine them")

    def set_normalisation(self, compact: np.ndarray, pooled: np.ndarray | None = None) -> None:
        raise ValueError("an ensemble policy keeps its members' normalisation")


def build_network(config: PolicyConfig) -> PolicyNet | EnsembleNet:
    """The network a config describes: an ensemble when `config.ensemble > 1`."""
    return EnsembleNet(config) if config.ensemble > 1 else PolicyNet(config)
