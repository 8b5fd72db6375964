"""SplineFormer: ViT encoder + CNN tip predictor + autoregressive B-spline token decoder (docs/design.md).

A frame (B, 1, S, S) normalised to [-1, 1] is cut into patches, linearly embedded (`stem="patch"`) or
brought down to the patch grid by a strided CNN (`stem="conv"`, layers.ConvStem: thin wires survive into
the tokens), given 2-D sinusoidal positions and read by a post-LN transformer encoder. A small strided CNN
predicts the tip (soft-argmax of a heatmap at 1/4 resolution) and the first knot: that is the first token
(t_0, x_0, y_0), all in [0, 1]. The decoder (masked self-attention, cross-attention to the encoder output,
FFN; post-LN) reads tokens 0..i and predicts token i+1 and whether token i is the last one (end of sequence).

Token heads: the knot increment is Softplus (so knots never decrease), the control point is predicted from
[knot, hidden] as an offset to the previous control point, EOS is a logit.

Wire head (`wire_head=True`, the "real" preset): `wire_logits` (B, S/4, S/4), per-cell wire segmentation
logits from one 3x3 conv on the tip predictor's fused 1/4-resolution features, and `presence_logit` (B,),
"is there a guidewire in this frame at all", from a small MLP on the encoder output pooled over the patches
(mean and max concatenated: the mean sees the whole frame, the max a few patches on a short wire). Both are
logits (float32), in `forward`'s dict and on `Generation`; without the head they are absent (None there).

Generation is batched and greedy with a key/value cache (the encoder output's cross-attention keys/values
are computed once, self-attention keys/values grow by one row a step); `generate_uncached` recomputes the
whole prefix every step and exists to check the cache and to measure it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from model.shape.layers import (
    ConvStem,
    DecoderLayer,
    EncoderLayer,
    HeadWeights,
    remade_on_change,
    sinusoid_1d,
    sinusoid_2d,
)
from model.shape.tip_predictor import TipPredictor

TOKEN_DIM = 3  # (t, x, y)
STEMS = ("patch", "conv")
CURVE_SOURCES = ("decoder", "wire_map")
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
    stem: str = "patch"  # "patch": linear patch embedding; "conv": strided CNN to the patch grid (layers.ConvStem)
    stem_channels: int = 8  # conv stem width: stages of 2, 4, 8, 8, ... times this (layers.ConvStem); unused by "patch"
    wire_head: bool = False  # also predict wire_logits (B, S/4, S/4) and presence_logit (B,)
    curve_source: str = "decoder"  # predictor's curve: "decoder" (the token decoder), or "wire_map" (traced on
    #                                the wire head's map, model/shape/wire_trace.py; presence from the map too)

    def __post_init__(self) -> None:
        if self.image_size_px % self.patch_size_px:
            raise ValueError(f"image_size_px {self.image_size_px} is not a multiple of patch_size_px {self.patch_size_px}")
        if self.image_size_px % 16:
            raise ValueError(f"image_size_px {self.image_size_px} must be a multiple of 16 (tip CNN strides)")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if self.d_model % 4:
            raise ValueError(f"d_model {self.d_model} must be a multiple of 4 (2-D sinusoidal positions)")
        if min(self.encoder_layers, self.decoder_layers, self.ffn_dim, self.tip_channels, self.stem_channels) < 1:
            raise ValueError("layers, ffn_dim, tip_channels and stem_channels must be positive")
        if self.stem not in STEMS:
            raise ValueError(f"stem must be one of {STEMS}, got {self.stem!r}")
        if self.stem == "conv" and (self.patch_size_px < 2 or self.patch_size_px & (self.patch_size_px - 1)):
            raise ValueError(f"stem 'conv' needs a power-of-2 patch_size_px (stride-2 stages), got {self.patch_size_px}")
        if not isinstance(self.wire_head, bool):
            raise ValueError(f"wire_head must be true or false, got {self.wire_head!r}")
        if self.curve_source not in CURVE_SOURCES:
            raise ValueError(f"curve_source must be one of {CURVE_SOURCES}, got {self.curve_source!r}")
        if self.curve_source == "wire_map" and not self.wire_head:
            raise ValueError("curve_source 'wire_map' needs wire_head true")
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
        """Fields missing from `data` (JSON written before they existed) take their defaults, which rebuild the
        network of that time: stem "patch", no wire head."""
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


def real_config() -> SplineFormerConfig:
    """Real X-ray frames: 512 px (a 2-4 px wire of a 1024 px frame keeps 1-2 px), patch 32 (16 x 16 = 256
    tokens, as small), conv stem (16, 32, 64, 64 channels, layers.ConvStem), d 128, 4 heads, 3 + 3 layers,
    FFN 256, tip CNN 16 wide, wire head, the curve traced on the wire map. About 1.3 times the small model's encoder + tip CPU time (same decoder)."""
    return SplineFormerConfig(
        image_size_px=512, patch_size_px=32, d_model=128, num_heads=4, encoder_layers=3, decoder_layers=3,
        ffn_dim=256, tip_channels=16, stem="conv", stem_channels=8, wire_head=True, curve_source="wire_map",
    )


