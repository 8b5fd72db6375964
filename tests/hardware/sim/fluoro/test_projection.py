import numpy as np
import pytest

from hardware.sim.anatomy.fixtures import simple_arch_tree
from hardware.sim.fluoro.projection import (
    ViewGeometry,
    arch_isocentre_mm,
    cut_polyline_to_image,
    make_view,
    triangulate_mm,
)


def test_isocentre_projects_to_image_centre_for_both_views():
    iso = np.array([3.0, -7.0, 12.0])
    for name in ("ap", "lat"):
        view = make_view(name, iso, 256)
        np.testing.assert_allclose(view.project(iso[None]), [[128.0, 128.0]], atol=1e-9)


def test_magnification_and_field_of_view_at_the_isocentre():
    view = make_view("ap", (0.0, 0.0, 0.0), 256)
    assert view.magnification == pytest.approx(1100.0 / 750.0)
    assert view.fov_mm_at_isocentre == pytest.approx(150.0)
    # A point 75 mm to the patient's left of the isocentre (in the isocentre plane) lands on the right border.
    np.testing.assert_allclose(view.project(np.array([[75.0, 0.0, 0.0]])), [[256.0, 128.0]], atol=1e-9)
    # Head is up (smaller row), patient left is right (larger column).
    up = view.project(np.array([[0.0, 0.0, 10.0]]))[0]
    assert up[1] < 128.0 and up[0] == pytest.approx(128.0)


def test_cone_beam_magnifies_points_nearer_the_source():
    view = make_view("ap", (0.0, 0.0, 0.0), 256)
    # AP beam goes posterior -> anterior (-y): the source is posterior (+y), so posterior points are magnified.
    near = view.project(np.array([[20.0, 100.0, 0.0]]))[0, 0] - 128.0
    far = view.project(np.array([[20.0, -100.0, 0.0]]))[0, 0] - 128.0
    assert near == pytest.approx(20.0 * 1100.0 / 650.0 / view.detector_pixel_mm)
    assert far == pytest.approx(20.0 * 1100.0 / 850.0 / view.detector_pixel_mm)


def test_lateral_view_sees_anterior_posterior_axis():
    view = make_view("lat", (0.0, 0.0, 0.0), 512)
    a = view.project(np.array([[0.0, -30.0, 0.0], [0.0, 30.0, 0.0], [40.0, 0.0, 0.0]]))
    assert a[0, 0] > 256.0 > a[1, 0]  # anterior on the image right
    assert a[2, 0] == pytest.approx(256.0)  # a shift along the beam does not move the centre ray


def test_projection_matches_ray_directions():
    view = make_view("lat", (5.0, 2.0, -3.0), 300)
    rng = np.random.default_rng(0)
    px = rng.uniform(0, 300, size=(20, 2))
    depth = rng.uniform(600, 900, size=20)
    points = view.source_mm + depth[:, None] * view.pixel_rays(px)
    np.testing.assert_allclose(view.project(points), px, atol=1e-9)
    np.testing.assert_allclose(view.depth_mm(points), depth, atol=1e-9)


def test_points_behind_the_source_are_nan_and_bad_shapes_raise():
    view = make_view("ap", (0.0, 0.0, 0.0))
    behind = view.project(np.array([[0.0, 800.0, 0.0]]))
    assert np.isnan(behind).all()
    with pytest.raises(ValueError, match="shape"):
        view.project(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="unknown view"):
        make_view("oblique", (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="orthonormal"):
        ViewGeometry("x", (0, 0, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0))


def test_arch_isocentre_is_below_the_arch_top_between_the_limbs():
    tree = simple_arch_tree()
    iso = arch_isocentre_mm(tree)
    aorta = tree["aorta"].centerline_mm
    assert iso[2] == pytest.approx(aorta[:, 2].max() - 20.0)
    assert aorta[:, 0].min() < iso[0] < aorta[:, 0].max()


def test_cut_keeps_tip_first_and_interpolates_the_exit_point():
    pts = np.array([[50.0, 50.0], [50.0, 90.0], [50.0, 130.0], [50.0, 90.0]])
    cut = cut_polyline_to_image(pts, (100, 100))
    np.testing.assert_allclose(cut, [[50.0, 50.0], [50.0, 90.0], [50.0, 100.0]])
    # Diagonal exit through the right border.
    cut = cut_polyline_to_image(np.array([[90.0, 10.0], [110.0, 30.0]]), (100, 100))
    np.testing.assert_allclose(cut[-1], [100.0, 20.0])
    # All inside: unchanged; tip outside: empty.
    assert len(cut_polyline_to_image(pts[:2], (100, 100))) == 2
    assert cut_polyline_to_image(np.array([[-5.0, 10.0], [10.0, 10.0]]), (100, 100)).shape == (0, 2)
    assert cut_polyline_to_image(np.zeros((0, 2)), (100, 100)).shape == (0, 2)


def test_a_point_seen_in_both_views_is_triangulated_back():
    tree = simple_arch_tree()
    iso = arch_isocentre_mm(tree)
    ap, lat = make_view("ap", iso), make_view("lat", iso)
    points = np.array([iso, iso + [12.0, -30.0, 25.0], tree["aorta"].centerline_mm[40]])  # (3, 3)
    for point in points:
        found = triangulate_mm(ap, ap.project(point[None])[0], lat, lat.project(point[None])[0])
        np.testing.assert_allclose(found, point, atol=1e-6)
    with pytest.raises(ValueError, match="same ray"):
        triangulate_mm(ap, (128.0, 128.0), ap, (128.0, 128.0))
