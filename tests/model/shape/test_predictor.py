"""Inference API: any frame in, spline + tip + attention + pooled features out, in input pixels."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from model.checkpoint import save_checkpoint
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.predictor import ShapePrediction, ShapePredictor, model_input, to_gray_unit
from model.shape.synthetic_curves import random_polyline, render_frame

torch.set_num_threads(1)

TINY = SplineFormerConfig(
    image_size_px=32, patch_size_px=8, d_model=32, num_heads=4, encoder_layers=1, decoder_layers=1, ffn_dim=64,
    max_tokens=8, tip_channels=8,
)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", SplineFormer(TINY))
    return ShapePredictor.load(path)


def _frame(size=64, seed=0):
    rng = np.random.default_rng(seed)
    return render_frame(rng, random_polyline(rng, size), size)


def test_prediction_fields_and_frame_coordinates(predictor):
    frame = _frame(96)[:, :80]  # non-square (96 rows, 80 columns)
    p = predictor.predict(frame)
    assert isinstance(p, ShapePrediction)
    n = len(p.tokens)
    assert p.tokens.shape == (n, 3) and n >= 4
    assert p.control_points_px.shape == (n, 2) and p.knots.shape == (n + 4,)
    assert p.curve_px.shape[1] == 2 and p.curve_px.shape[0] > n
    assert np.allclose(p.tip_px, p.curve_px[0])
    # Tokens are normalised to the model frame; pixels are in the input frame (x by width, y by height).
    assert np.allclose(p.control_points_px, p.tokens[:, 1:] * [80, 96], atol=1e-4)
    assert 0.0 <= p.eos_confidence <= 1.0 and isinstance(p.valid, bool)
    assert p.encoder_attention.shape == (96, 80) and p.encoder_attention.dtype == np.float32
    assert 0 <= p.encoder_attention.min() and p.encoder_attention.max() <= 1
    assert p.cross_attention.shape == (n, 96, 80) and p.cross_attention.max() <= 1
    assert p.pooled_features.shape == (TINY.d_model,) and p.pooled_features.dtype == np.float32
    assert p.latency_ms > 0
    assert p.presence is None and p.wire_map is None  # this network has no wire head
    assert p.support is not None and 0.0 <= p.support <= 1.0  # the image evidence (model/shape/validity.py)
    assert p.valid or p.reason
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.valid = True


def test_attention_maps_made_at_a_requested_size_match_the_full_size_maps_shrunk():
    """The console asks for 64 x 64 maps of a 1024 frame: made from the patch grid at that size, they show what
    the full-size maps show, and the curve does not depend on the size asked for."""
    torch.manual_seed(0)
    predictor = ShapePredictor(SplineFormer(TINY))
    frame = _frame(256)
    full = predictor.predict_batch([frame])[0]
    small = predictor.predict_batch([frame], attention_hw=(64, 48))[0]
    assert small.encoder_attention.shape == (64, 48) and small.cross_attention.shape == (len(small.tokens), 64, 48)
    np.testing.assert_allclose(small.curve_px, full.curve_px)
    shrunk = cv2.resize(full.encoder_attention, (48, 64), interpolation=cv2.INTER_AREA)
    assert np.abs(small.encoder_attention - shrunk).max() < 0.1
    shrunk = cv2.resize(full.cross_attention[1], (48, 64), interpolation=cv2.INTER_AREA)
    assert np.abs(small.cross_attention[1] - shrunk).max() < 0.1


def test_channels_and_dtypes_give_the_same_result(predictor):
    gray = _frame(64)
    base = predictor.predict(gray, attention=False)
    rgb = np.repeat(gray[..., None], 3, axis=2)
    rgba = np.concatenate([rgb, np.full_like(gray[..., None], 255)], axis=2)
    for variant in (rgb, rgba, rgb[..., ::-1].copy(), gray.astype(np.float32) / 255, gray.astype(np.float64),
                    gray[..., None], gray.astype(np.uint16) * 257):
        other = predictor.predict(variant, attention=False)
        assert np.allclose(other.curve_px, base.curve_px, atol=1e-3)
    assert base.encoder_attention is None and base.cross_attention is None


def test_batch_matches_single(predictor):
    frames = [_frame(64, seed) for seed in range(3)]
    batch = predictor.predict_batch(frames, attention=False)
    single = [predictor.predict(f, attention=False) for f in frames]
    for a, b in zip(batch, single, strict=True):
        assert np.allclose(a.curve_px, b.curve_px, atol=1e-4)
    assert predictor.predict_batch([]) == []


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((0, 10), np.uint8), "empty"),
        (np.full((64, 64), 7, np.uint8), "constant"),
        (np.full((64, 64), np.nan, np.float32), "NaN"),
        (np.zeros((4, 64, 64), np.uint8), "shape"),
        (np.zeros((64, 64, 2), np.uint8), "shape"),
        (np.zeros((8, 8), np.uint8) + np.eye(8, dtype=np.uint8), "too small"),
        ("not an array", "numpy array"),
    ],
)
def test_unusable_frames_raise_clear_errors(bad, message):
    with pytest.raises(ValueError, match=message):
        to_gray_unit(bad)
    with pytest.raises(ValueError, match=message):
        model_input(bad, 256)


@pytest.mark.parametrize("shape", [(1024, 1024), (700, 513), (200, 300), (256, 256)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_model_input_of_an_integer_frame_equals_scaling_then_resizing(shape, dtype):
    """The live path shrinks before it scales; the network must see the numbers of the general path."""
    frame = (np.random.default_rng(3).random(shape) * np.iinfo(dtype).max).astype(dtype)
    gray = to_gray_unit(frame)
    shrink = shape[0] > 256 or shape[1] > 256
    reference = cv2.resize(gray, (256, 256), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    fast = model_input(frame, 256)
    assert fast.shape == (256, 256) and fast.dtype == np.float32
    np.testing.assert_allclose(fast, (reference - 0.5) / 0.5, atol=1e-6)


def test_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        ShapePredictor.load(tmp_path / "missing.safetensors")


def test_refinement_is_applied_to_the_network_spline(predictor):
    from model.shape.refine import refine_tokens

    frame = _frame(32, seed=5)
    raw = ShapePredictor(predictor.model, predictor.document, refine=None).predict(frame, attention=False)
    refined = predictor.predict(frame, attention=False)
    with torch.inference_mode():
        generation = predictor.model.generate(predictor.preprocess(frame)[None])
    network = generation.tokens[0, : int(generation.lengths[0])].numpy()
    np.testing.assert_allclose(raw.tokens, network, atol=1e-6)
    expected = refine_tokens(predictor.preprocess(frame)[0].numpy(), network, predictor.refine)
    np.testing.assert_allclose(refined.tokens, expected, atol=1e-6)
    np.testing.assert_array_equal(refined.tokens[:, 0], raw.tokens[:, 0])  # same knots
