import json

import cv2
import numpy as np
import pytest

from common.formats.cvat import read_cvat
from hardware.sim.anatomy.fixtures import simple_arch_tree, wire_along
from hardware.sim.fluoro.realism_config import RealismConfig
from hardware.sim.fluoro.realistic import RealisticRenderer

cv2.setNumThreads(1)

# Small frames keep the tests quick; the knobs behave the same at 1024.
QUIET = dict(render_size_px=256, phantom_tubes=(0, 0), tank_edges=(0, 0), screws=(0, 0), ruler_probability=0.0,
             catheters=(0, 0), leads=(0, 0), electrodes=(0, 0), sternal_wires=(0, 0), beads_probability=0.0,
             markers=(0, 0), no_wire_probability=0.0, jpeg_probability=0.0, bit_depths=(8,),
             wire_gap_probability=0.0, overlay_probability=0.0, noise_reduction_probability=0.0)
STILL_POSE = dict(angulation_deg=0.0, roll_deg=(0.0, 0.0), mirror_probability=0.0, zoom=(1.0, 1.0), pan_mm=0.0)


@pytest.fixture(scope="module")
def tree():
    return simple_arch_tree(seed=3)


@pytest.fixture(scope="module")
def wire(tree):
    return wire_along(tree, "bca", into_branch_mm=30.0)


def _renderer(tree, seed=0, size_px=256, **fields):
    return RealisticRenderer(tree, views=("ap",), size_px=size_px, seed=seed, config=RealismConfig(**fields))


def test_config_loads_a_json_subset_and_names_unknown_fields(tmp_path):
    good = tmp_path / "real.json"
    good.write_text(json.dumps({"wire_width_px": [2, 3], "circle_probability": 1.0}))
    config = RealismConfig.load(good)
    assert config.wire_width_px == (2, 3) and config.circle_probability == 1.0
    assert config.zoom == RealismConfig().zoom
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"wire_widht_px": [2, 3]}))
    with pytest.raises(ValueError, match=r"bad\.json.*wire_widht_px"):
        RealismConfig.load(bad)
    with pytest.raises(ValueError, match="zoom range is reversed"):
        RealismConfig(zoom=(2.0, 1.0))
    with pytest.raises(ValueError, match="no such file"):
        RealismConfig.load(tmp_path / "missing.json")


def _darkness_along(view):
    """How much darker the frame is on its true wire than 8 px to either side, at each segment's middle."""
    gt = view.wire_px
    seg = np.diff(gt, axis=0)
    normal = np.stack([-seg[:, 1], seg[:, 0]], 1) / np.linalg.norm(seg, axis=1, keepdims=True)
    mid = 0.5 * (gt[1:] + gt[:-1])
    inside = (mid > 12).all(1) & (mid < 244).all(1)

    def sample(points):
        ij = np.clip(np.floor(points).astype(int), 0, 255)
        return view.image[ij[:, 1], ij[:, 0]].astype(float)

    return 0.5 * (sample(mid[inside] + 8 * normal[inside]) + sample(mid[inside] - 8 * normal[inside])) - sample(mid[inside])


def test_wire_is_drawn_along_its_ground_truth(tree, wire):
    r = _renderer(tree, **QUIET, wire_width_px=(3.0, 3.0), wire_attenuation=(0.6, 0.6), dose_photons=(1e5, 1e5),
                  circle_probability=0.0)
    view = r.render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    assert len(view.wire_px) > 5 and view.tip_in_view and view.wire_visible
    assert np.median(_darkness_along(view)) > 10  # the wire is darker than the frame beside it, all along


def test_roll_rotates_the_projection_about_the_frame_centre(tree, wire):
    still = _renderer(tree, **QUIET, **STILL_POSE)
    rolled = _renderer(tree, **QUIET, **{**STILL_POSE, "roll_deg": (90.0, 90.0)})
    a = still.project("ap", wire) - 128.0
    b = rolled.project("ap", wire) - 128.0
    # Rotating the detector's u, v axes by +90 degrees maps image (x, y) to (y, -x).
    np.testing.assert_allclose(b, np.stack([a[:, 1], -a[:, 0]], 1), atol=1e-6)


def test_random_poses_bring_the_wire_in_from_every_border(tree, wire):
    borders = set()
    for seed in range(24):
        r = _renderer(tree, seed=seed, **{**QUIET, "circle_probability": 0.0})
        gt = r.render(wire, contrast=False, rng=np.random.default_rng(seed))["ap"].wire_px
        if len(gt) < 2:
            continue
        x, y = gt[-1]
        side = int(np.argmin([x, 256 - x, y, 256 - y]))
        if min(x, 256 - x, y, 256 - y) < 1e-6:
            borders.add(side)
    assert borders == {0, 1, 2, 3}


