"""benchmarks.validity_on_paths scores a prediction against the true wire: tip error and the curve's median
distance to it."""

from types import SimpleNamespace

import numpy as np

from benchmarks.validity_on_paths import score


def test_score_is_the_tip_error_and_the_curves_median_distance_to_the_true_wire():
    truth = np.stack([np.full(101, 50.0), np.linspace(0.0, 100.0, 101)], axis=1)  # a vertical wire, tip at y 0
    shifted = truth + [2.0, 0.0]  # the whole curve 2 px to the right
    tip, curve = score(SimpleNamespace(tip_px=shifted[0] + [0.0, 3.0], curve_px=shifted), truth)
    assert np.isclose(tip, np.hypot(2.0, 3.0)) and np.isclose(curve, 2.0)
    assert score(SimpleNamespace(tip_px=truth[0], curve_px=truth), truth) == (0.0, 0.0)
