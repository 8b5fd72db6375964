"""Arc lengths of polylines in 2-D frame pixels and 3-D millimetres (common/polyline.py)."""

import numpy as np
import pytest

from common.polyline import arc_lengths


def test_arc_lengths_of_a_3d_polyline_count_every_axis():
    path_mm = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [3.0, 4.0, 12.0]])
    assert arc_lengths(path_mm) == pytest.approx([0.0, 5.0, 17.0])


def test_arc_lengths_read_flat_and_cv2_shaped_2d_points_as_pairs():
    points = np.array([[0.0, 0.0], [6.0, 8.0], [6.0, 10.0]])
    expected = [0.0, 10.0, 12.0]
    assert arc_lengths(points) == pytest.approx(expected)
    assert arc_lengths(points.ravel()) == pytest.approx(expected)
    assert arc_lengths(points[:, None, :]) == pytest.approx(expected)
