import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from model.shape.bspline import (
    DEGREE,
    SplineFitError,
    basis_functions_numpy,
    curve_to_tokens,
    evaluate_numpy,
    evaluate_torch,
    fit_polyline,
    pad_tokens,
    rasterize_curve,
    sample_parameters_torch,
    tokens_to_curve,
)


@st.composite
def random_splines(draw):
    """A valid clamped cubic knot vector (interior knots may repeat up to the degree) and control points."""
    n = draw(st.integers(min_value=4, max_value=14))
    seed = draw(st.integers(min_value=0, max_value=2**31 - 1))
    rng = np.random.default_rng(seed)
    end = float(rng.uniform(0.5, 500.0))
    interior = np.sort(rng.uniform(0.0, end, n - 4))
    if n - 4 >= 2 and draw(st.booleans()):
        interior[1] = interior[0]  # a double knot
    knots = np.concatenate([[0.0] * 4, interior, [end] * 4])
    control = rng.normal(scale=100.0, size=(n, 2))
    return knots, control


@settings(max_examples=60, deadline=None)
@given(random_splines())
def test_numpy_and_torch_match_scipy(spline):
    knots, control = spline
    u = np.concatenate([np.linspace(knots[DEGREE], knots[-DEGREE - 1], 37), [knots[-1]]])
    expected = BSpline(knots, control, DEGREE)(u)
    np.testing.assert_allclose(evaluate_numpy(knots, control, u), expected, atol=1e-6)
    got = evaluate_torch(torch.tensor(knots)[None], torch.tensor(control)[None], torch.tensor(u)[None])[0]
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(random_splines())
def test_basis_sums_to_one_and_clamped_ends_hit_end_points(spline):
    knots, control = spline
    u = np.linspace(knots[DEGREE], knots[-DEGREE - 1], 50)
    np.testing.assert_allclose(basis_functions_numpy(knots, u).sum(axis=1), 1.0, atol=1e-12)
    ends = evaluate_numpy(knots, control, np.array([knots[0], knots[-1]]))
    np.testing.assert_allclose(ends[0], control[0], atol=1e-9)
    np.testing.assert_allclose(ends[1], control[-1], atol=1e-9)


def test_torch_batch_of_different_knots_matches_rows():
    rng = np.random.default_rng(3)
    rows = []
    for _ in range(3):
        interior = np.sort(rng.uniform(0, 1, 3))
        rows.append((np.concatenate([[0.0] * 4, interior, [1.0] * 4]), rng.normal(size=(7, 2))))
    knots = torch.tensor(np.stack([r[0] for r in rows]))
    control = torch.tensor(np.stack([r[1] for r in rows]))
    u = torch.linspace(0, 1, 11, dtype=torch.float64).expand(3, -1)
    batched = evaluate_torch(knots, control, u)
    for i, (k, c) in enumerate(rows):
        np.testing.assert_allclose(batched[i].numpy(), BSpline(k, c, 3)(u[i].numpy()), atol=1e-9)


