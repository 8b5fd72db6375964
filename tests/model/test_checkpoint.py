"""Checkpoints: safetensors + JSON round trip, rebuild from the JSON alone, old versions, clear errors."""

import json

import pytest
import torch

from model.checkpoint import (
    FORMAT_VERSION,
    config_path,
    load_checkpoint,
    read_config,
    save_checkpoint,
    upgrade_config,
)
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


def _tiny_policy():
    from model.policy.config import PolicyConfig
    from model.policy.network import build_network
    from model.policy.spline_policy import SplinePolicy

    torch.manual_seed(0)
    return SplinePolicy(PolicyConfig(hidden=16, layers=1), build_network(PolicyConfig(hidden=16, layers=1)).eval(),
                        {"note": "old"})


def test_every_kind_writes_the_same_versioned_document(tmp_path):
    from model.policy.image_bc import ImageBCConfig, ImageBCPolicy
    from model.policy.image_bc import build_network as build_cnn

    shape = save_checkpoint(tmp_path / "shape.safetensors", SplineFormer(TINY))
    policy = _tiny_policy().save(tmp_path / "policy")
    cnn_config = ImageBCConfig(image_px=32, channels=(8, 8), hidden=16, history=2)
    cnn = ImageBCPolicy(cnn_config, build_cnn(cnn_config), {}).save(tmp_path / "cnn.json")
    for path, kind in ((shape, "splineformer"), (policy, "splineformer-policy"), (cnn, "image-bc-policy")):
        assert path.suffix == ".safetensors" and path.is_file()
        document = json.loads(config_path(path).read_text())
        assert list(document) == ["format_version", "model", "config", "meta"]
        assert document["format_version"] == FORMAT_VERSION == 2 and document["model"] == kind
        assert read_config(path, kind)["model"] == kind


def test_version_1_shape_json_still_loads(tmp_path):
    model = SplineFormer(TINY).eval()
    path = save_checkpoint(tmp_path / "m.safetensors", model, {"note": "v1"})
    v1 = {"format_version": 1, "model": "splineformer", "config": TINY.to_dict(), "meta": {"note": "v1"}}
    config_path(path).write_text(json.dumps(v1, indent=2, sort_keys=True) + "\n")  # the version-1 writer's layout
    loaded, document = load_checkpoint(path)
    assert document == {"format_version": 2, "model": "splineformer", "config": TINY.to_dict(), "meta": {"note": "v1"}}
    images = torch.randn(1, 1, 32, 32)
    assert torch.equal(model.generate(images).tokens, loaded.generate(images).tokens)


def test_unversioned_policy_json_still_loads(tmp_path):
    from model.policy.spline_policy import SplinePolicy

    policy = _tiny_policy()
    weights = policy.save(tmp_path / "p")
    old = {"kind": "splineformer-policy", "config": policy.config.to_json(), "meta": {"note": "old"}}
    (tmp_path / "p.json").write_text(json.dumps(old, indent=2))  # the old policy writer's layout
    loaded = SplinePolicy.load(tmp_path / "p")
    assert loaded.config == policy.config and loaded.meta == {"note": "old"}
    compact = torch.randn(3, policy.config.compact_dim)
    assert torch.equal(policy.network.actions(compact), loaded.network.actions(compact))
    old["kind"] = "image-bc-policy"
    (tmp_path / "p.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"p\.json: field 'kind' says checkpoint kind 'image-bc-policy'"):
        SplinePolicy.load(weights)


def test_newer_version_and_wrong_kind_name_the_file_and_field(tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", SplineFormer(TINY))
    document = json.loads(config_path(path).read_text())
    for version in (3, "2", None, True):
        config_path(path).write_text(json.dumps({**document, "format_version": version}))
        with pytest.raises(ValueError, match=r"m\.json: field 'format_version' is"):
            load_checkpoint(path)
    config_path(path).write_text(json.dumps({**document, "model": "transformer"}))
    with pytest.raises(ValueError, match=r"m\.json: field 'model' is 'transformer', not a known checkpoint kind"):
        load_checkpoint(path)
    config_path(path).write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"m\.json: field 'model' says checkpoint kind 'splineformer', expected 'unet'"):
        load_checkpoint(path, kind="unet")
    config_path(path).write_text(json.dumps({k: v for k, v in document.items() if k != "config"}))
    with pytest.raises(ValueError, match=r"m\.json lacks the field\(s\) \['config'\]"):
        load_checkpoint(path)


def test_upgrade_config_rewrites_old_json_and_leaves_the_weights(tmp_path):
    policy = _tiny_policy()
    weights = policy.save(tmp_path / "p")
    old = {"kind": "splineformer-policy", "config": policy.config.to_json(), "meta": {"note": "old"}}
    (tmp_path / "p.json").write_text(json.dumps(old))
    before = weights.read_bytes()
    upgrade_config(weights)
    assert weights.read_bytes() == before
    assert json.loads((tmp_path / "p.json").read_text()) == {
        "format_version": 2, "model": "splineformer-policy", "config": json.loads(json.dumps(old["config"])),
        "meta": {"note": "old"}}
