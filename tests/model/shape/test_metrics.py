"""Shape metrics on hand-computable polylines."""

import numpy as np
import pytest

from model.shape.metrics import compare_curves, densify, pixel_spacing_mm, summarize


def test_identical_curves_have_zero_error():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    result = compare_curves(line, line)
    assert result.tip_error_px == 0 and result.curve_distance_px < 1e-9 and result.hausdorff_px < 1e-9


def test_parallel_offset_and_sampling_independence():
    true = np.array([[0.0, 0.0], [20.0, 0.0]])
    pred = np.stack([np.linspace(0, 20, 7), np.full(7, 2.0)], axis=1)  # 2 px above, other sampling
    result = compare_curves(pred, true)
    assert result.tip_error_px == pytest.approx(2.0)
    # Closest points are taken on 0.25 px samples: at most sqrt(2^2 + 0.125^2) - 2 = 0.004 px too far.
    assert result.curve_distance_px == pytest.approx(2.0, abs=0.005)
    assert result.hausdorff_px == pytest.approx(2.0, abs=0.005)


def test_hausdorff_is_symmetric_and_sees_a_missing_piece():
    true = np.array([[0.0, 0.0], [20.0, 0.0]])
    short = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert compare_curves(short, true).hausdorff_px == pytest.approx(10.0, abs=0.3)
    assert compare_curves(true, short).hausdorff_px == pytest.approx(10.0, abs=0.3)
    # mean: short->true is 0, true->short averages 0..10 over the far half: about 2.5, halved.
    assert compare_curves(short, true).curve_distance_px == pytest.approx(1.25, abs=0.1)


def test_tip_is_the_first_point():
    true = np.array([[0.0, 0.0], [20.0, 0.0]])
    assert compare_curves(true[::-1], true).tip_error_px == pytest.approx(20.0)


def test_densify_spacing_and_bad_input():
    dense = densify(np.array([[0.0, 0.0], [1.0, 0.0]]), spacing_px=0.25)
    assert len(dense) == 5 and np.allclose(np.diff(dense[:, 0]), 0.25)
    with pytest.raises(ValueError, match="NaN"):
        densify(np.array([[0.0, np.nan], [1.0, 0.0]]))


def test_summary_keys_and_mm():
    comps = [compare_curves(np.array([[0.0, d], [9.0, d]]), np.array([[0.0, 0.0], [9.0, 0.0]])) for d in (1.0, 2.0, 5.0)]
    mm = pixel_spacing_mm(256, 150.0)
    summary = summarize(comps, [1, 1, 3], mm)
    assert summary["frames"] == 3
    assert summary["tip_error_px"]["median"] == pytest.approx(2.0)
    assert summary["tip_error_mm"]["median"] == pytest.approx(2.0 * 150 / 256)
    assert summary["fragments"] == {"mean": pytest.approx(5 / 3), "max": 3}
    assert summary["tip_under_2mm"] == pytest.approx(2 / 3)  # 0.59 and 1.17 mm under, 2.9 mm over
    for key in ("curve_distance_px", "hausdorff_px"):
        assert "median" in summary[key]
