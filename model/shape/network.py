"""SplineFormer: ViT encoder + CNN tip predictor + autoregressive B-spline token decoder (docs/design.md).

A frame (B, 1, S, S) normalised to [-1, 1] is cut into patches, linearly embedded, given 2-D sinusoidal
positions and read by a post-LN transformer encoder. A small strided CNN predicts the tip (soft-argmax of a
heatmap at 1/4 resolution) and the first knot: that is the first token (t_0, x_0, y_0), all in [0, 1]. The
decoder (masked self-attention, cross-attention to the encoder output, FFN; post-LN) reads tokens 0..i and
predicts token i+1 and whether token i is the last one (end of sequence).

Token heads: the knot increment is Softplus (so knots never decrease), the control point is predicted from
[knot, hidden] as an offset to the previous control point, EOS is a logit.

Generation is batched and greedy with a key/value cache (the encoder output's cross-attention keys/values
are computed once, self-attention keys/values grow by one row a step); `generate_uncached` recomputes the
whole prefix every step and exists to check the cache and to measure it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

TOKEN_DIM = 3  # (t, x, y)
MIN_TOKENS = 4  # a cubic B-spline needs at least 4 control points


@dataclass(frozen=True)
class SplineFormerConfig:
    """Network size and decoding rules; stored as JSON beside every checkpoint."""

    image_size_px: int = 256  # square input side (frames are resized to it)
    patch_size_px: int = 16  # encoder patch side
    d_model: int = 128  # transformer width
    num_heads: int = 4  # attention heads (encoder and decoder)
    encoder_layers: int = 3  # N_e post-LN encoder layers
    decoder_layers: int = 3  # N_D post-LN decoder layers
    ffn_dim: int = 256  # hidden width of the GELU feed-forward blocks (2d: the CPU budget; the paper uses 4d)
    dropout: float = 0.0  # dropout in attention outputs and FFNs (0 for the small CPU model: few epochs, no overfitting)
    max_tokens: int = 23  # longest token sequence (control points)
    tip_channels: int = 32  # width of the CNN tip predictor
    eos_threshold: float = 0.5  # stop when sigmoid(EOS) exceeds this ...
    min_tokens: int = MIN_TOKENS  # ... and at least this many tokens exist (cubic needs 4)

    def __post_init__(self) -> None:
        if self.image_size_px % self.patch_size_px:
            raise ValueError(f"image_size_px {self.image_size_px} is not a multiple of patch_size_px {self.patch_size_px}")
        if self.image_size_px % 16:
            raise ValueError(f"image_size_px {self.image_size_px} must be a multiple of 16 (tip CNN strides)")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if self.d_model % 4:
            raise ValueError(f"d_model {self.d_model} must be a multiple of 4 (2-D sinusoidal positions)")
        if min(self.encoder_layers, self.decoder_layers, self.ffn_dim, self.tip_channels) < 1:
            raise ValueError("layers, ffn_dim and tip_channels must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.min_tokens < MIN_TOKENS or self.max_tokens < self.min_tokens:
            raise ValueError(f"need {MIN_TOKENS} <= min_tokens <= max_tokens, got {self.min_tokens}, {self.max_tokens}")
        if not 0.0 < self.eos_threshold < 1.0:
            raise ValueError(f"eos_threshold must be in (0, 1), got {self.eos_threshold}")

    @property
    def grid_size(self) -> int:
        return self.image_size_px // self.patch_size_px

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SplineFormerConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown SplineFormerConfig field(s): {', '.join(unknown)}")
        return cls(**data)


def small_config() -> SplineFormerConfig:
    """CPU default: 256 px, patch 16, d 128, 4 heads, 3 + 3 layers, FFN 256, no dropout."""
    return SplineFormerConfig()


def paper_config() -> SplineFormerConfig:
    """The paper's size: 1024 px, patch 32, d 512, 8 heads, 6 + 6 layers, FFN 4d, 23 tokens."""
    return SplineFormerConfig(
        image_size_px=1024, patch_size_px=32, d_model=512, num_heads=8, encoder_layers=6, decoder_layers=6,
        ffn_dim=2048, max_tokens=23, tip_channels=32, dropout=0.1,
    )


CONFIGS = {"small": small_config, "paper": paper_config}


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
        return _remade_on_change(self, self._make_step_weights)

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


def _remade_on_change(owner: nn.Module, make, sources: tuple[nn.Module, ...] | None = None):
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


