"""SplineFormer network: shapes, cached == uncached generation, per-sample EOS stop, attention maps."""

import numpy as np
import pytest
import torch

from model.shape.attention import cross_attention_maps, discard_lowest, encoder_attention_map
from model.shape.network import SplineFormer, SplineFormerConfig, paper_config, small_config

torch.set_num_threads(1)

TINY = SplineFormerConfig(
    image_size_px=32, patch_size_px=8, d_model=32, num_heads=4, encoder_layers=2, decoder_layers=2, ffn_dim=64,
    max_tokens=10, tip_channels=8, dropout=0.0,
)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return SplineFormer(TINY).eval()


def test_forward_shapes(model):
    images = torch.randn(3, 1, 32, 32)
    tokens = torch.rand(3, TINY.max_tokens, 3)
    out = model(images, tokens)
    assert out["first"].shape == (3, 3)
    assert out["next"].shape == (3, TINY.max_tokens, 3)
    assert out["eos_logits"].shape == (3, TINY.max_tokens)
    assert out["tip_heatmap"].shape == (3, 8, 8)
    assert torch.allclose(out["tip_heatmap"].sum(dim=(1, 2)), torch.ones(3), atol=1e-5)
    # Knots never decrease: each predicted knot is the previous one plus a Softplus increment.
    assert torch.all(out["next"][..., 0] >= tokens[..., 0])


def test_encoder_layers_are_chained(model):
    """Changing the first layer must change the output (layers feed each other, not all the input)."""
    images = torch.randn(1, 1, 32, 32)
    before, _ = model.encode(images)
    with torch.no_grad():
        model.encoder[0].ffn.fc2.bias.add_(1.0)
    after, _ = model.encode(images)
    assert not torch.allclose(before, after)


def test_wrong_image_size_is_rejected(model):
    with pytest.raises(ValueError, match="expected images"):
        model.encode(torch.randn(1, 1, 64, 64))


def test_cached_generation_equals_uncached(model):
    images = torch.randn(4, 1, 32, 32)
    cached = model.generate(images, need_weights=True)
    uncached = model.generate_uncached(images, need_weights=True)
    assert torch.equal(cached.lengths, uncached.lengths)
    assert torch.allclose(cached.tokens, uncached.tokens, atol=1e-5)
    assert torch.allclose(cached.eos_prob, uncached.eos_prob, atol=1e-5)
    assert torch.allclose(cached.cross_attention, uncached.cross_attention, atol=1e-5)


def test_generation_stops_per_sample_at_eos(model):
    """EOS bias forced so that sample 0 would stop at once and sample 1 never: lengths 4 and max."""
    images = torch.randn(2, 1, 32, 32)
    with torch.no_grad():
        model.eos_head.weight.zero_()
        model.eos_head.bias.fill_(0.0)
    original = model.eos_head.forward

    def eos(hidden):
        logits = original(hidden)
        return logits + torch.tensor([20.0, -20.0])[: hidden.shape[0], None, None]

    model.eos_head.forward = eos
    for result in (model.generate(images), model.generate_uncached(images)):
        assert result.lengths.tolist() == [TINY.min_tokens, TINY.max_tokens]
        assert torch.all(result.tokens[0, TINY.min_tokens :] == 0)  # rows after the stop are padding
        assert torch.all(result.tokens[1].abs().sum(dim=-1) > 0)


def test_attention_maps_shapes_and_ranges(model):
    images = torch.randn(1, 1, 32, 32)
    result = model.generate(images, need_weights=True)
    assert result.encoder_attention.shape == (1, TINY.num_heads, 16, 16)
    enc = encoder_attention_map(result.encoder_attention[0], TINY.grid_size, (48, 40), discard_ratio=0.5)
    assert enc.shape == (48, 40) and enc.dtype == np.float32
    assert enc.min() >= 0 and enc.max() == pytest.approx(1.0)
    n = int(result.lengths[0])
    cross = cross_attention_maps(result.cross_attention[0, :n], TINY.grid_size, (48, 40), discard_ratio=0.5)
    assert cross.shape == (n, 48, 40)
    assert cross[1:].min() >= 0 and np.allclose(cross[1:].max(axis=(1, 2)), 1.0)


def test_discard_lowest_drops_the_lowest_share():
    weights = torch.tensor([[0.1, 0.4, 0.2, 0.3]])
    kept = discard_lowest(weights, 0.5)
    assert torch.allclose(kept, torch.tensor([[0.0, 0.4, 0.0, 0.3]]))


def test_configs_validate():
    assert small_config().image_size_px == 256 and small_config().patch_size_px == 16
    paper = paper_config()
    assert (paper.image_size_px, paper.patch_size_px, paper.d_model, paper.num_heads) == (1024, 32, 512, 8)
    assert (paper.encoder_layers, paper.decoder_layers, paper.ffn_dim, paper.max_tokens) == (6, 6, 2048, 23)
    with pytest.raises(ValueError, match="multiple of patch"):
        SplineFormerConfig(image_size_px=256, patch_size_px=15)
    with pytest.raises(ValueError, match="min_tokens"):
        SplineFormerConfig(min_tokens=3)
    with pytest.raises(ValueError, match="unknown"):
        SplineFormerConfig.from_dict({"bogus": 1})


def test_cached_generation_follows_weights_changed_in_place(model):
    """The cached path keeps transposed copies of the weights; a change to any of them must reach it."""
    images = torch.randn(3, 1, 32, 32)
    model.generate(images)  # builds the copies
    with torch.no_grad():
        model.point_head[-1].weight.add_(0.05)
        model.token_embed.bias.add_(0.1)
        model.decoder[0].ffn.fc2.weight.mul_(1.5)
    cached = model.generate(images)
    uncached = model.generate_uncached(images)
    assert torch.equal(cached.lengths, uncached.lengths)
    assert torch.allclose(cached.tokens, uncached.tokens, atol=1e-5)
