"""A faster copy of a SplineFormer for CPU inference, with the same outputs within a tested tolerance.

    fast = fast_model(model)                      # a new module; `model` is left as it is
    ShapePredictor.load(fast=True)                # the same, inside the predictor

Four changes, each measured against the float model in one run (model/shape/bench.py `stage_timings`):
1. Convolutions (the tip CNN and, for the "real" preset, the conv stem): every Conv2d + BatchNorm2d pair folded
   into one Conv2d (eval mode: the batch statistics are constants) and the weights and input in channels-last
   layout, where oneDNN's CPU kernels are faster; float32 throughout, so the outputs match to rounding.
2. Encoder: int8 dynamic quantization of its Linear layers (torch.ao.quantization.quantize_dynamic: weights int8,
   activations quantised per batch).
3. Tip CNN in bfloat16 where the CPU runs it natively (AVX512-BF16 or AMX: `bf16_supported()`), its outputs
   back in float32: 9.1 -> 5.7 ms for both planes at 1 thread, the tip within 0.27 px (256 px frame) of float32
   on simulator frames, median 0.03 px.
4. Decoder: the cached greedy loop in NumPy (model/shape/numpy_decoder.py), float32 from the same weights: a
   token step is some fifty tiny products, where torch's per-op overhead is most of the cost. Frames whose
   attention maps are wanted decode in torch, which returns the cross-attention weights.

Rejected, measured on this 2-core machine: torch.compile (about 60 s to compile, no faster than 1.), ONNX Runtime
(not installed; not added as a dependency). tests/model/shape/test_fast_path.py holds the tolerance: on fixed
simulator frames, tip within 0.5 px and curve within 1 px of the float model.
"""

from __future__ import annotations

import contextlib
import copy
import types
import warnings

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from model.shape.numpy_decoder import NumpyDecoder


def fold_batch_norms(module: nn.Module) -> nn.Module:
    """Every Conv2d directly followed by a BatchNorm2d inside an nn.Sequential -> one Conv2d (in place, eval)."""
    for child in module.modules():
        if not isinstance(child, nn.Sequential):
            continue
        for i in range(len(child) - 1):
            if isinstance(child[i], nn.Conv2d) and isinstance(child[i + 1], nn.BatchNorm2d):
                child[i] = fuse_conv_bn_eval(child[i].eval(), child[i + 1].eval())
                child[i + 1] = nn.Identity()
    return module


class ChannelsLast(nn.Module):
    """Runs `inner` (an image module) on its input in channels-last layout, in `dtype` (its outputs come back as
    float32); calls through to its methods."""

    def __init__(self, inner: nn.Module, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.inner = inner.to(dtype=dtype, memory_format=torch.channels_last)
        self.dtype = dtype

    def _input(self, image: torch.Tensor) -> torch.Tensor:
        return image.to(self.dtype).contiguous(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor, *args, **kwargs):
        return _float32(self.inner(self._input(image), *args, **kwargs))

    def predict(self, image: torch.Tensor):
        """TipPredictor.predict in channels-last layout."""
        return _float32(self.inner.predict(self._input(image)))

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("inner"), name)


def _float32(outputs):
    """A tensor or a tuple of tensors (or None) as float32."""
    if isinstance(outputs, tuple):
        return tuple(_float32(o) for o in outputs)
    return outputs.float() if isinstance(outputs, torch.Tensor) else outputs


def bf16_supported() -> bool:
    """Whether oneDNN runs bfloat16 natively on this CPU (AVX512-BF16 or AMX); elsewhere it is emulated, slower."""
    with contextlib.suppress(Exception):
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def quantize_linears(module: nn.Module) -> nn.Module:
    """The module with its nn.Linear layers replaced by int8 dynamic-quantized ones (a new module)."""
    with warnings.catch_warnings():  # torch.ao.quantization announces its move to torchao; it works as it is
        warnings.simplefilter("ignore")
        return torch.ao.quantization.quantize_dynamic(module, {nn.Linear}, dtype=torch.qint8)


def fast_model(model: nn.Module, quantize_encoder: bool = True, bf16_tip: bool | None = None) -> nn.Module:
    """A copy of a SplineFormer in eval mode with folded, channels-last convolutions and (by default) an int8
    encoder; `generate`, `encode`, `pooled_features` and the rest work as on the original. `bf16_tip`: the tip
    CNN in bfloat16 (None: where the CPU runs it natively, bf16_supported())."""
    fast = copy.deepcopy(model).eval()
    bf16_tip = bf16_supported() if bf16_tip is None else bf16_tip
    fast.tip = ChannelsLast(fold_batch_norms(fast.tip), torch.bfloat16 if bf16_tip else torch.float32)
    if getattr(fast, "conv_stem", None) is not None:
        fast.conv_stem = ChannelsLast(fold_batch_norms(fast.conv_stem))
    if quantize_encoder:
        fast.encoder = nn.ModuleList(quantize_linears(layer) for layer in fast.encoder)
    use_numpy_decoder(fast)
    fast.fast_path = {"folded_channels_last": True, "int8_encoder": quantize_encoder, "numpy_decoder": True,
                      "bf16_tip_cnn": bf16_tip}
    return fast


def use_numpy_decoder(model: nn.Module) -> nn.Module:
    """`model` (a SplineFormer in eval mode, changed in place) decodes without attention weights in NumPy."""
    decoder = NumpyDecoder(model)
    torch_loop = type(model)._generate_cached

    def generate_cached(self, first: torch.Tensor, memory: torch.Tensor, need_weights: bool):
        if need_weights:  # the cross-attention weights come from the torch loop
            return torch_loop(self, first, memory, need_weights)
        return (*decoder.generate(first, memory), None)

    model._generate_cached = types.MethodType(generate_cached, model)
    return model
