import cv2
import numpy as np
import pytest

from hardware.sim.anatomy.fixtures import simple_arch_tree, wire_along
from hardware.sim.anatomy.vessels import Vessel, VesselTree
from hardware.sim.fluoro.contrast import build_lumen_volume, path_length_map
from hardware.sim.fluoro.projection import make_view
from hardware.sim.fluoro.renderer import FluoroConfig, FluoroRenderer, FrameParams, view_geometries

cv2.setNumThreads(1)
CLEAN = FrameParams(noise=False, blur_px=0.5, vignette=0.2)


@pytest.fixture(scope="module")
def tree():
    return simple_arch_tree(seed=7)


@pytest.fixture(scope="module")
def renderer(tree):
    return FluoroRenderer(tree, views=("ap", "lat"), size_px=256, seed=7)


@pytest.fixture(scope="module")
def wire(tree):
    return wire_along(tree, "lcca", into_branch_mm=30.0)


def _far_away(wire):
    return wire + np.array([0.0, 0.0, 5000.0])


def _bilinear(image, pts):
    """Sample (H, W) at continuous CVAT-convention points (K, 2)."""
    x = pts[:, 0] - 0.5
    y = pts[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, image.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, image.shape[0] - 2)
    fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    img = image.astype(np.float64)
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def _dense(polyline, step_px=1.0):
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], step_px)
    pts = np.stack([np.interp(s, arc, polyline[:, i]) for i in range(2)], axis=1)
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return pts, normal


def test_renders_both_views_as_uint8_with_tip_first_ground_truth(renderer, wire):
    out = renderer.render(wire, contrast=True, rng=np.random.default_rng(0))
    assert set(out) == {"ap", "lat"}
    for name, view in out.items():
        assert view.image.shape == (256, 256) and view.image.dtype == np.uint8
        assert view.tip_in_view
        np.testing.assert_allclose(view.wire_px[0], renderer.project(name, wire[:1])[0])
        assert 50 < view.image.mean() < 230  # neither blank nor saturated
    only_ap = renderer.render(wire, contrast=False, rng=np.random.default_rng(0), views=("ap",))
    assert set(only_ap) == {"ap"}


@pytest.mark.parametrize("name", ["ap", "lat"])
def test_ground_truth_lies_on_the_drawn_wire(renderer, wire, name):
    with_wire = renderer.render(wire, False, np.random.default_rng(1), params=CLEAN)[name]
    without = renderer.render(_far_away(wire), False, np.random.default_rng(1), params=CLEAN)[name]
    gt = with_wire.wire_px
    pts, normal = _dense(gt)
    pts, normal = pts[3:-3], normal[3:-3]  # away from the ends
    darkening = without.image.astype(float) - with_wire.image.astype(float)  # > 0 where the wire is
    on_wire = _bilinear(darkening, pts)
    assert np.median(on_wire) > 15.0 and np.mean(on_wire > 3.0) > 0.97
    # Pixels along the ground truth are darker than the local background on either side.
    img = with_wire.image
    centre = _bilinear(img, pts)
    side = 0.5 * (_bilinear(img, pts + 4 * normal) + _bilinear(img, pts - 4 * normal))
    assert np.mean(centre < side) > 0.95
    # The darkening is centred on the ground truth (sub-pixel): weighted mean offset along the normal.
    offsets = np.linspace(-3.0, 3.0, 25)
    profile = np.stack([_bilinear(darkening, pts + o * normal) for o in offsets], axis=1)  # (K, 25)
    profile = np.clip(profile, 0, None)
    centroid = (profile * offsets).sum(axis=1) / np.maximum(profile.sum(axis=1), 1e-9)
    assert abs(np.median(centroid)) < 0.15
    assert np.percentile(np.abs(centroid), 90) < 0.5
    # A ground truth shifted by 3 px would not pass: the check can fail.
    shifted = _bilinear(darkening, pts + 3.0 * normal)
    assert np.median(shifted) < 0.3 * np.median(on_wire)