def test_gradcheck_double_precision():
    knots = torch.tensor([[0, 0, 0, 0, 0.3, 0.6, 1, 1, 1, 1]], dtype=torch.float64)
    control = torch.randn(1, 6, 2, dtype=torch.float64, requires_grad=True)
    u = torch.tensor([[0.05, 0.2, 0.45, 0.7, 0.95]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda c: evaluate_torch(knots, c, u), (control,))
    interior = torch.tensor([0.3, 0.6], dtype=torch.float64, requires_grad=True)

    def by_knots(inner):
        k = torch.cat([torch.zeros(4, dtype=torch.float64), inner, torch.ones(4, dtype=torch.float64)])[None]
        return evaluate_torch(k, control.detach(), u)

    assert torch.autograd.gradcheck(by_knots, (interior,))


def test_sample_parameters_respect_padding():
    knots = torch.tensor([[0, 0, 0, 0, 0.5, 1, 1, 1, 1, 0, 0], [0, 0, 0, 0, 0.2, 0.4, 0.8, 2, 2, 2, 2]], dtype=torch.float64)
    u = sample_parameters_torch(knots, torch.tensor([5, 7]), num=5)
    np.testing.assert_allclose(u[0].numpy(), np.linspace(0, 1, 5))
    np.testing.assert_allclose(u[1].numpy(), np.linspace(0, 2, 5))


def _arc(num=30, radius=80.0):
    angles = np.linspace(0.2, 2.0, num)
    return np.stack([128 + radius * np.cos(angles), 128 + radius * np.sin(angles)], axis=1)


def test_fit_reports_error_and_respects_bound():
    points = _arc()
    fit = fit_polyline(points, max_control_points=8, image_size_px=(256, 256), frame="arc")
    assert 4 <= fit.control_points <= 8
    assert fit.fit_error_px < 0.5
    np.testing.assert_allclose(fit.curve.evaluate(np.array([fit.curve.t_start]))[0], points[0], atol=1.0)
    assert fit.curve.length_px == pytest.approx(80.0 * 1.8, rel=0.02)


def test_fit_more_control_points_never_worse():
    wiggly = np.stack([np.linspace(10, 240, 40), 128 + 30 * np.sin(np.linspace(0, 12, 40))], axis=1)
    coarse = fit_polyline(wiggly, max_control_points=5)
    fine = fit_polyline(wiggly, max_control_points=23)
    assert fine.fit_error_px < coarse.fit_error_px


@pytest.mark.parametrize(
    "points, message",
    [
        (np.array([[5.0, 5.0]]), "fewer than 2 distinct points"),
        (np.array([[5.0, 5.0], [5.5, 5.2], [5.1, 5.0]]), "fewer than 2 distinct points"),
        (np.array([[5.0, np.nan], [20.0, 20.0]]), "NaN"),
        (np.array([[5.0, 5.0], [300.0, 20.0]]), "outside the 256x256 image"),
        (np.zeros((3, 3)), "must be (K, 2)"),
    ],
)
def test_bad_input_names_the_frame(points, message):
    with pytest.raises(SplineFitError) as info:
        fit_polyline(points, image_size_px=(256, 256), frame="video-3/frame_017.png")
    assert "video-3/frame_017.png" in str(info.value)
    assert message in str(info.value)


def test_two_points_give_a_straight_curve():
    fit = fit_polyline(np.array([[10.0, 10.0], [100.0, 10.0]]), image_size_px=(256, 256))
    samples = fit.curve.sample(20)
    np.testing.assert_allclose(samples[:, 1], 10.0, atol=1e-6)
    assert fit.fit_error_px < 1e-6


def test_tokens_round_trip_and_normalisation():
    fit = fit_polyline(_arc(), image_size_px=(256, 256))
    tokens = curve_to_tokens(fit.curve, (256, 256))
    assert tokens.shape == (fit.control_points, 3)
    assert tokens.min() >= 0.0 and tokens.max() <= 1.0
    np.testing.assert_allclose(tokens[-4:, 0], 1.0)
    restored = tokens_to_curve(tokens, (256, 256))
    np.testing.assert_allclose(restored.sample(50), fit.curve.sample(50), atol=1e-3)


def test_pad_tokens_masks_and_eos():
    tokens, eos, mask = pad_tokens([np.ones((5, 3)), np.ones((7, 3))], max_len=10)
    assert tokens.shape == (2, 10, 3)
    assert mask.sum(axis=1).tolist() == [5, 7]
    assert eos[0].argmax() == 4 and eos[1].argmax() == 6 and eos.sum() == 2
    assert np.all(tokens[0, 5:] == 0)
    with pytest.raises(ValueError, match="more than max_len"):
        pad_tokens([np.ones((11, 3))], max_len=10)


def test_rasterize_curve_thickness():
    line = np.array([[10.0, 50.5], [90.0, 50.5]])  # CVAT convention: row 50 is centred on y = 50.5
    thin = rasterize_curve(line, (100, 100), thickness_px=1)
    thick = rasterize_curve(line, (100, 100), thickness_px=5)
    assert thin[50, 50] == 255 and thin[49, 50] == 0 and thin[51, 50] == 0 and thin[45, 50] == 0
    assert thick[48, 50] == 255 and thick.sum() > 3 * thin.sum()


def test_control_spacing_sets_the_count_from_the_arc_length():
    points = _arc(num=30, radius=80.0)  # 144 px of arc
    by_tolerance = fit_polyline(points, image_size_px=(256, 256))
    spaced = fit_polyline(points, image_size_px=(256, 256), control_spacing_px=24.0)
    assert spaced.control_points == int(np.ceil(spaced.curve.length_px / 24.0)) + 1 == 7
    assert spaced.control_points > by_tolerance.control_points
    assert spaced.fit_error_px <= by_tolerance.fit_error_px
    capped = fit_polyline(points, image_size_px=(256, 256), control_spacing_px=2.0, max_control_points=12)
    assert capped.control_points == 12
    with pytest.raises(ValueError, match="control_spacing_px"):
        fit_polyline(points, control_spacing_px=0.0)


def test_control_spacing_on_a_two_point_polyline():
    fit = fit_polyline(np.array([[10.0, 10.0], [200.0, 10.0]]), image_size_px=(256, 256), control_spacing_px=24.0)
    assert fit.control_points == 9  # 190 px / 24 -> 8 spans -> 9 points, after densifying the segment
    np.testing.assert_allclose(fit.curve.sample(15)[:, 1], 10.0, atol=1e-6)
