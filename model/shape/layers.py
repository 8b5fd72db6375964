"""SplineFormer's building blocks (model/shape/network.py): positions, the convolutional patch stem, attention,
post-LN layers, step weights.

A decoder layer runs either over whole sequences (`forward`: training, uncached decoding) or one token at a
time against a key/value cache (`step_cached`: greedy generation), from its weights laid out once for that
(`StepWeights`, remade only when a parameter changed). Tensors: B batch, L tokens, N patches, d width,
h heads, dh = d / h.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from model.shape.network import SplineFormerConfig


# ---------------------------------------------------------------- positions


def sinusoid_1d(length: int, dim: int) -> torch.Tensor:
    """(length, dim) sinusoidal positions (Vaswani et al.)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * freq)
    table[:, 1::2] = torch.cos(position * freq)
    return table


def sinusoid_2d(grid: int, dim: int) -> torch.Tensor:
    """(grid*grid, dim) positions for row-major patches: first half encodes the row, second half the column."""
    row = sinusoid_1d(grid, dim // 2)  # (G, dim/2)
    rows = row[:, None, :].expand(grid, grid, dim // 2)
    cols = row[None, :, :].expand(grid, grid, dim // 2)
    return torch.cat([rows, cols], dim=-1).reshape(grid * grid, dim)


# ---------------------------------------------------------------- convolutional stem


def conv_stem_stages(patch_size_px: int, base: int) -> list[tuple[int, int]]:
    """(output channels, stride) of the conv stem's stages: a 4 x 4 stage of stride 4 (stride p for patches
    smaller than 4) with 2 base channels, then one stride-2 stage per remaining halving with 4, 8, 8, ...
    base channels (patch 32, base 8: (16, 4), (32, 2), (64, 2), (64, 2))."""
    first = min(4, patch_size_px)
    stages = [(2 * base, first)]
    for i in range(int(round(math.log2(patch_size_px // first)))):
        stages.append((base * min(2 ** (i + 2), 8), 2))
    return stages


class ConvStem(nn.Module):
    """Image (B, 1, S, S) -> tokens (B, N, d) on the patch grid, for thin wires.

    First a 4 x 4, stride-4 conv (+ BN + ReLU): with 16 channels a full-rank linear map of each 4 x 4 block,
    so a 1-2 px line reaches the next stage whole instead of being one of p * p weights of a linear patch
    embedding; then stride-2 4 x 4 conv + BN + ReLU stages (padding 1) down to 1/patch_size_px and a 1 x 1
    projection to d. Every stage keeps each output cell centred on the input cells it covers (3 x 3 stride-2
    windows would drift half a cell to the top left per stage), so token (r, c) sees a window centred on
    patch (r, c), the place its 2-D position names: 88 px wide for patch 32."""

    def __init__(self, patch_size_px: int, d_model: int, base_channels: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = 1
        for cout, stride in conv_stem_stages(patch_size_px, base_channels):
            kernel, padding = (stride, 0) if cin == 1 else (4, 1)
            layers += [nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False), nn.BatchNorm2d(cout),
                       nn.ReLU(inplace=True)]
            cin = cout
        self.stages = nn.Sequential(*layers)
        self.project = nn.Conv2d(cin, d_model, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        grid = self.project(self.stages(image))  # (B, d, G, G)
        return grid.flatten(2).transpose(1, 2)  # (B, G*G, d), row-major like sinusoid_2d


# ---------------------------------------------------------------- attention


class MultiHeadAttention(nn.Module):
    """Multi-head attention with optional key/value cache and optional returned weights (B, h, Lq, Lk)."""

    def __init__(self, d_model: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.kv_proj = nn.Linear(d_model, 2 * d_model)  # keys and values in one matmul
        self.out_proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def split(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, _ = x.shape
        return x.view(batch, length, self.num_heads, self.head_dim).transpose(1, 2)  # (B, h, L, dh)

    def project_kv(self, source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, h, L, dh) of a source sequence (B, L, d)."""
        batch, length, _ = source.shape
        kv = self.kv_proj(source).view(batch, length, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    def forward(
        self,
        query: torch.Tensor,  # (B, Lq, d)
        keys_values: tuple[torch.Tensor, torch.Tensor],  # (B, h, Lk, dh) each
        causal: bool = False,
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        q = self.split(self.q_proj(query))
        k, v = keys_values
        drop = self.dropout if self.training else 0.0
        weights = None
        if need_weights:
            scores = q @ k.transpose(-2, -1) / math.sqrt(self.head_dim)  # (B, h, Lq, Lk)
            if causal:
                lq, lk = scores.shape[-2:]
                allowed = torch.ones(lq, lk, dtype=torch.bool, device=q.device).tril(diagonal=lk - lq)
                scores = scores.masked_fill(~allowed, float("-inf"))
            weights = scores.softmax(dim=-1)
            out = F.dropout(weights, drop, self.training) @ v
        else:
            # is_causal aligns the mask to the top-left; queries here are always the last rows of the keys
            # only when Lq == Lk (training / uncached) or Lq == 1 (cached step, which may see every key).
            use_causal = causal and q.shape[-2] > 1
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=use_causal)
        batch, _, length, _ = out.shape
        out = out.transpose(1, 2).reshape(batch, length, self.num_heads * self.head_dim)
        return self.out_proj(out), weights


class FeedForward(nn.Module):
    """Linear -> GELU -> dropout -> Linear."""

    def __init__(self, d_model: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_model, ffn_dim)
        self.fc2 = nn.Linear(ffn_dim, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.dropout(F.gelu(self.fc1(x))))


class EncoderLayer(nn.Module):
    """Post-LN: x = LN(x + SA(x)); x = LN(x + FFN(x))."""

    def __init__(self, config: SplineFormerConfig) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(config.d_model, config.num_heads, config.dropout)
        self.ffn = FeedForward(config.d_model, config.ffn_dim, config.dropout)
        self.norm1 = nn.LayerNorm(config.d_model)
        self.norm2 = nn.LayerNorm(config.d_model)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        attended, weights = self.attn(x, self.attn.project_kv(x), need_weights=need_weights)
        x = self.norm1(x + self.dropout(attended))
        x = self.norm2(x + self.dropout(self.ffn(x)))
        return x, weights


class DecoderLayer(nn.Module):
    """Post-LN: masked self-attention, cross-attention to the encoder output, FFN."""

    def __init__(self, config: SplineFormerConfig) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(config.d_model, config.num_heads, config.dropout)
        self.cross_attn = MultiHeadAttention(config.d_model, config.num_heads, config.dropout)
        self.ffn = FeedForward(config.d_model, config.ffn_dim, config.dropout)
        self.norm1 = nn.LayerNorm(config.d_model)
        self.norm2 = nn.LayerNorm(config.d_model)
        self.norm3 = nn.LayerNorm(config.d_model)
        self.dropout = nn.Dropout(config.dropout)

    def forward(
        self,
        x: torch.Tensor,  # (B, Lq, d) new positions
        self_kv: tuple[torch.Tensor, torch.Tensor],  # keys/values of all positions so far, new ones included
        cross_kv: tuple[torch.Tensor, torch.Tensor],  # keys/values of the encoder output
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        attended, _ = self.self_attn(x, self_kv, causal=True)
        x = self.norm1(x + self.dropout(attended))
        attended, weights = self.cross_attn(x, cross_kv, need_weights=need_weights)
        x = self.norm2(x + self.dropout(attended))
        x = self.norm3(x + self.dropout(self.ffn(x)))
        return x, weights

    def step_weights(self) -> StepWeights:
        """This layer's weights laid out for step_cached; remade only when a parameter changed."""
        return remade_on_change(self, self._make_step_weights)

    def _make_step_weights(self) -> StepWeights:
        sa, ca, ffn = self.self_attn, self.cross_attn, self.ffn
        return StepWeights(
            torch.cat([sa.q_proj.weight, sa.kv_proj.weight]).t().contiguous(),
            torch.cat([sa.q_proj.bias, sa.kv_proj.bias]),
            sa.out_proj.weight.t().contiguous(), sa.out_proj.bias, self.norm1.weight, self.norm1.bias,
            ca.q_proj.weight.t().contiguous(), ca.q_proj.bias,
            ca.out_proj.weight.t().contiguous(), ca.out_proj.bias, self.norm2.weight, self.norm2.bias,
            ffn.fc1.weight.t().contiguous(), ffn.fc1.bias, ffn.fc2.weight.t().contiguous(), ffn.fc2.bias,
            self.norm3.weight, self.norm3.bias, self.norm1.eps, sa.num_heads,
        )

    def step_cached(
        self,
        x: torch.Tensor,  # (B, d) the newest position
        cache: torch.Tensor,  # (2, B, h, L, dh) this layer's self-attention keys/values; row `step` is written
        step: int,
        cross_kv: tuple[torch.Tensor, torch.Tensor],  # (B, h, N, dh) each
        weights: StepWeights,  # step_weights()
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One decoding step in eval mode: the maths of forward() for one new token, as few CPU ops (and
        Python look-ups) as it takes: a token step is a chain of tiny matrix-vector products, so per-op
        overhead is most of its cost."""
        (qkv_t, qkv_b, so_t, so_b, n1_w, n1_b, cq_t, cq_b, co_t, co_b, n2_w, n2_b,
         f1_t, f1_b, f2_t, f2_b, n3_w, n3_b, eps, heads) = weights
        batch, d = x.shape
        shape = (d,)
        qkv = torch.addmm(qkv_b, x, qkv_t).view(batch, 3, heads, d // heads)
        cache[:, :, :, step] = qkv[:, 1:].transpose(0, 1)
        att = F.scaled_dot_product_attention(qkv[:, 0, :, None], cache[0, :, :, : step + 1], cache[1, :, :, : step + 1])
        x = F.layer_norm(torch.addmm(so_b, att.reshape(batch, d), so_t).add_(x), shape, n1_w, n1_b, eps)
        q = torch.addmm(cq_b, x, cq_t).view(batch, heads, 1, d // heads)
        attention = None
        if need_weights:
            attention = (q @ cross_kv[0].transpose(-2, -1) / math.sqrt(d // heads)).softmax(dim=-1)  # (B, h, 1, N)
            att = attention @ cross_kv[1]
        else:
            att = F.scaled_dot_product_attention(q, cross_kv[0], cross_kv[1])
        x = F.layer_norm(torch.addmm(co_b, att.reshape(batch, d), co_t).add_(x), shape, n2_w, n2_b, eps)
        x = torch.addmm(f2_b, F.gelu(torch.addmm(f1_b, x, f1_t)), f2_t).add_(x)
        return F.layer_norm(x, shape, n3_w, n3_b, eps), attention


def remade_on_change(owner: nn.Module, make, sources: tuple[nn.Module, ...] | None = None):
    """make() once (kept on `owner`), again only when a parameter of `sources` (default: `owner`) was
    replaced or changed in place. make() must read only those parameters (and constant buffers)."""
    params = owner.__dict__.get("_params")
    if params is None:
        params = owner.__dict__["_params"] = tuple(p for m in (sources or (owner,)) for p in m.parameters())
    key = tuple((p.data_ptr(), p._version) for p in params)
    cached = owner.__dict__.get("_remade")
    if cached is None or cached[0] != key:
        with torch.no_grad():
            cached = owner.__dict__["_remade"] = (key, make())
    return cached[1]


class StepWeights(NamedTuple):
    """A decoder layer's tensors for step_cached: matrices transposed for `addmm(bias, x, W^T)`, the
    self-attention query, key and value projections in one. A tuple, so a step unpacks it in one go."""

    qkv_t: torch.Tensor  # (d, 3d)
    qkv_b: torch.Tensor  # (3d,)
    self_out_t: torch.Tensor  # (d, d)
    self_out_b: torch.Tensor
    norm1_w: torch.Tensor
    norm1_b: torch.Tensor
    cross_q_t: torch.Tensor  # (d, d)
    cross_q_b: torch.Tensor
    cross_out_t: torch.Tensor  # (d, d)
    cross_out_b: torch.Tensor
    norm2_w: torch.Tensor
    norm2_b: torch.Tensor
    fc1_t: torch.Tensor  # (d, ffn)
    fc1_b: torch.Tensor
    fc2_t: torch.Tensor  # (ffn, d)
    fc2_b: torch.Tensor
    norm3_w: torch.Tensor
    norm3_b: torch.Tensor
    eps: float
    heads: int


class HeadWeights(NamedTuple):
    """The token embedding and the knot / point heads laid out for one decoding step (see StepWeights)."""

    embed_t: torch.Tensor  # (3, d)
    embed_bias: torch.Tensor  # (L, d) embedding bias plus the position of every step
    knot1_t: torch.Tensor  # (d, d)
    knot2_t: torch.Tensor  # (d, 1)
    point1_t: torch.Tensor  # (d + 1, d)
    point2_t: torch.Tensor  # (d, 2)
