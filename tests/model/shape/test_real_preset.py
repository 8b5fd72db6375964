"""The "real" shape-model preset (issue #18): conv stem, wire head (presence + wire map), frames without a wire,
the real-frame augmentation, and old checkpoints loading and behaving as before."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from common.formats.cvat import Annotation, read_cvat, write_cvat
from model.checkpoint import load_checkpoint, save_checkpoint
from model.shape.augment import augment_geometry, augment_real, dihedral_image, dihedral_points
from model.shape.dataset import SplineDataset, collate_samples, load_samples
from model.shape.frame_cache import load_frame_cache
from model.shape.loss import spline_loss, wire_target_maps
from model.shape.network import CONFIGS, SplineFormer, SplineFormerConfig, real_config
from model.shape.synthetic_curves import write_dataset

torch.set_num_threads(1)

# The real preset's layout (conv stem, wire head) at a size the tests afford.
TINY_REAL = SplineFormerConfig(
    image_size_px=64, patch_size_px=16, d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, ffn_dim=32,
    max_tokens=10, tip_channels=8, stem="conv", stem_channels=4, wire_head=True,
)
TINY_OLD = SplineFormerConfig(
    image_size_px=32, patch_size_px=8, d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, ffn_dim=32,
    max_tokens=10, tip_channels=8,
)


def _model(config):
    torch.manual_seed(0)
    return SplineFormer(config).eval()


def _tokens_for(polylines, size, max_tokens):
    """Padded ground-truth tokens of pixel polylines ((0, 2) = no wire) in a size x size frame."""
    from model.shape.bspline import curve_to_tokens, fit_polyline, pad_tokens

    seqs = [curve_to_tokens(fit_polyline(p, max_control_points=max_tokens, image_size_px=(size, size)).curve, (size, size))
            if len(p) else np.zeros((0, 3), np.float32) for p in polylines]
    tokens, eos, mask = pad_tokens(seqs, max_tokens)
    eos[~mask.any(axis=1)] = 0
    return torch.from_numpy(tokens), torch.from_numpy(eos), torch.from_numpy(mask)


def _wavy(size, phase=0.0):
    x = np.linspace(0.15 * size, 0.85 * size, 12)
    return np.stack([x, size / 2 + 0.15 * size * np.sin(x / size * 6 + phase)], axis=1)


# ---------------------------------------------------------------- configs and the network


def test_real_preset_is_512px_patch_32_conv_stem_with_wire_head():
    config = CONFIGS["real"]()
    assert config == real_config()
    assert (config.image_size_px, config.patch_size_px, config.grid_size) == (512, 32, 16)
    assert (config.stem, config.wire_head, config.d_model, config.num_heads) == ("conv", True, 128, 4)
    assert (config.encoder_layers, config.decoder_layers, config.ffn_dim, config.tip_channels) == (3, 3, 256, 16)
    for name in ("small", "paper"):
        assert (CONFIGS[name]().stem, CONFIGS[name]().wire_head) == ("patch", False)


def test_bad_stem_settings_are_refused():
    with pytest.raises(ValueError, match="stem must be"):
        SplineFormerConfig(stem="vit")
    with pytest.raises(ValueError, match="power-of-2"):
        SplineFormerConfig(image_size_px=288, patch_size_px=24, stem="conv")
    with pytest.raises(ValueError, match="wire_head"):
        SplineFormerConfig(wire_head="yes")


def test_conv_stem_gives_one_token_per_patch_grid_cell_seeing_its_own_patch():
    model = _model(TINY_REAL)
    image = torch.zeros(1, 1, 64, 64)
    tokens = model.embed_patches(image)
    assert tokens.shape == (1, TINY_REAL.grid_size**2, TINY_REAL.d_model) == (1, 16, 32)
    # One bright pixel at the centre of patch (row 1, col 2): exactly the tokens whose windows (40 px for
    # patch 16) are centred within 20 px of it change, the 3 x 3 block around its own patch (windows centred).
    lit = image.clone()
    lit[0, 0, 24, 40] = 1.0
    change = (model.embed_patches(lit) - tokens)[0].norm(dim=-1).reshape(4, 4)
    expected = torch.zeros(4, 4, dtype=torch.bool)
    expected[0:3, 1:4] = True
    assert torch.equal(change > 0, expected)
    full, _ = model.encode(lit)
    assert full.shape == (1, 16, 32)


def test_real_preset_network_encodes_512px_frames_into_256_tokens():
    model = _model(real_config())
    assert model.embed_patches(torch.zeros(1, 1, 512, 512)).shape == (1, 256, 128)


def test_wire_head_outputs_presence_and_wire_logits_in_forward_and_generate():
    model = _model(TINY_REAL)
    images = torch.randn(3, 1, 64, 64)
    out = model(images, torch.rand(3, TINY_REAL.max_tokens, 3))
    assert out["presence_logit"].shape == (3,) and out["presence_logit"].dtype == torch.float32
    assert out["wire_logits"].shape == (3, 16, 16) and out["wire_logits"].dtype == torch.float32
    assert out["tip_heatmap"].shape == (3, 16, 16)
    for generation in (model.generate(images), model.generate_uncached(images)):
        assert generation.presence_logit.shape == (3,) and generation.presence_logit.dtype == torch.float32
        assert generation.wire_logits.shape == (3, 16, 16) and generation.wire_logits.dtype == torch.float32
        torch.testing.assert_close(generation.presence_logit, out["presence_logit"])
        torch.testing.assert_close(generation.wire_logits, out["wire_logits"])
        assert not torch.all((generation.wire_logits > 0) == (generation.wire_logits < 0))  # logits, not 0..1


def test_without_wire_head_the_new_keys_are_absent():
    model = _model(TINY_OLD)
    images = torch.randn(2, 1, 32, 32)
    out = model(images, torch.rand(2, TINY_OLD.max_tokens, 3))
    assert set(out) == {"first", "next", "eos_logits", "tip_heatmap"}
    generation = model.generate(images)
    assert generation.presence_logit is None and generation.wire_logits is None


def test_old_config_json_without_new_fields_loads_as_patch_stem_with_identical_outputs(tmp_path):
    model = _model(TINY_OLD)
    path = save_checkpoint(tmp_path / "old.safetensors", model)
    document = json.loads((tmp_path / "old.json").read_text())
    for name in ("stem", "stem_channels", "wire_head"):
        del document["config"][name]  # as written before these fields existed
    (tmp_path / "old.json").write_text(json.dumps(document))
    loaded, _ = load_checkpoint(path)
    assert loaded.config.stem == "patch" and loaded.config.wire_head is False
    assert loaded.config == TINY_OLD
    images, tokens = torch.randn(2, 1, 32, 32), torch.rand(2, TINY_OLD.max_tokens, 3)
    before, after = model(images, tokens), loaded(images, tokens)
    assert set(before) == set(after) and all(torch.equal(before[k], after[k]) for k in before)
    a, b = model.generate(images), loaded.generate(images)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.lengths, b.lengths)


def test_shipped_checkpoint_still_loads_as_a_patch_model():
    from model.defaults import SHAPE_CHECKPOINT

    model, _ = load_checkpoint(SHAPE_CHECKPOINT)
    assert model.config.stem == "patch" and model.config.wire_head is False
    assert hasattr(model, "patch_embed") and not hasattr(model, "conv_stem") and not hasattr(model, "presence_head")


def test_real_checkpoint_round_trip_keeps_stem_and_wire_head(tmp_path):
    model = _model(TINY_REAL)
    loaded, document = load_checkpoint(save_checkpoint(tmp_path / "real", model))
    assert document["config"]["stem"] == "conv" and document["config"]["wire_head"] is True
    images = torch.randn(2, 1, 64, 64)
    a, b = model.generate(images), loaded.generate(images)
    assert torch.equal(a.presence_logit, b.presence_logit) and torch.equal(a.wire_logits, b.wire_logits)


# ---------------------------------------------------------------- loss


def test_wire_target_maps_draw_the_polyline_about_one_and_a_half_cells_wide():
    line = np.array([[0.2, 0.5], [0.9, 0.5]])  # horizontal, across the middle of a 16-cell grid from x = 3.2
    maps = wire_target_maps([line, np.zeros((0, 2))], 16, width_cells=1.5)
    assert maps.shape == (2, 16, 16) and maps.dtype == torch.float32
    assert 0.0 <= float(maps.min()) and float(maps.max()) <= 1.0
    column = maps[0, :, 8]
    assert float(column.sum()) == pytest.approx(1.5, abs=0.35)
    assert float(column[7] + column[8]) > 0.9 * float(column.sum())  # y = 0.5 is the border of rows 7 and 8
    assert float(maps[0, :, :2].sum()) == 0  # before the line (and its round end, 0.75 cells) starts
    assert float(maps[1].abs().sum()) == 0  # no wire: an all-zero target


def _wire_batch(has_wire):
    size = TINY_REAL.image_size_px
    polylines = [_wavy(size, i) if wire else np.zeros((0, 2)) for i, wire in enumerate(has_wire)]
    tokens, eos, mask = _tokens_for(polylines, size, TINY_REAL.max_tokens)
    target = wire_target_maps([p / size for p in polylines], size // 4)
    return tokens, eos, mask, torch.tensor(has_wire), target


def test_loss_is_finite_on_a_batch_without_any_wire_and_reaches_the_presence_head():
    model = _model(TINY_REAL).train()
    tokens, eos, mask, has_wire, target = _wire_batch([False, False, False])
    outputs = model(torch.randn(3, 1, 64, 64), tokens)
    loss, parts = spline_loss(outputs, tokens, eos, mask, has_wire=has_wire, wire_target=target)
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in parts.values())
    assert parts["wire_frames"] == 0 and parts["knot_mse"] == 0.0 and parts["presence_bce"] > 0
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)  # every parameter on the graph (DDP)
    assert model.presence_head[0].weight.grad.abs().sum() > 0
    assert model.tip.wire.weight.grad.abs().sum() > 0


def test_mixed_batch_takes_spline_terms_from_the_wire_frames_only():
    model = _model(TINY_REAL).train()
    tokens, eos, mask, has_wire, target = _wire_batch([True, False, True, False])
    outputs = model(torch.randn(4, 1, 64, 64), tokens)
    loss, parts = spline_loss(outputs, tokens, eos, mask, has_wire=has_wire, wire_target=target)
    assert torch.isfinite(loss) and parts["wire_frames"] == 2
    # The token terms equal the old loss on the wire frames alone.
    rows = torch.tensor([0, 2])
    old = {k: outputs[k][rows] for k in ("first", "next", "eos_logits", "tip_heatmap")}
    _, old_parts = spline_loss(old, tokens[rows], eos[rows], mask[rows])
    for key in ("knot_mse", "point_mse", "eos_bce", "curve_mse", "tip_l1", "tip_ce"):
        assert parts[key] == pytest.approx(old_parts[key], rel=1e-5)
    # Whatever the decoder and tip predictor say on a no-wire frame does not matter; its presence logit does.
    garbage = dict(outputs)
    for key in ("first", "next", "eos_logits", "tip_heatmap"):
        value = outputs[key].detach().clone()
        value[1] = value[1] * 0 + 0.3
        garbage[key] = value
    loss2, _ = spline_loss(garbage, tokens, eos, mask, has_wire=has_wire, wire_target=target)
    assert float(loss2.detach()) == pytest.approx(float(loss.detach()), rel=1e-5)
    flipped = dict(outputs, presence_logit=outputs["presence_logit"] + torch.tensor([0.0, 5.0, 0.0, 0.0]))
    loss3, _ = spline_loss(flipped, tokens, eos, mask, has_wire=has_wire, wire_target=target)
    assert float(loss3.detach()) > float(loss.detach())
    loss.backward()


def test_a_frame_marked_without_wire_but_holding_tokens_is_refused():
    model = _model(TINY_REAL)
    tokens, eos, mask, _, target = _wire_batch([True, True])
    outputs = model(torch.randn(2, 1, 64, 64), tokens)
    with pytest.raises(ValueError, match="without a wire"):
        spline_loss(outputs, tokens, eos, mask, has_wire=torch.tensor([True, False]), wire_target=target)
    with pytest.raises(ValueError, match="wire_target"):
        spline_loss(outputs, tokens, eos, mask)


# ---------------------------------------------------------------- augmentation


@pytest.mark.parametrize("code", range(8))
def test_rotation_flip_moves_a_bright_pixel_to_the_transformed_token(code):
    size = 32
    col, row = 5, 11  # pixel (col, row) covers [5, 6) x [11, 12)
    image = torch.full((1, 1, size, size), -1.0)
    image[0, 0, row, col] = 1.0
    tokens = torch.zeros(1, 6, 3)
    tokens[0, :4] = torch.tensor([[0.0, (col + 0.5) / size, (row + 0.5) / size], [0.3, 0.2, 0.9], [0.6, 0.7, 0.1],
                                  [1.0, 0.9, 0.8]])
    mask = torch.zeros(1, 6, dtype=torch.bool)
    mask[0, :4] = True
    polyline = tokens[0, :4, 1:].numpy().astype(np.float64)
    out_image, out_tokens, out_lines = augment_geometry(image, tokens, mask, [polyline], torch.tensor([code]))
    flat = int(out_image[0, 0].argmax())
    new_row, new_col = divmod(flat, size)
    tip = out_tokens[0, 0, 1:] * size
    assert (int(tip[0]), int(tip[1])) == (new_col, new_row)  # the tip token sits on the moved pixel
    assert torch.equal(out_tokens[0, :, 0], tokens[0, :, 0])  # knots untouched, the tip stays first
    assert torch.all(out_tokens[0, 4:] == 0)  # padding stays zero
    np.testing.assert_allclose(out_lines[0], out_tokens[0, :4, 1:].numpy(), atol=1e-6)
    assert float(image.sum()) == float(out_image.sum())  # a permutation of the pixels
    if code == 0:
        assert torch.equal(out_image, image) and torch.equal(out_tokens, tokens)


def test_the_eight_transforms_are_distinct_and_points_follow_images():
    image = torch.arange(16.0).reshape(1, 1, 4, 4)
    results = {tuple(dihedral_image(image, code).flatten().tolist()) for code in range(8)}
    assert len(results) == 8  # all rotations by multiples of 90 degrees, each with and without a flip
    point = np.array([0.3, 0.8])
    assert np.allclose(dihedral_points(point, 4), [0.8, 0.3]) and np.allclose(dihedral_points(point, 3), [0.7, 0.2])


def test_real_augmentation_keeps_the_bright_spot_at_the_tip_token():
    size, batch = 48, 16
    generator = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    images = torch.full((batch, 1, size, size), -1.0)
    tokens = torch.zeros(batch, 5, 3)
    mask = torch.zeros(batch, 5, dtype=torch.bool)
    mask[:, :4] = True
    for b in range(batch):
        col, row = rng.integers(4, size - 4, 2)
        images[b, 0, row - 1 : row + 2, col - 1 : col + 2] = 1.0  # a 3x3 spot around pixel (col, row)
        tokens[b, :4] = torch.tensor([[0.0, (col + 0.5) / size, (row + 0.5) / size], [0.4, 0.5, 0.5], [0.7, 0.2, 0.6],
                                      [1.0, 0.1, 0.1]])
    polylines = [tokens[b, :4, 1:].numpy().astype(np.float64) for b in range(batch)]
    out, out_tokens, out_lines = augment_real(images, tokens, mask, polylines, generator)
    assert out.shape == images.shape and torch.isfinite(out).all()
    moved = 0
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    for b in range(batch):
        frame = out[b, 0]
        weight = (frame - frame.median()).clamp(min=0)
        weight = weight * (weight > 0.5 * weight.max())
        centre = torch.stack([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()
        tip = out_tokens[b, 0, 1:] * size
        assert float((centre - tip).norm()) < 1.0, b
        np.testing.assert_allclose(out_lines[b][0], out_tokens[b, 0, 1:].numpy(), atol=1e-6)
        moved += not torch.equal(out_tokens[b], tokens[b])
    assert moved >= batch // 2  # most samples were rotated or flipped (7 of 8 codes move the tip)


# ---------------------------------------------------------------- frames without a wire


def test_cvat_round_trip_of_an_image_without_polyline(tmp_path):
    path = tmp_path / "annotations.xml"
    annotations = [
        Annotation("images/a.png", 64, 64, np.array([[10.0, 10.0], [50.0, 40.0]]), "0-bca-j-0-ap"),
        Annotation("images/b.png", 64, 64, np.zeros((0, 2)), "0-bca-j-0-ap"),
    ]
    write_cvat(path, annotations)
    images = ET.parse(path).getroot().findall("image")
    assert [len(image.findall("polyline")) for image in images] == [1, 0]
    assert [a.name for a in read_cvat(path)] == ["images/a.png"]  # skipped unless asked for
    back = read_cvat(path, include_empty=True)
    assert [a.name for a in back] == ["images/a.png", "images/b.png"]
    assert back[1].points_px.shape == (0, 2) and not back[1].has_wire and back[0].has_wire
    assert back[1].task == "0-bca-j-0-ap" and (back[1].width, back[1].height) == (64, 64)
    assert read_cvat(path, include_empty=True, tip="auto")[1].points_px.shape == (0, 2)
    write_cvat(tmp_path / "again.xml", back)
    assert [a.points_px.shape for a in read_cvat(tmp_path / "again.xml", include_empty=True)] == [(2, 2), (0, 2)]


def test_spline_dataset_items_without_wire_are_all_padding(tmp_path):
    write_dataset(tmp_path, frames=3, size_px=64, seed=1, videos=1, no_wire=2)
    assert len(load_samples([tmp_path])) == 3
    samples = load_samples([tmp_path], include_empty=True)
    dataset = SplineDataset(samples, image_size_px=32)
    assert [bool(dataset[i]["has_wire"]) for i in range(5)] == [True, True, True, False, False]
    empty = dataset[4]
    assert not empty["mask"].any() and float(empty["eos"].sum()) == 0 and empty["points_px"].shape == (0, 2)
    assert empty["image"].shape == (1, 32, 32)
    batch = collate_samples([dataset[0], dataset[4]])
    assert batch["has_wire"].tolist() == [True, False]


def test_frame_cache_hands_out_no_wire_frames_only_when_asked(tmp_path):
    folder = write_dataset(tmp_path / "d", frames=6, size_px=32, seed=2, videos=2, no_wire=3)
    cache_file = folder / ".splineformer_cache_32px_10tok.pt"
    plain = load_frame_cache([folder], 32, 10)
    assert len(plain) == 6 and bool(plain.has_wire.all())
    stamp = cache_file.stat().st_mtime_ns
    full = load_frame_cache([folder], 32, 10, include_empty=True)
    assert cache_file.stat().st_mtime_ns == stamp  # the same on-disk cache serves both
    assert len(full) == 9 and full.has_wire.tolist() == [True] * 6 + [False] * 3
    assert not full.mask[6:].any() and float(full.eos[6:].sum()) == 0 and float(full.tokens[6:].abs().sum()) == 0
    assert all(full.points[i].shape == (0, 2) for i in range(6, 9))
    assert torch.equal(full.images[:6], plain.images) and torch.equal(full.tokens[:6], plain.tokens)
    assert full.subset([7, 0]).has_wire.tolist() == [False, True]
    # A changed annotation file (another frame without a wire) is noticed.
    annotations = read_cvat(folder / "annotations.xml", include_empty=True)
    write_cvat(folder / "annotations.xml", annotations[:-1])
    assert len(load_frame_cache([folder], 32, 10, include_empty=True)) == 8


def test_frame_cache_from_before_has_wire_is_rebuilt_for_no_wire_readers_only(tmp_path):
    folder = write_dataset(tmp_path / "d", frames=4, size_px=32, seed=2, videos=2, no_wire=2)
    cache_file = folder / ".splineformer_cache_32px_10tok.pt"
    load_frame_cache([folder], 32, 10)
    data = torch.load(cache_file, weights_only=False)
    keep = [i for i, wire in enumerate(data["has_wire"].tolist()) if wire]  # what the old code cached
    old = {**data, "images": data["images"][keep], "tokens": data["tokens"][keep], "eos": data["eos"][keep],
           "mask": data["mask"][keep], "points": [data["points"][i] for i in keep],
           "frame_size_px": data["frame_size_px"][keep], "names": [data["names"][i] for i in keep],
           "videos": [data["videos"][i] for i in keep], "tasks": [data["tasks"][i] for i in keep]}
    del old["has_wire"]
    torch.save(old, cache_file)
    stamp = cache_file.stat().st_mtime_ns
    assert len(load_frame_cache([folder], 32, 10)) == 4  # the old cache still serves plain readers
    assert cache_file.stat().st_mtime_ns == stamp
    assert len(load_frame_cache([folder], 32, 10, include_empty=True)) == 6  # rebuilt with the empty frames
    assert "has_wire" in torch.load(cache_file, weights_only=False)


# ---------------------------------------------------------------- training end to end


def test_train_real_preset_one_epoch_writes_a_checkpoint_load_checkpoint_rebuilds(tmp_path, capsys):
    from console.cli import main

    data = write_dataset(tmp_path / "data", frames=16, size_px=64, seed=3, videos=4, no_wire=6)
    run = tmp_path / "run"
    assert main(["train", "--config", "real", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1", "--no-progress",
                 "--set", "image_size_px=64", "--set", "max_tokens=10", "--set", "d_model=32", "--set", "ffn_dim=32",
                 "--set", "encoder_layers=1", "--set", "decoder_layers=1", "--set", "tip_channels=8"]) == 0
    out = capsys.readouterr().out
    assert "without a wire" in out and "augmentation real" in out
    model, document = load_checkpoint(run / "last.safetensors")
    assert document["config"]["stem"] == "conv" and document["config"]["wire_head"] is True
    assert model.config.image_size_px == 64 and model.config.patch_size_px == 32 and model.config.d_model == 32
    assert document["meta"]["train_config"]["preset"] == "real"
    validation = document["meta"]["validation"]
    assert 0.0 <= validation["presence_accuracy"] <= 1.0 and 0.0 <= validation["wire_dice"] <= 1.0
    generation = model.generate(torch.zeros(2, 1, 64, 64))
    assert generation.presence_logit.shape == (2,) and generation.wire_logits.shape == (2, 16, 16)
