"""Honest validity (model/shape/validity.py and ShapePredictor): a prediction is called valid only where the image
shows a thin dark line under the curve, one line and not two, and the refinement did not jump onto another line;
a network's own "no wire" (wire head) is believed."""

import dataclasses
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from model.shape import line_support, validity
from model.shape.bspline import BSplineCurve, basis_functions_numpy, curve_to_tokens, fit_polyline
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.predictor import ShapePrediction, ShapePredictor
from model.shape.refine import RefineConfig, refine_curve
from model.shape.synthetic_curves import random_polyline

torch.set_num_threads(1)
cv2.setNumThreads(1)
SIZE = 256
REFINE = RefineConfig()


def _wire(offset_px: float = 0.0) -> np.ndarray:
    """A smooth arc from inside the frame down to the bottom border, shifted `offset_px` along its normal."""
    t = np.linspace(0.0, 1.0, 80)
    wire = np.stack([90 + 70 * t + 25 * np.sin(3 * t), 60 + 196 * t], axis=1)
    return wire + offset_px * _normals(wire)


def _normals(points: np.ndarray) -> np.ndarray:
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _frame(lines=(), darkness=(), seed=0, noise=6.0, texture=False) -> np.ndarray:
    """(S, S) float32 model frame in [-1, 1]: gray 170 +- noise, 1-px dark anti-aliased lines drawn on it."""
    rng = np.random.default_rng(seed)
    image = np.full((SIZE, SIZE), 170.0) + rng.normal(0, noise, (SIZE, SIZE))
    if texture:  # blobs at several scales, like bone and soft tissue
        for sigma, amplitude in ((30.0, 40.0), (8.0, 20.0), (3.0, 8.0)):
            blob = cv2.GaussianBlur(rng.normal(0, 1, (SIZE, SIZE)).astype(np.float32), (0, 0), sigma)
            image += amplitude * blob / (np.abs(blob).max() + 1e-9)
    for line, dark in zip(lines, darkness, strict=True):
        mask = np.zeros((SIZE, SIZE), np.uint8)
        cv2.polylines(mask, [np.round((line - 0.5) * 16).astype(np.int32)], False, 255, 1, cv2.LINE_AA, shift=4)
        image -= float(dark) * mask.astype(np.float64) / 255.0
    return (np.clip(np.round(image), 0, 255) / 127.5 - 1.0).astype(np.float32)


def _curve(points: np.ndarray):
    return fit_polyline(np.clip(points, 0, SIZE), control_spacing_px=24.0).curve


def _with_knots(network, points):
    """A curve with the knots of `network` (fitted to _wire()) through `points`, one to one with _wire()'s points:
    what a refinement returns (it keeps the knots and moves the control points)."""
    wire = _wire()
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wire, axis=0), axis=1))])
    u = network.t_start + (network.t_end - network.t_start) * arc / arc[-1]
    control = np.linalg.lstsq(basis_functions_numpy(network.knots, u), points, rcond=None)[0]
    return BSplineCurve(knots=network.knots, control_points=control)


def _judge(gray, network_points, refine=True, **kwargs):
    network = _curve(network_points)
    refined = refine_curve(gray, network, REFINE) if refine else None
    return validity.judge(gray, network, refined, REFINE, **kwargs)


# ---------------------------------------------------------------- the image rules


def test_a_curve_on_a_drawn_dark_line_is_valid():
    for seed in range(3):
        gray = _frame([_wire()], [50], seed=seed)
        judgement = _judge(gray, _wire(2.5))  # the network lands a few px beside the wire; the refinement fixes it
        assert judgement.valid, judgement.reason
        assert judgement.reason == "" and judgement.support > 0.9
        assert judgement.refinement.accepted


def test_the_same_curve_on_a_frame_with_no_line_is_invalid_no_wire():
    for seed in range(3):
        for texture in (False, True):
            judgement = _judge(_frame(seed=seed, texture=texture), _wire(2.5))
            assert not judgement.valid
            assert judgement.reason.startswith("no wire under the curve (support 0."), judgement.reason
            assert judgement.support < validity.MIN_SUPPORT