def test_round_detector_field_is_black_outside_and_cuts_the_ground_truth(tree, wire):
    r = _renderer(tree, **QUIET, circle_probability=1.0, circle_radius=(0.4, 0.4))
    view = r.render(wire, contrast=False, rng=np.random.default_rng(1))["ap"]
    assert view.image[:8, :8].max() == 0 and view.image[-8:, -8:].max() == 0
    cx, cy, radius = r.scenes["ap"].circle
    if len(view.wire_px):
        d = np.hypot(view.wire_px[:, 0] - cx, view.wire_px[:, 1] - cy)
        assert d.max() <= radius + 1e-6


def test_no_wire_frames_have_no_ground_truth_and_say_so(tree, wire):
    r = _renderer(tree, **{**QUIET, "no_wire_probability": 1.0})
    view = r.render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    assert view.wire_visible is False and len(view.wire_px) == 0 and not view.tip_in_view


@pytest.mark.parametrize("bits, dtype, step", [(8, np.uint8, 1), (12, np.uint16, 16), (16, np.uint16, 1)])
def test_bit_depth_sets_dtype_and_quantisation(tree, wire, bits, dtype, step):
    r = _renderer(tree, size_px=256, **{**QUIET, "bit_depths": (bits,)})
    image = r.render(wire, contrast=False, rng=np.random.default_rng(0))["ap"].image
    assert image.dtype == dtype
    assert np.all(image.astype(np.int64) % step == 0)
    assert image.max() > (200 if bits == 8 else 40000)  # the full range is used


