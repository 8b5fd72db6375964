"""The NumPy decoding loop (model/shape/numpy_decoder.py) gives the torch loop's tokens: the same lengths, the
same EOS stops and tokens within float32 rounding, also when EOS is ignored; the fast path uses it and still
gives the attention weights through torch when they are asked for."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from model.shape.fast_path import fast_model, use_numpy_decoder
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.numpy_decoder import NumpyDecoder

torch.set_num_threads(1)

SMALL = SplineFormerConfig(image_size_px=64, patch_size_px=16, d_model=32, num_heads=4, encoder_layers=1,
                           decoder_layers=2, ffn_dim=64, max_tokens=12, min_tokens=4, tip_channels=8)


@pytest.fixture(scope="module")
def model_and_inputs():
    torch.manual_seed(0)
    model = SplineFormer(SMALL).eval()
    with torch.no_grad():
        model.eos_head.bias.fill_(-1.0)  # stops spread over the steps, not all at the first allowed one
    images = torch.randn(3, 1, 64, 64)
    with torch.inference_mode():
        memory, _ = model.encode(images)
        first, _, _ = model.tip.predict(images)
    return model, first, memory


@pytest.mark.parametrize("ignore_eos", [False, True])
def test_numpy_loop_gives_the_torch_loops_tokens_lengths_and_eos(model_and_inputs, ignore_eos, monkeypatch):
    model, first, memory = model_and_inputs
    calls = []
    numpy_generate = NumpyDecoder.generate
    monkeypatch.setattr(NumpyDecoder, "generate", lambda self, *a: calls.append(1) or numpy_generate(self, *a))
    numpy_model = use_numpy_decoder(copy.deepcopy(model))
    with torch.inference_mode():
        want = model.decode_greedy(first, memory, ignore_eos=ignore_eos)
        got = numpy_model.decode_greedy(first, memory, ignore_eos=ignore_eos)
    assert calls == [1]  # the NumPy loop decoded, with the torch loop's own stop rule
    assert torch.equal(got[1], want[1])  # the same stop for every sample
    if ignore_eos:
        assert (got[1] == SMALL.max_tokens).all()
    np.testing.assert_allclose(got[0].numpy(), want[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(got[2].numpy(), want[2].numpy(), atol=1e-5)


def test_fast_model_decodes_in_numpy_and_in_torch_where_attention_weights_are_wanted(model_and_inputs):
    model, _, _ = model_and_inputs
    fast = fast_model(model, quantize_encoder=False)
    images = torch.randn(2, 1, 64, 64)
    with torch.inference_mode():
        want, plain, weighted = model.generate(images), fast.generate(images), fast.generate(images, need_weights=True)
    assert fast.fast_path["numpy_decoder"]
    for got in (plain, weighted):
        assert torch.equal(got.lengths, want.lengths)
        np.testing.assert_allclose(got.tokens.numpy(), want.tokens.numpy(), atol=1e-4)
    assert plain.cross_attention is None and weighted.cross_attention is not None