def test_random_curves_on_a_noisy_textured_frame_are_invalid():
    rng = np.random.default_rng(7)
    gray = _frame(seed=7, texture=True, noise=10.0)
    passed, supports = [], []
    for _ in range(20):
        points = random_polyline(rng, SIZE)
        if len(points) < 10:
            continue
        judgement = _judge(gray, points)  # refined first: it snaps onto whatever the noise offers
        supports.append(judgement.support)
        if judgement.valid:
            passed.append(judgement.support)
    assert len(supports) >= 10 and not passed
    assert max(supports) < validity.MIN_SUPPORT  # the support alone rejects them, not only the gap rule


def test_a_curve_that_follows_the_line_for_half_its_length_then_leaves_it_is_lost():
    wire = _wire()
    gray = _frame([wire], [50], seed=1)
    half = wire[:40]
    heading = half[-1] - half[-2]
    heading /= np.linalg.norm(heading)
    away = np.array([[np.cos(0.9), -np.sin(0.9)], [np.sin(0.9), np.cos(0.9)]]) @ heading  # 50 degrees off
    rest = half[-1] + np.outer(np.arange(2.0, 400.0, 2.0), away)
    rest = rest[(rest >= 0).all(axis=1) & (rest <= SIZE).all(axis=1)]
    judgement = _judge(gray, np.vstack([half, rest]))
    assert not judgement.valid
    assert judgement.reason.startswith("wire lost along the curve"), judgement.reason
    assert 0.3 < judgement.support < 0.8


def test_two_parallel_equally_dark_lines_6px_apart_are_ambiguous():
    for seed in range(3):
        gray = _frame([_wire(), _wire(6.0)], [50, 50], seed=seed)
        for start in (0.0, 3.0, -2.0):  # on one line, between them, beside them
            judgement = _judge(gray, _wire(start))
            assert not judgement.valid
            assert judgement.reason.startswith("ambiguous: a second line within 6 px"), judgement.reason
    # One line twice as dark as the other is not ambiguous: the curve on the dark one stays valid.
    gray = _frame([_wire(), _wire(6.0)], [60, 25], seed=0)
    assert _judge(gray, _wire(1.0)).valid


# ---------------------------------------------------------------- the refinement safeguard


def test_refinement_that_jumps_to_a_stronger_neighbouring_line_is_not_accepted_as_valid():
    """The network lands 2 px beside a faint wire; a much darker line 9 px further on lies within the
    refinement's +-12 px: the refinement snaps onto it, past the wire. That is not accepted: the network curve
    is kept and the prediction is invalid."""
    gray = _frame([_wire(), _wire(9.0)], [30, 90], seed=2)
    network = _curve(_wire(-2.0))
    refined = refine_curve(gray, network, REFINE)
    on_strong = np.abs(_distances(refined.sample(200), _wire(9.0))).mean()
    assert on_strong < 1.0  # the refinement alone does jump
    judgement = validity.judge(gray, network, refined, REFINE)
    assert not judgement.valid
    assert judgement.reason.startswith("refinement moved onto another line"), judgement.reason
    assert not judgement.refinement.accepted and judgement.refinement.jumped
    assert judgement.refinement.skipped_fraction > validity.MAX_SKIPPED_FRACTION
    assert judgement.curve is network
    # The predictor reports the network's own curve then, invalid, with the same reason.
    tokens = curve_to_tokens(network, (SIZE, SIZE))
    p = ShapePredictor(_FixedOutput(tokens)).predict(_uint8(gray), attention=False)
    assert not p.valid and p.reason.startswith("refinement moved onto another line"), p.reason
    np.testing.assert_allclose(p.tokens, tokens, atol=1e-6)