def test_noisy_frames_keep_the_wire_darker_than_its_surroundings(renderer, wire):
    rng = np.random.default_rng(5)
    for contrast in (False, True):
        for _ in range(3):
            for view in renderer.render(wire, contrast, rng).values():
                pts, normal = _dense(view.wire_px)
                centre = _bilinear(view.image, pts[3:-3]).mean()
                side = 0.5 * (_bilinear(view.image, pts[3:-3] + 4 * normal[3:-3]).mean()
                              + _bilinear(view.image, pts[3:-3] - 4 * normal[3:-3]).mean())
                assert side - centre > 8.0


def test_radiopaque_tip_is_darker_than_the_shaft(renderer, wire):
    with_wire = renderer.render(wire, False, np.random.default_rng(1), params=CLEAN)["ap"]
    without = renderer.render(_far_away(wire), False, np.random.default_rng(1), params=CLEAN)["ap"]
    darkening = without.image.astype(float) - with_wire.image.astype(float)
    pts, _ = _dense(with_wire.wire_px)
    tip_len_px = 30.0 * renderer.views["ap"].mm_to_px_at(750.0)
    tip = _bilinear(darkening, pts[3:int(tip_len_px * 0.6)])
    shaft = _bilinear(darkening, pts[int(tip_len_px * 1.5):-3])
    assert np.median(tip) > 1.3 * np.median(shaft)


def test_ground_truth_is_cut_at_the_field_of_view(renderer, tree):
    wire = wire_along(tree, "bca", into_branch_mm=20.0, length_mm=500.0)  # runs out of the bottom
    for name, view in renderer.render(wire, False, np.random.default_rng(0)).items():
        gt = view.wire_px
        assert gt.shape[1] == 2 and len(gt) >= 3
        assert (gt >= 0).all() and (gt <= 256).all()
        np.testing.assert_allclose(gt[0], renderer.project(name, wire[:1])[0])
        assert gt[-1][1] == pytest.approx(256.0)  # leaves through the bottom border
        full = renderer.project(name, wire)
        assert (full[:, 1] > 256).any()
        np.testing.assert_allclose(gt[:-1], full[: len(gt) - 1])


def test_tip_outside_the_image_gives_empty_ground_truth(renderer, tree):
    low = wire_along(tree, "lcca") - np.array([0.0, 0.0, 400.0])
    view = renderer.render(low, False, np.random.default_rng(0))["ap"]
    assert view.wire_px.shape == (0, 2) and not view.tip_in_view


def test_render_is_deterministic_for_a_fixed_rng(renderer, wire):
    a = renderer.render(wire, True, np.random.default_rng(42))
    b = renderer.render(wire, True, np.random.default_rng(42))
    c = renderer.render(wire, True, np.random.default_rng(43))
    for name in ("ap", "lat"):
        np.testing.assert_array_equal(a[name].image, b[name].image)
        np.testing.assert_array_equal(a[name].wire_px, b[name].wire_px)
        assert np.abs(a[name].image.astype(int) - c[name].image.astype(int)).mean() > 1.0


def test_same_anatomy_seed_gives_same_background_other_seed_differs(tree):
    a = FluoroRenderer(tree, views=("ap",), size_px=128, seed=3)
    b = FluoroRenderer(tree, views=("ap",), size_px=128, seed=3)
    c = FluoroRenderer(tree, views=("ap",), size_px=128, seed=4)
    np.testing.assert_array_equal(a.background["ap"], b.background["ap"])
    assert np.abs(a.background["ap"] - c.background["ap"]).mean() > 0.01


