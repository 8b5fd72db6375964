"""Spline refinement onto the wire ridge (model/shape/refine.py) on drawn frames with a known wire."""

import cv2
import numpy as np
import pytest

from model.shape.bspline import curve_to_tokens, fit_polyline, tokens_to_curve
from model.shape.metrics import compare_curves
from model.shape.refine import RefineConfig, end_on_border, refine_curve, refine_tokens


def _wire_frame(rng, size=256):
    """Noisy gray frame with a 1-px dark arc leaving through the bottom border; returns (image, wire polyline)."""
    t = np.linspace(0.0, 1.0, 60)
    wire = np.stack([90 + 70 * t + 25 * np.sin(3 * t), 60 + 196 * t], axis=1)  # ends at y = 256
    image = np.full((size, size), 170.0) + rng.normal(0, 6, (size, size))
    mask = np.zeros((size, size), np.uint8)
    cv2.polylines(mask, [np.round((wire - 0.5) * 16).astype(np.int32)], False, 255, 1, cv2.LINE_AA, shift=4)
    image -= 70.0 * mask / 255.0
    return np.clip(image, 0, 255).astype(np.uint8), wire


def test_a_curve_beside_the_wire_is_pulled_onto_it():
    image, wire = _wire_frame(np.random.default_rng(0))
    shifted = wire[:-8] + np.array([3.0, 0.0])  # 3 px to the side and stopping ~25 px short of the border
    curve = fit_polyline(shifted, control_spacing_px=24.0).curve
    before = compare_curves(curve.sample(200), wire)
    refined = refine_curve(image, curve)
    after = compare_curves(refined.sample(200), wire)
    assert before.curve_distance_px > 2.5
    assert after.curve_distance_px < 0.6
    assert refined.control_points.shape == curve.control_points.shape
    np.testing.assert_array_equal(refined.knots, curve.knots)
    assert refined.control_points[-1, 1] == pytest.approx(256.0)  # ends on the border


def test_without_a_wire_the_curve_barely_moves():
    flat = np.full((256, 256), 128, np.uint8)
    _, wire = _wire_frame(np.random.default_rng(1))
    curve = fit_polyline(wire, control_spacing_px=24.0).curve
    refined = refine_curve(flat, curve, RefineConfig(end_on_border=False))
    assert np.abs(refined.control_points - curve.control_points).max() < 1e-6


def test_end_on_border_extends_and_trims():
    inside = np.array([[100.0, 100.0], [120.0, 150.0], [130.0, 200.0]])
    np.testing.assert_allclose(end_on_border(inside, (256, 256))[-1], [141.2, 256.0])
    beyond = np.array([[100.0, 100.0], [120.0, 240.0], [130.0, 300.0]])
    np.testing.assert_allclose(end_on_border(beyond, (256, 256))[-1], [122.6666667, 256.0])


def test_tokens_round_trip_keeps_the_knots():
    image, wire = _wire_frame(np.random.default_rng(2))
    tokens = curve_to_tokens(fit_polyline(wire, control_spacing_px=24.0).curve, (256, 256))
    refined = refine_tokens(image, tokens)
    assert refined.shape == tokens.shape and refined.dtype == np.float32
    np.testing.assert_array_equal(refined[:, 0], tokens[:, 0])
    assert compare_curves(tokens_to_curve(refined, (256, 256)).sample(200), wire).curve_distance_px < 0.5


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="search_px"):
        RefineConfig(search_px=())
    with pytest.raises(ValueError, match="narrow_sigma_px"):
        RefineConfig(narrow_sigma_px=3.0, wide_sigma_px=2.0)