def test_refinement_moving_most_of_the_curve_beyond_its_search_range_is_not_accepted():
    """Explicit rule: moved further than the refinement can reach (the sum of its search widths, 29.5 px) on
    more than MAX_FAR_FRACTION of the curve; 20 px (within reach, nothing skipped) is accepted."""
    assert sum(REFINE.search_px) == pytest.approx(29.5)
    gray = _frame([_wire(35.0)], [60], seed=3)
    network = _curve(_wire())
    refined = _with_knots(network, _wire(35.0))  # as if the refinement had carried the curve 35 px onto that line
    check = validity.refinement_verdict(line_support.LineImage.of(gray, REFINE), network, refined, REFINE)
    assert check.far_fraction > validity.MAX_FAR_FRACTION and check.jumped and not check.accepted
    judgement = validity.judge(gray, network, refined, REFINE)
    assert not judgement.valid and judgement.reason.startswith("refinement moved onto another line")
    gray = _frame([_wire(20.0)], [60], seed=3)
    judgement = validity.judge(gray, network, _with_knots(network, _wire(20.0)), REFINE)
    assert judgement.refinement.accepted and judgement.valid, judgement.reason


def test_a_refinement_that_loses_the_support_is_dropped_for_the_network_curve():
    """The network curve lies on the wire; a 'refined' curve 2.5 px off it (on nothing, and not past another
    line) has lost the support: the network curve is kept and judged (valid), not the refined one."""
    gray = _frame([_wire()], [50], seed=4)
    network = _curve(_wire())
    refined = _with_knots(network, _wire(2.5))
    judgement = validity.judge(gray, network, refined, REFINE)
    assert not judgement.refinement.accepted and not judgement.refinement.jumped
    assert judgement.curve is network
    assert judgement.valid, judgement.reason


def _distances(points, polyline):
    """Distance of each point to the polyline (densified to 0.1 px or finer)."""
    dense = np.concatenate([np.linspace(a, b, 20, endpoint=False)
                            for a, b in zip(polyline[:-1], polyline[1:], strict=True)] + [polyline[-1:]])
    return cKDTree(dense).query(points)[0]


# ---------------------------------------------------------------- the predictor with network signals

STUB = SplineFormerConfig(image_size_px=SIZE, patch_size_px=16, d_model=32, num_heads=4, encoder_layers=1,
                          decoder_layers=1, ffn_dim=64, max_tokens=23, tip_channels=8)


class _FixedOutput(SplineFormer):
    """A SplineFormer whose generate returns fixed tokens and, optionally, wire-head outputs."""

    def __init__(self, tokens, presence_logit=None, wire_logits=None):
        super().__init__(STUB)
        self.fixed = torch.as_tensor(tokens, dtype=torch.float32)
        self.presence_logit = presence_logit
        self.wire_logits = None if wire_logits is None else torch.as_tensor(wire_logits, dtype=torch.float32)

    def generate(self, image, need_weights=False, use_cache=True):
        generation = super().generate(image, need_weights=False, use_cache=use_cache)
        batch, n = image.shape[0], len(self.fixed)
        fields = {f.name: getattr(generation, f.name) for f in dataclasses.fields(generation)}
        fields.update(tokens=self.fixed[None].repeat(batch, 1, 1), lengths=torch.full((batch,), n),
                      eos_prob=torch.ones(batch, n))
        if self.presence_logit is not None:
            fields["presence_logit"] = torch.full((batch,), float(self.presence_logit))
        if self.wire_logits is not None:
            fields["wire_logits"] = self.wire_logits[None].repeat(batch, 1, 1)
        return SimpleNamespace(**fields)


def _uint8(gray):
    return np.round((gray + 1.0) * 127.5).astype(np.uint8)