# ---------------------------------------------------------------- tip predictor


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
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.stem = nn.Sequential(_conv(1, c // 2, stride=2), _conv(c // 2, c, stride=2))  # 1/4
        self.down = nn.Sequential(_conv(c, 2 * c, stride=2), _conv(2 * c, 2 * c, stride=2))  # 1/16
        self.context = nn.Sequential(_conv(2 * c, 2 * c, dilation=2), _conv(2 * c, 2 * c, dilation=4))
        self.fuse = nn.Sequential(nn.Conv2d(3 * c, c, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True), _conv(c, c))
        self.heatmap = nn.Conv2d(c, 1, 3, padding=1)
        self.knot = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(inplace=True), nn.Linear(c, 1))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image (B, 1, S, S) -> first token (B, 3) = (t_0, x_0, y_0) and heatmap probabilities (B, S/4, S/4)."""
        fine = self.stem(image)  # (B, c, S/4, S/4)
        coarse = self.context(self.down(fine))  # (B, 2c, S/16, S/16)
        up = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        logits = self.heatmap(self.fuse(torch.cat([fine, up], dim=1)))[:, 0]  # (B, h, w)
        batch, height, width = logits.shape
        prob = logits.float().reshape(batch, -1).softmax(dim=-1).reshape(batch, height, width)
        # Cell centres in normalised image coordinates.
        ys = (torch.arange(height, device=image.device, dtype=prob.dtype) + 0.5) / height
        xs = (torch.arange(width, device=image.device, dtype=prob.dtype) + 0.5) / width
        x0 = (prob.sum(dim=1) * xs).sum(dim=-1)
        y0 = (prob.sum(dim=2) * ys).sum(dim=-1)
        t0 = torch.sigmoid(self.knot(coarse.mean(dim=(2, 3))).float())[:, 0]
        return torch.stack([t0, x0, y0], dim=-1), prob


# ---------------------------------------------------------------- the network


@dataclass
class Generation:
    """Greedy decoding result for a batch (tensors on the model's device)."""

    tokens: torch.Tensor  # (B, L, 3) in [0, 1], rows >= lengths[b] are zero
    lengths: torch.Tensor  # (B,) int64 number of real tokens
    eos_prob: torch.Tensor  # (B, L) sigmoid(EOS) after each token
    tip_heatmap: torch.Tensor  # (B, S/4, S/4) tip probabilities
    memory: torch.Tensor  # (B, N, d) encoder output
    cross_attention: torch.Tensor | None = None  # (B, L, h, N) final-layer cross-attention per token (row 0 unused)
    encoder_attention: torch.Tensor | None = None  # (B, h, N, N) final encoder layer self-attention


class SplineFormer(nn.Module):
    def __init__(self, config: SplineFormerConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or small_config()
        d = config.d_model
        p = config.patch_size_px
        self.patch_embed = nn.Linear(p * p, d)
        self.register_buffer("encoder_pos", sinusoid_2d(config.grid_size, d), persistent=False)
        self.encoder = nn.ModuleList([EncoderLayer(config) for _ in range(config.encoder_layers)])
        self.tip = TipPredictor(config.tip_channels)
        self.token_embed = nn.Linear(TOKEN_DIM, d)
        self.register_buffer("decoder_pos", sinusoid_1d(config.max_tokens, d), persistent=False)
        self.decoder = nn.ModuleList([DecoderLayer(config) for _ in range(config.decoder_layers)])
        self.knot_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1), nn.Softplus())
        self.point_head = nn.Sequential(nn.Linear(d + 1, d), nn.GELU(), nn.Linear(d, 2))
        self.eos_head = nn.Linear(d, 1)
        self.embed_dropout = nn.Dropout(config.dropout)
        # Small start for the offset heads: the first steps begin near "no move" instead of random jumps.
        nn.init.normal_(self.point_head[-1].weight, std=1e-3)
        nn.init.zeros_(self.point_head[-1].bias)

    # -------------------------------------------------------------- encoder

    def patchify(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, S) -> (B, N, p*p) row-major patches."""
        p = self.config.patch_size_px
        batch, _, height, width = image.shape
        patches = image.reshape(batch, height // p, p, width // p, p).permute(0, 1, 3, 2, 4)
        return patches.reshape(batch, (height // p) * (width // p), p * p)

    def encode(self, image: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """image (B, 1, S, S) -> memory (B, N, d) and the final layer's attention (B, h, N, N) if asked."""
        self._check_image(image)
        x = self.embed_dropout(self.patch_embed(self.patchify(image)) + self.encoder_pos)
        weights = None
        for index, layer in enumerate(self.encoder):  # chained: each layer reads the previous one's output
            x, weights = layer(x, need_weights=need_weights and index == len(self.encoder) - 1)
        return x, weights

    def _check_image(self, image: torch.Tensor) -> None:
        size = self.config.image_size_px
        if image.ndim != 4 or image.shape[1] != 1 or image.shape[2] != size or image.shape[3] != size:
            raise ValueError(f"expected images (B, 1, {size}, {size}), got {tuple(image.shape)}")

    # -------------------------------------------------------------- decoder

    def embed_tokens(self, tokens: torch.Tensor, start: int = 0) -> torch.Tensor:
        """tokens (B, L, 3) at positions start..start+L-1 -> (B, L, d)."""
        length = tokens.shape[1]
        return self.embed_dropout(self.token_embed(tokens) + self.decoder_pos[start : start + length])

    def step_head_weights(self) -> HeadWeights:
        """HeadWeights for heads_step and the cached embedding; remade only when their parameters changed."""
        def make() -> HeadWeights:
            return HeadWeights(
                self.token_embed.weight.t().contiguous(), self.token_embed.bias + self.decoder_pos,
                *(m.weight.t().contiguous() for m in (self.knot_head[0], self.knot_head[2], self.point_head[0],
                                                       self.point_head[2])),
            )

        return _remade_on_change(self, make, (self.token_embed, self.knot_head, self.point_head))

    def heads_step(
        self, hidden: torch.Tensor, previous: torch.Tensor, weights: HeadWeights
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """heads() for one position: hidden (B, d), previous (B, 3) -> next token (B, 3), EOS logit (B,)."""
        kh, ph = self.knot_head, self.point_head
        hidden_knot = F.gelu(torch.addmm(kh[0].bias, hidden, weights.knot1_t))
        knot = F.softplus(torch.addmm(kh[2].bias, hidden_knot, weights.knot2_t)).add_(previous[:, :1])
        inner = F.gelu(torch.addmm(ph[0].bias, torch.cat([knot, hidden], dim=-1), weights.point1_t))
        point = torch.addmm(ph[2].bias, inner, weights.point2_t).add_(previous[:, 1:])
        return torch.cat([knot, point], dim=-1), self.eos_head(hidden[:, None])[:, 0, 0]

    def heads(self, hidden: torch.Tensor, previous: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """hidden (B, L, d) at token i, previous tokens (B, L, 3) -> next tokens (B, L, 3), EOS logits (B, L)."""
        knot = previous[..., :1] + self.knot_head(hidden)  # never decreases
        point = previous[..., 1:] + self.point_head(torch.cat([knot, hidden], dim=-1))
        return torch.cat([knot, point], dim=-1), self.eos_head(hidden)[..., 0]

    def decode(
        self, tokens: torch.Tensor, memory: torch.Tensor, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Teacher-forced (or uncached) pass over tokens (B, L, 3): next tokens (B, L, 3), EOS logits (B, L)."""
        x = self.embed_tokens(tokens)
        weights = None
        for index, layer in enumerate(self.decoder):
            last = index == len(self.decoder) - 1
            x, weights = layer(
                x, layer.self_attn.project_kv(x), layer.cross_attn.project_kv(memory), need_weights=need_weights and last
            )
        next_tokens, eos_logits = self.heads(x, tokens)
        return next_tokens, eos_logits, weights

    def forward(self, image: torch.Tensor, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training pass with teacher forcing on ground-truth tokens (B, L, 3).

        Returns `first` (B, 3) from the tip predictor, `next` (B, L, 3) where row i predicts token i+1,
        `eos_logits` (B, L) where row i says whether token i is the last, `tip_heatmap` (B, S/4, S/4).
        """
        memory, _ = self.encode(image)
        first, heatmap = self.tip(image)
        next_tokens, eos_logits, _ = self.decode(tokens, memory)
        return {"first": first, "next": next_tokens, "eos_logits": eos_logits, "tip_heatmap": heatmap}

    # -------------------------------------------------------------- generation

    @torch.no_grad()
    def generate(self, image: torch.Tensor, need_weights: bool = False, use_cache: bool = True) -> Generation:
        """Greedy batched decoding, stopping per sample at EOS (after at least `min_tokens` tokens)."""
        memory, encoder_weights = self.encode(image, need_weights=need_weights)
        first, heatmap = self.tip(image)
        if use_cache:
            result = self._generate_cached(first.to(memory.dtype), memory, need_weights)
        else:
            result = self._generate_uncached(first.to(memory.dtype), memory, need_weights)
        tokens, lengths, eos_prob, cross = result
        return Generation(tokens, lengths, eos_prob, heatmap, memory, cross, encoder_weights)

    @torch.no_grad()
    def decode_greedy(self, first: torch.Tensor, memory: torch.Tensor, use_cache: bool = True, ignore_eos: bool = False):
        """Decoding alone (for benchmarks): first tokens (B, 3), memory (B, N, d) -> (tokens, lengths, eos_prob).

        ignore_eos=True decodes all max_tokens tokens (the worst case) whatever the EOS head says.
        """
        run = self._generate_cached if use_cache else self._generate_uncached
        self._ignore_eos = ignore_eos
        try:
            tokens, lengths, eos_prob, _ = run(first.to(memory.dtype), memory, False)
        finally:
            self._ignore_eos = False
        return tokens, lengths, eos_prob

    def generate_uncached(self, image: torch.Tensor, need_weights: bool = False) -> Generation:
        """The same decoding without a cache: the whole prefix (and the memory projection) every step."""
        return self.generate(image, need_weights=need_weights, use_cache=False)

    def _stop_rule(self, step: int, eos_prob: torch.Tensor) -> torch.Tensor | None:
        """(B,) bool: which samples stop after token `step` (0-based); None when none may stop yet."""
        count = step + 1
        if count >= self.config.max_tokens:
            return torch.ones_like(eos_prob, dtype=torch.bool)
        if count < self.config.min_tokens or getattr(self, "_ignore_eos", False):
            return None
        return eos_prob > self.config.eos_threshold

    def _generate_cached(self, first: torch.Tensor, memory: torch.Tensor, need_weights: bool):
        batch = first.shape[0]
        max_len = self.config.max_tokens
        cross_kv = [layer.cross_attn.project_kv(memory) for layer in self.decoder]
        step_weights = [layer.step_weights() for layer in self.decoder]
        head_weights = self.step_head_weights()
        heads, head_dim = self.config.num_heads, self.config.d_model // self.config.num_heads
        # Self-attention cache: (layers, 2, B, h, L, dh); step i writes row i and attends to rows 0..i.
        cache = memory.new_zeros(len(self.decoder), 2, batch, heads, max_len, head_dim)
        tokens = memory.new_zeros(batch, max_len, TOKEN_DIM)
        eos_prob = memory.new_zeros(batch, max_len)
        cross = memory.new_zeros(batch, max_len, self.config.num_heads, memory.shape[1]) if need_weights else None
        lengths = torch.zeros(batch, dtype=torch.long, device=memory.device)
        done = torch.zeros(batch, dtype=torch.bool, device=memory.device)
        current = first  # (B, 3)
        for step in range(max_len):
            # Rows written after a sample is done lie past its length: _finish zeroes them.
            tokens[:, step] = current
            lengths += ~done
            x = torch.addmm(head_weights.embed_bias[step], current, head_weights.embed_t)  # (B, d); no dropout in eval
            weights = None
            for index, layer in enumerate(self.decoder):
                last = index == len(self.decoder) - 1
                x, weights = layer.step_cached(
                    x, cache[index], step, cross_kv[index], step_weights[index], need_weights=need_weights and last
                )
            next_token, eos_logit = self.heads_step(x, current, head_weights)
            prob = torch.sigmoid(eos_logit)
            eos_prob[:, step] = prob
            if cross is not None and step + 1 < max_len:
                cross[:, step + 1] = weights[:, :, 0]  # the query at token i places token i+1
            stop = self._stop_rule(step, prob)
            if stop is not None:
                done |= stop
                if bool(done.all()):
                    break
            current = next_token
        return self._finish(tokens, lengths, eos_prob, cross)

    def _generate_uncached(self, first: torch.Tensor, memory: torch.Tensor, need_weights: bool):
        batch = first.shape[0]
        max_len = self.config.max_tokens
        tokens = memory.new_zeros(batch, max_len, TOKEN_DIM)
        eos_prob = memory.new_zeros(batch, max_len)
        cross = memory.new_zeros(batch, max_len, self.config.num_heads, memory.shape[1]) if need_weights else None
        lengths = torch.zeros(batch, dtype=torch.long, device=memory.device)
        done = torch.zeros(batch, dtype=torch.bool, device=memory.device)
        prefix = first[:, None, :]
        for step in range(max_len):
            tokens[:, step] = torch.where(done[:, None], tokens[:, step], prefix[:, -1])
            lengths = torch.where(done, lengths, lengths + 1)
            next_tokens, eos_logits, weights = self.decode(prefix, memory, need_weights=need_weights)
            prob = torch.sigmoid(eos_logits[:, -1])
            eos_prob[:, step] = torch.where(done, eos_prob[:, step], prob)
            if cross is not None and step + 1 < max_len:
                cross[:, step + 1] = weights[:, :, -1]
            stop = self._stop_rule(step, prob)
            if stop is not None:
                done = done | stop
                if bool(done.all()):
                    break
            prefix = torch.cat([prefix, next_tokens[:, -1:]], dim=1)
        return self._finish(tokens, lengths, eos_prob, cross)

    @staticmethod
    def _finish(tokens, lengths, eos_prob, cross):
        valid = torch.arange(tokens.shape[1], device=tokens.device)[None, :] < lengths[:, None]  # (B, L)
        tokens = tokens * valid[..., None]
        eos_prob = eos_prob * valid
        if cross is not None:
            cross = cross * valid[:, :, None, None]
        return tokens, lengths, eos_prob, cross

    def pooled_features(self, memory: torch.Tensor) -> torch.Tensor:
        """(B, N, d) -> (B, d) mean over patches (the policy's image features)."""
        return memory.mean(dim=1)
