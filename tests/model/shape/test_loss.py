"""Spline loss: padded positions do not change it, gradients reach every part of the network."""

import numpy as np
import torch

from model.shape.bspline import curve_to_tokens, fit_polyline, pad_tokens
from model.shape.loss import LossWeights, padded_knots, sample_curves, spline_loss
from model.shape.network import SplineFormer, SplineFormerConfig

torch.set_num_threads(1)

TINY = SplineFormerConfig(
    image_size_px=32, patch_size_px=8, d_model=32, num_heads=4, encoder_layers=1, decoder_layers=1, ffn_dim=64,
    max_tokens=12, tip_channels=8, dropout=0.0,
)


def _targets():
    rng = np.random.default_rng(0)
    seqs = []
    for n_points in (5, 9):
        x = np.linspace(4, 28, n_points)
        points = np.stack([x, 16 + 6 * np.sin(x / 5 + rng.uniform())], axis=1)
        seqs.append(curve_to_tokens(fit_polyline(points, max_control_points=8, image_size_px=(32, 32)).curve, (32, 32)))
    tokens, eos, mask = pad_tokens(seqs, TINY.max_tokens)
    return torch.from_numpy(tokens), torch.from_numpy(eos), torch.from_numpy(mask)


def test_padded_positions_do_not_change_the_loss():
    torch.manual_seed(0)
    model = SplineFormer(TINY).eval()
    images = torch.randn(2, 1, 32, 32)
    tokens, eos, mask = _targets()
    outputs = model(images, tokens)
    loss, _ = spline_loss(outputs, tokens, eos, mask)
    # Garbage in the padded rows of both the targets and the predictions.
    noisy_tokens = torch.where(mask[..., None], tokens, torch.full_like(tokens, 7.0))
    noisy_eos = torch.where(mask, eos, torch.ones_like(eos))
    noisy = dict(outputs)
    noisy["next"] = torch.where(mask.roll(-1, dims=1)[..., None] & mask[..., None], outputs["next"], torch.full_like(outputs["next"], -3.0))
    noisy["eos_logits"] = torch.where(mask, outputs["eos_logits"], torch.full_like(outputs["eos_logits"], 9.0))
    loss2, _ = spline_loss(noisy, noisy_tokens, noisy_eos, mask)
    assert torch.allclose(loss, loss2, rtol=1e-5)


def test_perfect_prediction_has_zero_regression_terms():
    tokens, eos, mask = _targets()
    outputs = {
        "first": tokens[:, 0],
        "next": torch.cat([tokens[:, 1:], tokens[:, -1:]], dim=1),
        "eos_logits": torch.where(eos > 0, torch.full_like(eos, 30.0), torch.full_like(eos, -30.0)),
        "tip_heatmap": torch.full((2, 8, 8), 1 / 64),
    }
    _, parts = spline_loss(outputs, tokens, eos, mask, LossWeights(lambda_tip=0.0))
    assert parts["knot_mse"] == 0 and parts["point_mse"] == 0 and parts["curve_mse"] < 1e-12
    assert parts["eos_bce"] < 1e-6


def test_gradient_flows_to_encoder_decoder_and_tip_predictor():
    torch.manual_seed(0)
    model = SplineFormer(TINY).train()
    tokens, eos, mask = _targets()
    loss, _ = spline_loss(model(torch.randn(2, 1, 32, 32), tokens), tokens, eos, mask)
    loss.backward()
    for name in ("patch_embed.weight", "encoder.0.ffn.fc1.weight", "decoder.0.cross_attn.q_proj.weight",
                 "tip.heatmap.weight", "tip.knot.2.weight", "point_head.2.weight", "eos_head.weight"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_padded_knots_are_clamped_and_curves_match_fitted_samples():
    tokens, _, mask = _targets()
    knots = padded_knots(tokens, mask)
    assert torch.all(knots[:, 1:] >= knots[:, :-1])
    n0 = int(mask[0].sum())
    assert torch.all(knots[0, n0:] == knots[0, n0 + 3])  # clamped end and padding share the last knot
    points = sample_curves(tokens, mask, 20)
    assert points.shape == (2, 20, 2)
    assert torch.allclose(points[:, 0], tokens[:, 0, 1:], atol=1e-6)  # clamped: the curve starts at c_0
