"""The CPU fast path (model/shape/fast_path.py) gives the float model's answers within a tolerance: on fixed
simulator frames the tip within 0.5 px and the curve within 1 px, the same verdicts; folded convolutions exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint
from model.defaults import SHAPE_CHECKPOINT
from model.shape.fast_path import fast_model, fold_batch_norms
from model.shape.network import SplineFormer, real_config
from model.shape.predictor import ShapePredictor

torch.set_num_threads(1)

TIP_TOLERANCE_PX = 0.5
CURVE_TOLERANCE_PX = 1.0


@pytest.fixture(scope="module")
def simulator_pairs() -> list[list[np.ndarray]]:
    """Both planes of 9 simulator frames: 3 anatomies, every 5th of 15 pushes (short to long wires)."""
    from hardware.sim.env import NavigationEnv

    env = NavigationEnv()
    pairs = []
    for seed in (800100, 800101, 800102):
        env.reset(seed=seed)
        for step in range(15):
            observation, done, _ = env.step(np.array([3.0, 0.0]))
            if step % 5 == 4:
                pairs.append([observation.images["ap"], observation.images["lat"]])
            if done:
                break
    return pairs


@pytest.fixture(scope="module")
def predictors() -> tuple[ShapePredictor, ShapePredictor]:
    return ShapePredictor.load(), ShapePredictor.load(fast=True)


def _curve_distance_px(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between the two curves' points at equal parameters ((M, 2) each)."""
    return float(np.linalg.norm(a - b, axis=1).max())


@pytest.mark.parametrize("bf16_tip", [False, True], ids=["float32 tip CNN", "bfloat16 tip CNN"])
def test_fast_path_keeps_the_networks_tip_within_half_a_pixel_and_curve_within_one_pixel_on_every_frame(
        simulator_pairs, bf16_tip):
    """With the tip CNN in float32 and in bfloat16 (the choice on CPUs that run it natively; emulated if not)."""
    model, document = load_checkpoint(SHAPE_CHECKPOINT)
    reference = ShapePredictor(model, document, refine=None, image_check=False)
    fast = ShapePredictor(fast_model(model, bf16_tip=bf16_tip), document, refine=None, image_check=False)
    assert fast.model.tip.dtype == (torch.bfloat16 if bf16_tip else torch.float32)
    for pair in simulator_pairs:
        for want, got in zip(reference.predict_batch(pair, attention=False), fast.predict_batch(pair, attention=False),
                             strict=True):
            assert len(got.tokens) == len(want.tokens)
            assert np.linalg.norm(got.tip_px - want.tip_px) <= TIP_TOLERANCE_PX
            assert _curve_distance_px(got.curve_px, want.curve_px) <= CURVE_TOLERANCE_PX


def test_fast_path_keeps_refined_valid_predictions_within_tolerance_and_every_verdict(simulator_pairs, predictors):
    reference, fast = predictors
    compared = 0
    for pair in simulator_pairs:
        for want, got in zip(reference.predict_batch(pair, attention=False), fast.predict_batch(pair, attention=False),
                             strict=True):
            assert got.valid == want.valid, (want.reason, got.reason)
            if want.valid:  # an untrusted curve (no wire under it) follows noise peaks in the refinement
                assert np.linalg.norm(got.tip_px - want.tip_px) <= TIP_TOLERANCE_PX
                assert _curve_distance_px(got.curve_px, want.curve_px) <= CURVE_TOLERANCE_PX
                compared += 1
    assert compared >= len(simulator_pairs)  # at least half the predictions were valid and compared


def test_fast_path_gives_the_same_attention_maps_within_a_small_tolerance(simulator_pairs, predictors):
    reference, fast = predictors
    want, got = reference.predict(simulator_pairs[-1][0]), fast.predict(simulator_pairs[-1][0])
    assert got.cross_attention.shape == want.cross_attention.shape
    assert np.abs(got.encoder_attention - want.encoder_attention).max() < 0.1
    heatmap_tolerance = 0.05 if fast.model.fast_path["bf16_tip_cnn"] else 1e-4  # bfloat16 or float32 convs
    assert np.abs(got.cross_attention[0] - want.cross_attention[0]).max() < heatmap_tolerance  # the tip heatmap


def test_folding_batch_norms_into_convolutions_keeps_the_tip_cnn_outputs():
    torch.manual_seed(0)
    model = SplineFormer().eval()
    with torch.no_grad():
        for module in model.tip.modules():  # non-trivial running statistics
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
    image = torch.rand(2, 1, 256, 256) * 2 - 1
    with torch.inference_mode():
        want = model.tip.predict(image)
        folded = fold_batch_norms(model.tip)
        got = folded.predict(image)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert torch.allclose(got[0], want[0], atol=1e-5)
    assert torch.allclose(got[1], want[1], atol=1e-6)


def test_fast_path_works_for_the_larger_real_preset_with_conv_stem_and_wire_head():
    torch.manual_seed(0)
    model = SplineFormer(real_config()).eval()
    image = torch.rand(2, 1, 512, 512) * 2 - 1
    fast = fast_model(model, bf16_tip=False)
    with torch.inference_mode():
        want, got = model.generate(image), fast.generate(image)
    assert fast.fast_path == {"folded_channels_last": True, "int8_encoder": True, "numpy_decoder": True,
                              "bf16_tip_cnn": False}
    assert torch.allclose(got.wire_logits, want.wire_logits, atol=1e-4)  # float convs
    assert torch.allclose(got.tokens[:, 0], want.tokens[:, 0], atol=1e-5)  # the tip CNN's first token
    assert (got.presence_logit - want.presence_logit).abs().max() < 0.2  # the int8 encoder's pooled output
