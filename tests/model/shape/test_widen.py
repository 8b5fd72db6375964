"""Widening a trained tip CNN (model/shape/widen.py, `train --init CKPT --set tip_channels=N`)."""

import pytest
import torch

from model.checkpoint import load_checkpoint, save_checkpoint
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.synthetic_curves import write_dataset
from model.shape.widen import widen_tip

torch.set_num_threads(1)

NARROW = SplineFormerConfig(
    image_size_px=64, patch_size_px=16, d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, ffn_dim=32,
    max_tokens=12, tip_channels=8, stem="conv", stem_channels=4, wire_head=True, curve_source="wire_map",
)


def _trained_looking(config: SplineFormerConfig) -> SplineFormer:
    """A network whose batch-norm statistics and affine terms are not the fresh ones (as after training)."""
    torch.manual_seed(0)
    model = SplineFormer(config)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


def test_a_widened_tip_cnn_computes_what_the_narrow_one_did():
    narrow = _trained_looking(NARROW)
    wide = widen_tip(narrow, 14).eval()
    assert wide.config.tip_channels == 14 and narrow.config.tip_channels == 8
    assert sum(p.numel() for p in wide.tip.parameters()) > 2 * sum(p.numel() for p in narrow.tip.parameters())
    image = torch.randn(3, 1, 64, 64)
    with torch.no_grad():
        for old, new in zip(narrow.tip.predict(image), wide.tip.predict(image), strict=True):
            torch.testing.assert_close(new, old, atol=1e-5, rtol=1e-5)  # first token, tip heatmap, wire logits
        assert torch.equal(narrow.presence_logits(narrow.encode(image)[0]), wide.presence_logits(wide.encode(image)[0]))


def test_the_new_channels_learn():
    wide = widen_tip(_trained_looking(NARROW), 12).train()
    _, _, wire = wide.tip.predict(torch.randn(2, 1, 64, 64))
    wire.square().mean().backward()
    grad = wide.tip.wire.weight.grad  # (1, 12, 3, 3): the inputs 8..11 are the new channels
    assert grad[:, 8:].abs().sum() > 0


def test_a_tip_cnn_cannot_be_narrowed_or_made_odd():
    narrow = SplineFormer(NARROW)
    with pytest.raises(ValueError, match="only grow"):
        widen_tip(narrow, 6)
    with pytest.raises(ValueError, match="even"):
        widen_tip(narrow, 11)


def test_train_init_with_a_wider_tip_channels_starts_from_the_widened_checkpoint(tmp_path):
    from console.cli import main

    data = write_dataset(tmp_path / "data", frames=16, size_px=64, seed=5, videos=4, no_wire=6)
    init = tmp_path / "narrow.safetensors"
    save_checkpoint(init, _trained_looking(NARROW), {})
    run = tmp_path / "run"
    assert main(["train", "--config", "real", "--init", str(init), "--data", str(data), "--out", str(run),
                 "--epochs", "1", "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1", "--no-progress",
                 "--parts", "wire", "--set", "tip_channels=12", "--lr", "1e-9", "--warmup-steps", "1"]) == 0
    after, document = load_checkpoint(run / "last.safetensors")
    assert after.config.tip_channels == 12 and document["config"]["tip_channels"] == 12
    before, _ = load_checkpoint(init)
    old, new = before.state_dict(), after.state_dict()
    assert all(torch.equal(old[k], new[k]) for k in old if not k.startswith("tip."))  # the transformer untouched
    # At a learning rate of 1e-9 the old weights keep their values in the leading block.
    torch.testing.assert_close(new["tip.stem.0.0.weight"][:4], old["tip.stem.0.0.weight"], atol=1e-6, rtol=0)