def test_contrast_darkens_the_vessels_only(renderer, wire):
    on = renderer.render(wire, True, np.random.default_rng(9), params=CLEAN)
    off = renderer.render(wire, False, np.random.default_rng(9), params=CLEAN)
    for name in ("ap", "lat"):
        lumen = renderer.lumen_mm[name]
        diff = off[name].image.astype(float) - on[name].image.astype(float)
        assert diff[lumen > 10.0].mean() > 40.0
        near = cv2.dilate((lumen > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        assert np.abs(diff[~near]).max() <= 1.0


def test_noise_is_present_and_scales_with_dose(renderer, wire):
    def roughness(dose):
        params = FrameParams(dose_photons=dose, blur_px=0.0, vignette=0.0)
        img = renderer.render(wire, False, np.random.default_rng(0), params=params)["ap"].image.astype(float)
        clean = renderer.render(wire, False, np.random.default_rng(0),
                                params=FrameParams(noise=False, blur_px=0.0, vignette=0.0))["ap"].image
        return np.std(img - clean)

    low, high = roughness(200.0), roughness(5000.0)
    assert low > 2.0 * high > 0.5


def test_lumen_path_length_of_a_straight_tube_is_its_chord():
    z = np.linspace(-80.0, 80.0, 81)
    line = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    tree = VesselTree({"aorta": Vessel("aorta", line, np.full(len(z), 10.0))})
    view = make_view("ap", (0.0, 0.0, 0.0), 256)
    length = path_length_map(build_lumen_volume(tree), view)
    assert length[128, 128] == pytest.approx(20.0, abs=0.5)  # through the axis (pixel centre 128.5 ~ 0.3 mm off)
    # 5 mm (at the isocentre) off the axis: chord 2 sqrt(100 - 25)
    col = 128 + int(round(5.0 / view.pixel_mm_at_isocentre))
    off_axis_mm = (col + 0.5 - 128.0) * view.pixel_mm_at_isocentre
    assert length[128, col] == pytest.approx(2 * np.sqrt(100 - off_axis_mm**2), abs=0.6)
    assert length[128, 10] == 0.0


def test_larger_frames_and_config_validation(tree, wire):
    big = FluoroRenderer(tree, views=("lat",), size_px=512, seed=1)
    out = big.render(wire, True, np.random.default_rng(0))["lat"]
    assert out.image.shape == (512, 512)
    small = FluoroRenderer(tree, views=("lat",), size_px=256, seed=1)
    gt_small = small.render(wire, True, np.random.default_rng(0))["lat"].wire_px
    np.testing.assert_allclose(out.wire_px[0], 2.0 * gt_small[0], atol=1e-9)
    with pytest.raises(ValueError, match="size_px"):
        FluoroRenderer(tree, size_px=2048)
    with pytest.raises(ValueError, match="unknown view"):
        FluoroRenderer(tree, views=("pa",))
    with pytest.raises(ValueError, match="tip_opaque_mm"):
        FluoroConfig(tip_opaque_mm=-1.0)


def test_bad_wire_input_raises(renderer):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="shape"):
        renderer.render(np.zeros((5, 2)), False, rng)
    with pytest.raises(ValueError, match="NaN"):
        renderer.render(np.full((5, 3), np.nan), False, rng)
    with pytest.raises(ValueError, match="no view"):
        renderer.project("pa", np.zeros((1, 3)))


def test_target_marker_projects_a_point(renderer, tree):
    ostium = tree["lcca"].centerline_mm[0]
    geometries = view_geometries(tree, ("ap", "lat"), 256)
    for name in ("ap", "lat"):
        px = renderer.target_px(name, ostium)
        assert px.shape == (2,) and (0 < px).all() and (px < 256).all()
        np.testing.assert_array_equal(geometries[name].project(ostium[None])[0], px)


def test_real_phantom_has_arch_branches_and_descending_aorta_in_view():
    from hardware.sim.anatomy.phantom import generate_phantom

    for seed in (0, 1, 2):
        tree = generate_phantom(seed)
        r = FluoroRenderer(tree, size_px=64, seed=seed)
        for name in ("ap", "lat"):
            for branch in ("bca", "lcca", "lsa"):
                first_20mm = tree[branch].centerline_mm[:10]
                px = r.project(name, first_20mm)
                assert ((px > 0) & (px < 64)).all(), (seed, name, branch)
            descending = tree["aorta"].centerline_mm
            px = r.project(name, descending)
            assert (px[:, 1] > 64).any() or px[0, 1] > 0.8 * 64  # the access side reaches the bottom
            assert r.lumen_mm[name].max() > 15.0


def test_jittered_params_vary_a_little_around_the_episode_settings():
    rng = np.random.default_rng(3)
    base = FrameParams.sample(rng)
    frames = [base.jittered(rng) for _ in range(50)]
    doses = np.array([f.dose_photons for f in frames]) / base.dose_photons
    assert 0.6 < doses.min() < 1.0 < doses.max() < 1.6
    assert all(f.blur_px == base.blur_px and f.wire_attenuation == base.wire_attenuation for f in frames)