def _wire_logits(on: float, off: float) -> np.ndarray:
    """(S/4, S/4) logits: `on` in the cells the wire crosses, `off` elsewhere."""
    cells = np.full((SIZE // 4, SIZE // 4), off, np.float32)
    for x, y in _wire():
        cells[min(int(y // 4), SIZE // 4 - 1), min(int(x // 4), SIZE // 4 - 1)] = on
    return cells


def test_a_model_output_with_presence_logit_minus_3_gives_invalid_no_wire():
    frame = _uint8(_frame([_wire()], [50], seed=5))
    tokens = curve_to_tokens(_curve(_wire(2.0)), (SIZE, SIZE))
    without_head = ShapePredictor(_FixedOutput(tokens)).predict(frame, attention=False)
    assert without_head.valid, without_head.reason  # the image alone supports this curve
    assert without_head.presence is None and without_head.wire_map is None and without_head.support > 0.9
    p = ShapePredictor(_FixedOutput(tokens, presence_logit=-3.0)).predict(frame, attention=False)
    assert not p.valid
    assert p.reason == "no wire (presence 0.05)"
    assert p.presence == pytest.approx(1 / (1 + np.exp(3.0)))


def test_the_wire_map_is_returned_and_must_agree_with_the_curve():
    frame = _uint8(_frame([_wire()], [50], seed=6))
    tokens = curve_to_tokens(_curve(_wire(2.0)), (SIZE, SIZE))
    agreeing = ShapePredictor(_FixedOutput(tokens, 3.0, _wire_logits(4.0, -4.0))).predict(frame, attention=False)
    assert agreeing.valid, agreeing.reason
    assert agreeing.presence == pytest.approx(1 / (1 + np.exp(-3.0)))
    assert agreeing.wire_map.shape == (SIZE, SIZE) and agreeing.wire_map.dtype == np.float32
    assert 0.0 <= agreeing.wire_map.min() and agreeing.wire_map.max() <= 1.0
    assert validity.to_frame(agreeing.wire_map[::4, ::4], (96, 80)).shape == (96, 80)  # input frame's pixels
    blank = ShapePredictor(_FixedOutput(tokens, 3.0, _wire_logits(-4.0, -4.0))).predict(frame, attention=False)
    assert not blank.valid and blank.reason.startswith("no wire under the curve (wire map 0.0")


def test_a_network_with_a_wire_head_gives_presence_and_wire_map():
    """The real head (SplineFormerConfig.wire_head), where the network has it: its outputs reach the prediction."""
    if "wire_head" not in {f.name for f in dataclasses.fields(SplineFormerConfig)}:
        pytest.skip("this network has no wire head yet")
    torch.manual_seed(0)
    config = dataclasses.replace(STUB, image_size_px=32, patch_size_px=8, max_tokens=8, wire_head=True)
    p = ShapePredictor(SplineFormer(config)).predict(_uint8(_frame([_wire()], [50]))[::4, ::4][:, :50],
                                                     attention=False)
    assert 0.0 <= p.presence <= 1.0 and p.wire_map.shape == (64, 50) and p.wire_map.dtype == np.float32
    assert isinstance(p.valid, bool) and (p.valid or p.reason)


def test_shape_prediction_keeps_its_old_constructor():
    fields = [f.name for f in dataclasses.fields(ShapePrediction)]
    first_new = fields.index("presence")
    assert first_new == 12  # the first release's twelve fields keep their places; every one after them is optional
    assert fields[first_new:first_new + 3] == ["presence", "wire_map", "support"]
    assert all(f.default is None for f in dataclasses.fields(ShapePrediction)[first_new:])


# ---------------------------------------------------------------- the shipped model on simulator frames


@pytest.fixture(scope="module")
def shipped():
    return ShapePredictor.load()


def test_predict_on_a_shipped_model_simulated_frame_stays_valid(shipped):
    from hardware.sim.anatomy.fixtures import wire_along
    from hardware.sim.anatomy.phantom import generate_phantom
    from hardware.sim.fluoro.renderer import FluoroRenderer, FrameParams

    seed = 900002  # a shape-test anatomy, never trained on
    tree = generate_phantom(seed)
    renderer = FluoroRenderer(tree, views=("ap", "lat"), size_px=SIZE, seed=seed)
    wire = wire_along(tree, "lcca", into_branch_mm=-20.0, length_mm=250.0)  # tip in the arch, 20 mm before the LCCA
    for contrast in (False, True):
        views = renderer.render(wire, contrast, np.random.default_rng(seed), params=FrameParams())
        for name, view in views.items():
            p = shipped.predict(view.image, attention=False)
            distance = np.abs(_distances(p.curve_px, view.wire_px)).mean()
            assert distance < 2.0, (name, contrast, distance)  # the model found the wire ...
            assert p.valid, (name, contrast, p.reason)  # ... and the check agrees
            assert p.support > 0.5