CONFIGS = {"small": small_config, "paper": paper_config, "real": real_config}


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
    presence_logit: torch.Tensor | None = None  # (B,) float32 logit "a guidewire is in the frame" (wire head only)
    wire_logits: torch.Tensor | None = None  # (B, S/4, S/4) float32 per-cell wire logits (wire head only)


class SplineFormer(nn.Module):
    """Frames (B, 1, S, S) -> B-spline tokens (B, L, 3): `forward` for training, `generate` for inference."""

    def __init__(self, config: SplineFormerConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or small_config()
        d = config.d_model
        p = config.patch_size_px
        if config.stem == "conv":
            self.conv_stem = ConvStem(p, d, config.stem_channels)
        else:
            self.patch_embed = nn.Linear(p * p, d)
        self.register_buffer("encoder_pos", sinusoid_2d(config.grid_size, d), persistent=False)
        self.encoder = nn.ModuleList([EncoderLayer(config) for _ in range(config.encoder_layers)])
        self.tip = TipPredictor(config.tip_channels, wire_head=config.wire_head)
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
        if config.wire_head:  # created last, so a config without the head initialises as it always did
            self.presence_head = nn.Sequential(nn.Linear(2 * d, d // 2), nn.GELU(), nn.Linear(d // 2, 1))

    # -------------------------------------------------------------- encoder

    def patchify(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, S) -> (B, N, p*p) row-major patches."""
        p = self.config.patch_size_px
        batch, _, height, width = image.shape
        patches = image.reshape(batch, height // p, p, width // p, p).permute(0, 1, 3, 2, 4)
        return patches.reshape(batch, (height // p) * (width // p), p * p)

    def embed_patches(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, S) -> (B, N, d) patch tokens before positions: linear patch embedding or the conv stem."""
        if self.config.stem == "conv":
            return self.conv_stem(image)
        return self.patch_embed(self.patchify(image))

    def encode(self, image: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """image (B, 1, S, S) -> memory (B, N, d) and the final layer's attention (B, h, N, N) if asked."""
        self._check_image(image)
        x = self.embed_dropout(self.embed_patches(image) + self.encoder_pos)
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

        return remade_on_change(self, make, (self.token_embed, self.knot_head, self.point_head))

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

    def presence_logits(self, memory: torch.Tensor) -> torch.Tensor:
        """(B, N, d) encoder output -> (B,) float32 logit that a guidewire is in the frame (wire head only)."""
        pooled = torch.cat([memory.mean(dim=1), memory.amax(dim=1)], dim=-1)
        return self.presence_head(pooled)[:, 0].float()

    def forward(self, image: torch.Tensor, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training pass with teacher forcing on ground-truth tokens (B, L, 3).

        Returns `first` (B, 3) from the tip predictor, `next` (B, L, 3) where row i predicts token i+1,
        `eos_logits` (B, L) where row i says whether token i is the last, `tip_heatmap` (B, S/4, S/4); with the
        wire head also `presence_logit` (B,) and `wire_logits` (B, S/4, S/4), float32 logits.
        """
        memory, _ = self.encode(image)
        first, heatmap, wire = self.tip.predict(image)
        next_tokens, eos_logits, _ = self.decode(tokens, memory)
        out = {"first": first, "next": next_tokens, "eos_logits": eos_logits, "tip_heatmap": heatmap}
        if self.config.wire_head:
            out["presence_logit"] = self.presence_logits(memory)
            out["wire_logits"] = wire
        return out

    # -------------------------------------------------------------- generation

    @torch.no_grad()
    def generate(self, image: torch.Tensor, need_weights: bool = False, use_cache: bool = True) -> Generation:
        """Greedy batched decoding, stopping per sample at EOS (after at least `min_tokens` tokens)."""
        memory, encoder_weights = self.encode(image, need_weights=need_weights)
        first, heatmap, wire = self.tip.predict(image)
        if use_cache:
            result = self._generate_cached(first.to(memory.dtype), memory, need_weights)
        else:
            result = self._generate_uncached(first.to(memory.dtype), memory, need_weights)
        tokens, lengths, eos_prob, cross = result
        presence = self.presence_logits(memory) if self.config.wire_head else None
        return Generation(tokens, lengths, eos_prob, heatmap, memory, cross, encoder_weights, presence, wire)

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
