"""Checkpoints: safetensors + JSON round trip, rebuild from the JSON alone, clear errors."""

import json

import pytest
import torch

from model.checkpoint import config_path, load_checkpoint, save_checkpoint
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.unet import UNet, UNetConfig

torch.set_num_threads(1)

TINY = SplineFormerConfig(
    image_size_px=32, patch_size_px=8, d_model=32, num_heads=4, encoder_layers=1, decoder_layers=1, ffn_dim=64,
    max_tokens=8, tip_channels=8,
)


def test_round_trip_rebuilds_from_json(tmp_path):
    torch.manual_seed(0)
    model = SplineFormer(TINY).eval()
    path = save_checkpoint(tmp_path / "m.safetensors", model, {"note": "x"})
    document = json.loads(config_path(path).read_text())
    assert document["model"] == "splineformer" and document["config"]["d_model"] == 32
    assert set(document["config"]) == set(TINY.to_dict())  # every field written: no reliance on code defaults
    loaded, doc = load_checkpoint(path)
    assert doc["meta"] == {"note": "x"} and loaded.config == TINY
    images = torch.randn(2, 1, 32, 32)
    assert torch.equal(model.generate(images).tokens, loaded.generate(images).tokens)


def test_unet_round_trip(tmp_path):
    model = UNet(UNetConfig(image_size_px=32, base_channels=4, levels=3)).eval()
    loaded, _ = load_checkpoint(save_checkpoint(tmp_path / "u.safetensors", model))
    x = torch.randn(1, 1, 32, 32)
    assert torch.equal(model(x), loaded(x))


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.safetensors"):
        load_checkpoint(tmp_path / "nothere.safetensors")
    path = save_checkpoint(tmp_path / "m.safetensors", SplineFormer(TINY))
    path.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="m.safetensors is corrupt"):
        load_checkpoint(path)
    path2 = save_checkpoint(tmp_path / "k.safetensors", SplineFormer(TINY))
    config_path(path2).write_text("{not json")
    with pytest.raises(ValueError, match="k.json is not valid JSON"):
        load_checkpoint(path2)
    path3 = save_checkpoint(tmp_path / "j.safetensors", SplineFormer(TINY))
    document = json.loads(config_path(path3).read_text())
    document["config"]["d_model"] = 64
    config_path(path3).write_text(json.dumps(document))
    with pytest.raises(ValueError, match="does not match its config j.json"):
        load_checkpoint(path3)
    config_path(path3).unlink()
    with pytest.raises(FileNotFoundError, match="j.json not found"):
        load_checkpoint(path3)