def test_frames_are_area_reduced_from_the_render_size_with_scaled_ground_truth(tree, wire):
    big = _renderer(tree, size_px=256, **{**QUIET, "dose_photons": (1e6, 1e6), "electronic_sigma": (0, 0)})
    small = _renderer(tree, size_px=128, **{**QUIET, "dose_photons": (1e6, 1e6), "electronic_sigma": (0, 0)})
    a = big.render(wire, contrast=False, rng=np.random.default_rng(5))["ap"]
    b = small.render(wire, contrast=False, rng=np.random.default_rng(5))["ap"]
    np.testing.assert_allclose(b.wire_px, a.wire_px * 0.5)
    reduced = cv2.resize(a.image, (128, 128), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(reduced - b.image).mean() < 3.0  # same scene, same chain, only the noise differs


def test_same_seed_gives_identical_frames(tree, wire):
    a = _renderer(tree, seed=9, render_size_px=256).render(wire, True, np.random.default_rng(2))["ap"]
    b = _renderer(tree, seed=9, render_size_px=256).render(wire, True, np.random.default_rng(2))["ap"]
    assert np.array_equal(a.image, b.image) and np.array_equal(a.wire_px, b.wire_px)


def test_simulate_with_realism_writes_no_wire_frames_as_images_without_polyline(tmp_path):
    from hardware.sim.dataset import SimulateConfig, simulate

    settings = tmp_path / "realism.json"
    settings.write_text(json.dumps({"render_size_px": 256, "no_wire_probability": 0.5, "bit_depths": [16]}))
    out = tmp_path / "data"
    summary = simulate(SimulateConfig(out_dir=str(out), episodes=1, size_px=128, seed=4, every=4, max_steps=24,
                                      policy="push", realism=str(settings)), progress=False)
    annotations = read_cvat(out / "annotations.xml", include_empty=True)
    empty = [a for a in annotations if not len(a.points_px)]
    assert empty and summary["frames_without_wire"] == len(empty)
    assert summary["realism"]["no_wire_probability"] == 0.5
    image = cv2.imread(str(out / empty[0].name), cv2.IMREAD_UNCHANGED)
    assert image.dtype == np.uint16 and image.shape == (128, 128)


def test_simulate_rejects_a_bad_realism_file_before_running(tmp_path):
    from hardware.sim.dataset import SimulateConfig

    bad = tmp_path / "r.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"r\.json: not valid JSON"):
        SimulateConfig(out_dir=str(tmp_path / "d"), episodes=1, realism=str(bad))


def test_dashed_keeps_the_dash_share_of_the_line_in_pieces_of_the_dash_length():
    from hardware.sim.fluoro.layers2d import dashed

    line = np.stack([np.linspace(0, 300, 31), np.full(31, 50.0)], axis=1)
    pieces = dashed(line, 20.0, 10.0, 5.0)
    lengths = [np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in pieces]
    assert sum(lengths) == pytest.approx(300 * 20 / 30, abs=20)
    assert max(lengths) == pytest.approx(20.0, abs=1e-6)
    starts = sorted(p[0, 0] for p in pieces)
    assert np.allclose(np.diff(starts)[1:], 30.0)  # one period apart


def test_a_dashed_wire_shows_gaps_but_keeps_its_whole_ground_truth(tree, wire):
    fields = dict(**QUIET, wire_width_px=(3.0, 3.0), wire_attenuation=(0.6, 0.6), dose_photons=(1e5, 1e5),
                  circle_probability=0.0, tip_ratio=(1.0, 1.0))
    solid = _renderer(tree, **fields).render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    gaps = _renderer(tree, **{**fields, "wire_gap_probability": 1.0, "wire_dash_px": (40.0, 40.0),
                              "wire_gap_px": (40.0, 40.0)}).render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    assert np.allclose(solid.wire_px, gaps.wire_px)
    assert np.mean(_darkness_along(solid) > 10) > 0.95
    assert 0.25 < np.mean(_darkness_along(gaps) > 10) < 0.75  # half shown, half hidden


def test_burned_in_overlay_draws_bright_lines_and_dark_specks(tree, wire):
    from hardware.sim.fluoro.realistic_scene import burned_in_overlay

    config = RealismConfig(overlay_lines=(2, 2))
    bright, specks = burned_in_overlay(256, np.random.default_rng(4), config)
    assert bright.shape == specks.shape == (256, 256)
    assert bright.max() >= 0.75 and 0.01 < np.mean(bright > 0.5) < 0.3  # lines (and text), not a flood
    assert specks.max() == 1.0 and 0.2 < specks.min() < 1.0
    r = _renderer(tree, **{**QUIET, "overlay_probability": 1.0, "circle_probability": 0.0})
    view = r.render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    assert np.percentile(view.image, 99.5) >= 0.7 * 255


def test_noise_reduction_lowers_the_noise_of_a_flat_frame(tree, wire):
    fields = {**QUIET, "circle_probability": 0.0, "vignette": (0.0, 0.0), "dose_photons": (2000.0, 2000.0),
              "no_wire_probability": 1.0, "phantom_probability": 1.0, "blur_px": (0.4, 0.4), "tank_edges": (3, 3),
              "window_low_pct": (0.0, 0.0), "window_high_pct": (100.0, 100.0)}  # the edges set the window

    def noise(**extra):  # the same scene twice with other noise: their difference is the noise alone
        renderer = _renderer(tree, **{**fields, **extra})
        a, b = (renderer.render(wire, contrast=False, rng=np.random.default_rng(seed))["ap"].image.astype(float)
                for seed in (0, 1))
        return float(np.std(a - b))

    # sigma 6 px of a 1024 frame is 1.5 px of these 256 px frames
    assert noise(noise_reduction_probability=1.0, noise_reduction_px=(6.0, 6.0)) < 0.6 * noise()


def test_a_dashed_wires_opaque_tip_has_the_shafts_gaps(tree, wire):
    fields = {**QUIET, "wire_width_px": (3.0, 3.0), "wire_attenuation": (0.3, 0.3), "dose_photons": (1e5, 1e5),
              "circle_probability": 0.0, "wire_gap_probability": 1.0, "wire_dash_px": (30.0, 30.0),
              "wire_gap_px": (30.0, 30.0)}
    for seed in (1, 2, 3):  # each a random phase of the dashes
        rng = np.random.default_rng
        plain = _renderer(tree, **fields, tip_ratio=(1.0, 1.0)).render(wire, contrast=False, rng=rng(seed))["ap"]
        opaque = _renderer(tree, **fields, tip_ratio=(2.0, 2.0)).render(wire, contrast=False, rng=rng(seed))["ap"]
        hidden = _darkness_along(plain) < 5  # the gaps of the shaft
        assert hidden.any()
        # The opaque tip leaves them hidden (a wire drawn there is 70-100 darker; an edge's blur reaches ~12).
        assert _darkness_along(opaque)[hidden].max() < 40


def test_inpainted_strips_refill_only_their_pixels_and_keep_the_whole_ground_truth(tree, wire):
    fields = {**QUIET, "wire_width_px": (3.0, 3.0), "wire_attenuation": (0.6, 0.6), "dose_photons": (300.0, 300.0),
              "circle_probability": 0.0, "inpainted_strips": (4, 4), "inpainted_strip_px": (40.0, 40.0)}
    plain = _renderer(tree, **fields).render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    renderer = _renderer(tree, **{**fields, "inpainted_probability": 1.0})
    strips = renderer.render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    assert np.allclose(plain.wire_px, strips.wire_px)
    mask = renderer.scenes["ap"].inpainted > 0
    assert 0.02 < mask.mean() < 0.4
    a, b = plain.image.astype(float), strips.image.astype(float)
    assert np.array_equal(a[~mask], b[~mask])  # the same frame outside the strips
    deep = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    texture = np.abs(cv2.Laplacian(b, cv2.CV_64F))  # the quantum noise is gone where the strips were refilled
    assert texture[deep].mean() < 0.5 * texture[~mask].mean()
    assert np.abs(a - b)[deep].mean() > 2


def test_edge_enhancement_darkens_the_dark_side_of_an_edge_and_leaves_flat_areas(tree, wire):
    fields = {**QUIET, "circle_probability": 0.0, "vignette": (0.0, 0.0), "dose_photons": (1e6, 1e6),
              "electronic_sigma": (0.0, 0.0), "no_wire_probability": 1.0, "phantom_probability": 1.0,
              "window_low_pct": (0.0, 0.0), "window_high_pct": (100.0, 100.0), "gamma": (1.0, 1.0)}
    plain = _renderer(tree, seed=2, **fields).render(wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    sharp = _renderer(tree, seed=2, **{**fields, "edge_enhance_probability": 1.0, "edge_enhance_px": (8.0, 8.0),
                                       "edge_enhance_amount": (1.0, 1.0)}).render(
        wire, contrast=False, rng=np.random.default_rng(0))["ap"]
    a, b = plain.image.astype(float), sharp.image.astype(float)
    edges = cv2.dilate((cv2.Canny(plain.image, 10, 30) > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert edges.mean() > 0.01, "the phantom must have edges for this test to mean anything"
    assert np.abs(b - a)[edges].mean() > 3 * np.abs(b - a)[~edges].mean()  # the change sits at the edges
    assert np.percentile(b[edges], 2) < np.percentile(a[edges], 2) - 3  # and the rims get darker


def test_water_in_the_phantoms_tubes_darkens_their_lumen(tree, wire):
    fields = {**QUIET, "circle_probability": 0.0, "vignette": (0.0, 0.0), "dose_photons": (1e6, 1e6),
              "no_wire_probability": 1.0, "phantom_probability": 1.0, "window_low_pct": (0.0, 0.0),
              "window_high_pct": (100.0, 100.0), "tank_edges": (1, 1), "contrast_probability": 1.0}
    dry = _renderer(tree, seed=4, **fields, phantom_water=(1e-6, 1e-6))  # the same draws as wet, almost no water
    wet = _renderer(tree, seed=4, **{**fields, "phantom_water": (1.0, 1.0)})
    lumen = dry.scenes["ap"].lumen > 0.5 * dry.scenes["ap"].lumen.max()  # the middle of the tree's tubes
    assert lumen.mean() > 0.005
    a = dry.scenes["ap"].attenuation[lumen]
    b = wet.scenes["ap"].attenuation[lumen]
    assert np.all(b >= a) and np.median(b - a) > 0.05


@pytest.mark.parametrize("scene", ["phantom", "patient"])
def test_contrast_darkens_the_vessels_lumen_in_views_drawn_with_it(tree, wire, scene):
    fields = {**QUIET, "circle_probability": 0.0, "vignette": (0.0, 0.0), "dose_photons": (1e6, 1e6),
              "no_wire_probability": 1.0, "phantom_probability": 1.0 if scene == "phantom" else 0.0,
              "window_low_pct": (0.0, 0.0), "window_high_pct": (100.0, 100.0), "contrast_probability": 1.0}
    renderer = _renderer(tree, seed=4, **fields)
    assert renderer.scenes["ap"].scene == scene
    lumen = renderer.scenes["ap"].lumen > 20.0  # chords over 20 px of the render size (256)
    assert lumen.mean() > 0.02
    plain, filled = (renderer.render(wire, contrast=c, rng=np.random.default_rng(0))["ap"].image.astype(float)
                     for c in (False, True))
    outside = renderer.scenes["ap"].lumen == 0

    def lumen_contrast(image):  # how much darker the lumen is than the rest (the display window rescales both)
        return np.median(image[outside]) - np.median(image[lumen])

    assert lumen_contrast(filled) > lumen_contrast(plain) + 10
    never = _renderer(tree, seed=4, **{**fields, "contrast_probability": 0.0})
    assert never.scenes["ap"].lumen is None
