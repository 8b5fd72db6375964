"""SplineFormer's cached greedy decoding in NumPy, for CPU inference (model/shape/fast_path.py).

A token step is a chain of matrix-vector products on a batch of two (d = 128): torch spends most of such a step
in per-op overhead (about 5 us an op, 50 ops a step), NumPy in a fraction of it. The maths is that of
`SplineFormer._generate_cached` with `DecoderLayer.step_cached` and `heads_step` (eval mode, no attention
weights), in float32 from the same tensors; tests/model/shape/test_numpy_decoder.py holds it to the torch loop.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.special import erf


def _gelu(x: np.ndarray) -> np.ndarray:
    """GELU, the exact (erf) form that torch's F.gelu computes by default."""
    return 0.5 * x * (1.0 + erf(x * np.float32(1.0 / math.sqrt(2.0))))


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(np.float32(0.0), x)


def _layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float) -> np.ndarray:
    """Over the last axis of (B, d), as F.layer_norm."""
    inv_d = np.float32(1.0 / x.shape[-1])
    centred = x - x.sum(axis=-1, keepdims=True) * inv_d  # sum * 1/d: np.mean costs 4x the sum on (2, 128)
    variance = (centred * centred).sum(axis=-1, keepdims=True) * inv_d
    return centred / np.sqrt(variance + np.float32(eps)) * weight + bias


def _softmax(scores: np.ndarray) -> np.ndarray:
    scores = np.exp(scores - scores.max(axis=-1, keepdims=True))
    return scores / scores.sum(axis=-1, keepdims=True)


def _np(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().float().cpu().numpy().copy()


class NumpyDecoder:
    """The decoder's weights as float32 arrays; `generate(first, memory)` runs the cached greedy loop.

    Built from a SplineFormer in eval mode; the arrays are copies, so build it again after changing the model."""

    def __init__(self, model) -> None:
        self.config = model.config
        self.layers = [tuple(_np(w) if isinstance(w, torch.Tensor) else w for w in layer.step_weights())
                       for layer in model.decoder]
        self.cross_attn = [layer.cross_attn for layer in model.decoder]  # their project_kv runs in torch
        heads = model.step_head_weights()
        self.embed_t, self.embed_bias = _np(heads.embed_t), _np(heads.embed_bias)  # (3, d), (L, d)
        self.knot1 = (_np(heads.knot1_t), _np(model.knot_head[0].bias))
        self.knot2 = (_np(heads.knot2_t), _np(model.knot_head[2].bias))
        self.point1 = (_np(heads.point1_t), _np(model.point_head[0].bias))
        self.point2 = (_np(heads.point2_t), _np(model.point_head[2].bias))
        self.eos = (_np(model.eos_head.weight.t()), _np(model.eos_head.bias))  # (d, 1), (1,)
        self.stop_rule = model._stop_rule  # the torch loop's own rule (it reads the model's ignore_eos)

    def _layer_step(self, x: np.ndarray, cache: np.ndarray, step: int, cross: tuple[np.ndarray, np.ndarray],
                    weights: tuple) -> np.ndarray:
        """DecoderLayer.step_cached: x (B, d), cache (2, B, h, L, dh), cross keys (B, h, dh, N) and values
        (B, h, N, dh)."""
        (qkv_t, qkv_b, so_t, so_b, n1_w, n1_b, cq_t, cq_b, co_t, co_b, n2_w, n2_b,
         f1_t, f1_b, f2_t, f2_b, n3_w, n3_b, eps, heads) = weights
        batch, d = x.shape
        dh = d // heads
        scale = np.float32(1.0 / math.sqrt(dh))
        qkv = (x @ qkv_t + qkv_b).reshape(batch, 3, heads, dh)
        cache[0, :, :, step] = qkv[:, 1]
        cache[1, :, :, step] = qkv[:, 2]
        q = qkv[:, 0, :, None, :]  # (B, h, 1, dh)
        keys, values = cache[0, :, :, : step + 1], cache[1, :, :, : step + 1]  # (B, h, s, dh)
        att = _softmax(q @ keys.transpose(0, 1, 3, 2) * scale) @ values  # (B, h, 1, dh)
        x = _layer_norm(att.reshape(batch, d) @ so_t + so_b + x, n1_w, n1_b, eps)
        q = (x @ cq_t + cq_b).reshape(batch, heads, 1, dh)
        att = _softmax(q @ cross[0] * scale) @ cross[1]  # (B, h, 1, dh)
        x = _layer_norm(att.reshape(batch, d) @ co_t + co_b + x, n2_w, n2_b, eps)
        x = _gelu(x @ f1_t + f1_b) @ f2_t + f2_b + x
        return _layer_norm(x, n3_w, n3_b, eps)

    def _heads(self, hidden: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SplineFormer.heads_step: hidden (B, d), previous (B, 3) -> next token (B, 3), EOS logit (B,)."""
        knot = _softplus(_gelu(hidden @ self.knot1[0] + self.knot1[1]) @ self.knot2[0] + self.knot2[1])
        knot = knot + previous[:, :1]
        inner = _gelu(np.concatenate([knot, hidden], axis=-1) @ self.point1[0] + self.point1[1])
        point = inner @ self.point2[0] + self.point2[1] + previous[:, 1:]
        return np.concatenate([knot, point], axis=-1), (hidden @ self.eos[0] + self.eos[1])[:, 0]

    def generate(self, first: torch.Tensor, memory: torch.Tensor):
        """first tokens (B, 3), memory (B, N, d) -> (tokens (B, L, 3), lengths (B,), eos_prob (B, L)) as torch
        tensors, rows past a sample's length zero (SplineFormer._finish)."""
        config = self.config
        with torch.inference_mode():
            cross = []
            for attn in self.cross_attn:
                keys, values = attn.project_kv(memory)  # (B, h, N, dh) each
                cross.append((_np(keys).transpose(0, 1, 3, 2).copy(), _np(values)))
        batch, max_len = first.shape[0], config.max_tokens
        heads = config.num_heads
        dh = config.d_model // heads
        caches = [np.zeros((2, batch, heads, max_len, dh), np.float32) for _ in self.layers]
        tokens = np.zeros((batch, max_len, first.shape[1]), np.float32)
        eos_prob = np.zeros((batch, max_len), np.float32)
        lengths = np.zeros(batch, np.int64)
        done = np.zeros(batch, bool)
        current = _np(first)
        for step in range(max_len):
            tokens[:, step] = current
            lengths += ~done
            x = current @ self.embed_t + self.embed_bias[step]
            for cache, kv, weights in zip(caches, cross, self.layers, strict=True):
                x = self._layer_step(x, cache, step, kv, weights)
            next_token, eos_logit = self._heads(x, current)
            prob = 1.0 / (1.0 + np.exp(-eos_logit))
            eos_prob[:, step] = prob
            stop = self.stop_rule(step, torch.from_numpy(prob))
            if stop is not None:
                done |= stop.numpy()
                if done.all():
                    break
            current = next_token.astype(np.float32)
        valid = np.arange(max_len)[None, :] < lengths[:, None]
        tokens *= valid[..., None]
        eos_prob *= valid
        return torch.from_numpy(tokens), torch.from_numpy(lengths), torch.from_numpy(eos_prob)
