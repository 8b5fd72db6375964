"""A SplineFormer's tip CNN made wider without changing what it computes, so a longer run can start from a
trained narrow one (`splineformer train --init CKPT --set tip_channels=N`).

Every old weight keeps its place; each new channel starts from the new network's own random initialisation,
and the weights that carry new channels into old ones start at zero. The wider network's outputs are then the
narrow one's (eval mode, to rounding) and training moves the new channels from there. The fuse layer reads
[fine (c), context (2c)] concatenated, so its old input channels are placed at both blocks' starts.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from model.shape.network import SplineFormer


def _input_index(name: str, old_in: int, old_c: int, new_c: int) -> torch.Tensor:
    """Where the old input channels of parameter `name` sit among the new ones."""
    if name.startswith("tip.fuse.0.") and old_in == 3 * old_c:  # cat([fine, context]) of c + 2c channels
        return torch.cat([torch.arange(old_c), new_c + torch.arange(2 * old_c)])
    return torch.arange(old_in)


def widen_tip(model: SplineFormer, channels: int) -> SplineFormer:
    """A new SplineFormer with a `channels`-wide tip CNN computing what `model` does; `model` is unchanged."""
    old_c = model.config.tip_channels
    if channels < old_c or channels % 2:
        raise ValueError(f"tip_channels can only grow to an even width: {old_c} -> {channels}")
    wide = SplineFormer(replace(model.config, tip_channels=channels))
    old_state = model.state_dict()
    state = wide.state_dict()
    for name, new in state.items():
        old = old_state[name]
        if old.shape == new.shape:
            state[name] = old.clone()
            continue
        value = new.clone()
        n_out = old.shape[0]
        if value.dim() == 1:  # biases, batch-norm weights and statistics: per output channel
            value[:n_out] = old
        else:  # conv (out, in, k, k) or linear (out, in) weights
            value[:n_out] = 0.0  # old outputs see no new inputs
            value[:n_out, _input_index(name, old.shape[1], old_c, channels)] = old
        state[name] = value
    wide.load_state_dict(state)
    return wide.train(model.training)
