"""The wire-map curve of the real preset (model/shape/wire_trace.py, curve_source "wire_map" in the predictor) and
training its tip CNN alone (`splineformer train --parts wire`)."""

import cv2
import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint
from model.shape.bspline import tokens_to_curve
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.predictor import ShapePredictor
from model.shape.synthetic_curves import write_dataset
from model.shape.wire_trace import trace_wire

torch.set_num_threads(1)

MAP_MODEL = SplineFormerConfig(
    image_size_px=128, patch_size_px=16, d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, ffn_dim=32,
    max_tokens=12, tip_channels=8, stem="conv", stem_channels=4, wire_head=True, curve_source="wire_map",
)


def _arc(size: float, n: int = 60) -> np.ndarray:
    """A bent wire (x, y) from the left border into the frame; its tip (first point) well inside."""
    t = np.linspace(0.0, 1.0, n)
    return np.stack([0.7 * size - 0.7 * size * t, 0.35 * size + 0.25 * size * np.sin(np.pi * t)], axis=1)


def _map_of(points: np.ndarray, cells: int, size: float) -> np.ndarray:
    grid = np.zeros((cells, cells), np.uint8)
    scaled = np.round(points * cells / size - 0.5).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(grid, [scaled], False, 1, 1)
    return grid.astype(np.float32) * 0.9 + 0.02


def _distance_to(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    dense = np.concatenate([np.linspace(a, b, 20, endpoint=False) for a, b in zip(line[:-1], line[1:], strict=True)])
    return np.linalg.norm(points[:, None] - dense[None], axis=2).min(axis=1)


def test_trace_follows_the_map_and_puts_the_tip_at_the_end_away_from_the_field_edge():
    wire = _arc(512)
    trace = trace_wire(_map_of(wire, 128, 512), None, 512)
    assert trace is not None and trace.tip_from == "field" and trace.enters_field
    assert np.linalg.norm(trace.path_px[0] - wire[0]) < 8  # 2 cells of 4 px
    curve = tokens_to_curve(trace.tokens, (512, 512)).sample(100)
    assert np.median(_distance_to(curve, wire)) < 3.0
    assert trace.length_px == pytest.approx(np.linalg.norm(np.diff(wire, axis=0), axis=1).sum(), rel=0.1)


def test_a_trace_inside_the_field_takes_its_tip_from_a_clear_heatmap_else_from_the_border_rule():
    wire = _arc(512)[:40]  # ends 110 px from the left border: it does not enter the field
    heat = np.full((128, 128), 1e-6)
    end = np.clip((wire[-1] / 4).astype(int), 0, 127)
    heat[end[1], end[0]] = 1.0  # the network says the tip is at the end nearer the border
    trace = trace_wire(_map_of(wire, 128, 512), heat / heat.sum(), 512)
    assert not trace.enters_field
    assert trace.tip_from == "heatmap" and np.linalg.norm(trace.path_px[0] - wire[-1]) < 8
    flat = np.full((128, 128), 1.0 / 128**2)
    by_border = trace_wire(_map_of(wire, 128, 512), flat, 512)
    assert by_border.tip_from == "border" and np.linalg.norm(by_border.path_px[0] - wire[0]) < 8


def test_a_wire_entering_at_the_field_edge_wins_over_a_line_inside_up_to_twice_as_long():
    wire = np.stack([np.linspace(0, 150, 40), np.full(40, 100.0)], axis=1)  # from the left border, 150 px
    inner = np.stack([np.linspace(120, 400, 80), np.full(80, 300.0)], axis=1)  # 280 px, well inside
    both = np.maximum(_map_of(wire, 128, 512), _map_of(inner, 128, 512))
    trace = trace_wire(both, None, 512)
    assert trace.enters_field and trace.candidates == 2 and trace.runner_up_ratio > 1.5
    assert np.linalg.norm(trace.path_px[0] - wire[-1]) < 8  # the tip: the end away from the edge
    alone = trace_wire(_map_of(inner, 128, 512), None, 512)
    assert not alone.enters_field and alone.candidates == 1
    longer = np.stack([np.linspace(60, 480, 100), np.full(100, 300.0)], axis=1)  # 420 px: more than twice
    assert not trace_wire(np.maximum(_map_of(wire, 128, 512), _map_of(longer, 128, 512)), None, 512).enters_field


def test_the_tip_heatmap_picks_between_entering_lines_of_similar_evidence():
    upper = np.stack([np.linspace(0, 300, 60), np.full(60, 120.0)], axis=1)
    lower = np.stack([np.linspace(0, 260, 50), np.full(50, 380.0)], axis=1)  # a little less evident
    grid = np.maximum(_map_of(upper, 128, 512), _map_of(lower, 128, 512))
    assert np.linalg.norm(trace_wire(grid, None, 512).path_px[0] - upper[-1]) < 8
    heat = np.full((128, 128), 1e-6)
    end = (lower[-1] / 4).astype(int)
    heat[end[1], end[0]] = 1.0  # the tip CNN puts the tip at the lower line's inner end
    trace = trace_wire(grid, heat / heat.sum(), 512)
    assert trace.enters_field and np.linalg.norm(trace.path_px[0] - lower[-1]) < 8


def test_a_second_line_entering_the_field_is_a_rival_in_proportion_to_its_evidence():
    wire = np.stack([np.linspace(0, 300, 60), np.full(60, 120.0)], axis=1)
    rival = np.stack([np.linspace(0, 240, 50), np.full(50, 380.0)], axis=1)  # 80 % as long, also from the border
    inner = np.stack([np.linspace(150, 400, 50), np.full(50, 250.0)], axis=1)  # does not enter: no rival
    trace = trace_wire(np.maximum(_map_of(wire, 128, 512), _map_of(rival, 128, 512)), None, 512)
    assert np.linalg.norm(trace.path_px[0] - wire[-1]) < 8 and trace.rival_ratio == pytest.approx(0.8, abs=0.08)
    assert len(trace.candidates_px) == 2  # both kept, in rank order, the chosen one named
    assert np.median(_distance_to(trace.candidates_px[trace.chosen], wire)) < 4
    assert np.median(_distance_to(trace.candidates_px[1 - trace.chosen], rival)) < 4
    assert trace_wire(np.maximum(_map_of(wire, 128, 512), _map_of(inner, 128, 512)), None, 512).rival_ratio == 0


def test_a_line_along_the_field_edge_does_not_count_as_entering():
    along_edge = np.stack([np.full(80, 6.0), np.linspace(40, 470, 80)], axis=1)  # 6 px from the left border
    wire = np.stack([np.linspace(200, 330, 40), np.linspace(511, 300, 40)], axis=1)  # from the bottom, 250 px
    both = np.maximum(_map_of(along_edge, 128, 512), _map_of(wire, 128, 512))
    trace = trace_wire(both, None, 512)
    assert trace.enters_field and np.linalg.norm(trace.path_px[0] - wire[-1]) < 8  # the shorter, entering one
    assert not trace_wire(_map_of(along_edge, 128, 512), None, 512).enters_field


def test_the_field_edge_is_the_detector_circle_when_one_is_given():
    wire = np.stack([np.linspace(60, 200, 40), np.full(40, 256.0)], axis=1)  # starts 60 px inside the frame
    ys, xs = np.mgrid[0:512, 0:512] + 0.5
    circle = (xs - 256) ** 2 + (ys - 256) ** 2 <= 196.0**2  # its left edge at x = 60
    grid = _map_of(wire, 128, 512)
    assert not trace_wire(grid, None, 512).enters_field
    on_circle = trace_wire(grid, None, 512, field_inside=circle)
    assert on_circle.enters_field and np.linalg.norm(on_circle.path_px[0] - wire[-1]) < 8


def test_a_line_from_edge_to_edge_has_its_tip_at_the_edge_and_an_entering_wire_does_not():
    across = np.stack([np.linspace(0, 511, 100), 150 + 60 * np.sin(np.linspace(0, np.pi, 100))], axis=1)
    trace = trace_wire(_map_of(across, 128, 512), None, 512)
    assert trace.enters_field and trace.tip_at_edge
    assert not trace_wire(_map_of(_arc(512), 128, 512), None, 512).tip_at_edge


def test_a_faint_stretch_between_two_strong_ones_stays_one_wire():
    wire = np.stack([np.linspace(0, 400, 100), np.full(100, 200.0)], axis=1)
    grid = _map_of(wire, 128, 512)
    grid[:, 40:60][grid[:, 40:60] > 0.5] = 0.35  # 80 px of the wire below the threshold, above the low one
    trace = trace_wire(grid, None, 512)
    assert trace.candidates == 1 and trace.length_px == pytest.approx(400, abs=12)


def test_an_empty_map_or_a_speck_is_no_trace():
    assert trace_wire(np.full((128, 128), 0.1, np.float32), None, 512) is None
    speck = np.zeros((128, 128), np.float32)
    speck[60, 60:62] = 0.9
    assert trace_wire(speck, None, 512) is None


class _LineSegmenter(torch.nn.Module):
    """Stands in for a trained tip CNN: the wire map marks the dark pixels of the frame (the tracing, fitting,
    refinement and checks downstream are the real ones)."""

    def __init__(self, tip):
        super().__init__()
        self.inner = tip

    def predict(self, image):
        first, heat, _ = self.inner.predict(image)
        dark = (image < -0.2).float()  # (B, 1, S, S), the drawn wire
        cells = heat.shape[-1]
        share = torch.nn.functional.adaptive_max_pool2d(dark, cells)[:, 0]
        return first, heat, share * 16 - 8  # logits: +8 on the wire, -8 elsewhere


def _map_predictor() -> ShapePredictor:
    torch.manual_seed(0)
    model = SplineFormer(MAP_MODEL).eval()
    model.tip = _LineSegmenter(model.tip)
    return ShapePredictor(model)


def _frame_with(points: np.ndarray, size: int = 256, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    frame = np.full((size, size), 170.0) + rng.normal(0, 3, (size, size))
    if len(points):
        canvas = np.zeros((size, size), np.uint8)
        cv2.polylines(canvas, [np.round(points).astype(np.int32).reshape(-1, 1, 2)], False, 1, 2)
        frame[canvas > 0] = 60
    return np.clip(frame, 0, 255).astype(np.uint8)


def test_map_model_reports_the_traced_wire_in_input_pixels_valid():
    wire = _arc(256)
    prediction = _map_predictor().predict(_frame_with(wire))
    assert prediction.valid, prediction.reason
    assert np.median(_distance_to(prediction.curve_px, wire)) < 1.5
    assert np.linalg.norm(prediction.tip_px - wire[0]) < 6
    assert prediction.presence > 0.5 and prediction.eos_confidence == prediction.presence
    assert prediction.cross_attention.shape[0] == len(prediction.tokens)  # row 0 heatmap, others the map


def test_map_model_calls_a_wire_that_reaches_no_field_edge_invalid():
    inside = _arc(256)[:40]  # ends 55 px from every border
    prediction = _map_predictor().predict(_frame_with(inside))
    assert not prediction.valid and "field's edge" in prediction.reason
    assert np.median(_distance_to(prediction.curve_px, inside)) < 2.5  # the curve is still reported, on the wire


def test_map_model_calls_two_equally_strong_entering_lines_ambiguous():
    wire = np.stack([np.linspace(0, 150, 40), np.full(40, 70.0)], axis=1)
    twin = np.stack([np.linspace(0, 150, 40), np.full(40, 180.0)], axis=1)
    prediction = _map_predictor().predict(np.minimum(_frame_with(wire), _frame_with(twin)))  # same noise: seed 0
    assert not prediction.valid and prediction.reason.startswith("ambiguous: another line enters the field")
    assert _map_predictor().predict(_frame_with(wire)).valid


def test_map_model_calls_a_line_across_the_field_invalid_for_want_of_a_tip():
    across = np.stack([np.linspace(0, 255, 60), 90 + 40 * np.sin(np.linspace(0, np.pi, 60))], axis=1)
    prediction = _map_predictor().predict(_frame_with(across))
    assert not prediction.valid and prediction.reason.startswith("the traced line runs from the field's edge to its edge")
    assert np.median(_distance_to(prediction.curve_px, across)) < 2.5  # the curve is still reported, on the line


def test_map_model_calls_a_wire_invalid_when_a_line_goes_on_past_its_tip_across_a_gap():
    first = np.stack([np.linspace(0, 110, 40), np.full(40, 128.0)], axis=1)  # from the left border
    second = np.stack([np.linspace(162, 220, 20), np.full(20, 128.0)], axis=1)  # 52 px on, past a gap
    frame = np.minimum(_frame_with(first), _frame_with(second))
    prediction = _map_predictor().predict(frame)
    assert not prediction.valid and prediction.reason.startswith("the tip may lie further on"), prediction.reason
    whole = _map_predictor().predict(_frame_with(np.vstack([first, second])))
    assert whole.valid, whole.reason


def test_map_model_calls_a_frame_without_wire_invalid_with_the_reason():
    prediction = _map_predictor().predict(_frame_with(np.zeros((0, 2))))
    assert not prediction.valid and prediction.reason.startswith("no wire in the wire map")
    assert prediction.presence < 0.5


def test_curve_source_wire_map_needs_a_wire_head():
    with pytest.raises(ValueError, match="wire_head"):
        SplineFormerConfig(curve_source="wire_map")
    with pytest.raises(ValueError, match="curve_source"):
        SplineFormerConfig(wire_head=True, curve_source="edges")


def test_training_parts_wire_moves_the_tip_cnn_only_and_stops_where_asked(tmp_path, capsys):
    from console.cli import main

    data = write_dataset(tmp_path / "data", frames=16, size_px=64, seed=3, videos=4, no_wire=6)
    run = tmp_path / "run"
    init = tmp_path / "init.safetensors"
    torch.manual_seed(1)
    from model.checkpoint import save_checkpoint

    config = SplineFormerConfig(**{**MAP_MODEL.to_dict(), "image_size_px": 64})
    save_checkpoint(init, SplineFormer(config), {})
    assert main(["train", "--config", "real", "--init", str(init), "--data", str(data), "--out", str(run),
                 "--epochs", "3", "--stop-after", "1", "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1",
                 "--no-progress", "--parts", "wire", "--loss", "lambda_wire=3", "--grad-clip", "4"]) == 0
    assert "wire Dice" in capsys.readouterr().out
    before, _ = load_checkpoint(init)
    after, document = load_checkpoint(run / "last.safetensors")
    old, new = before.state_dict(), after.state_dict()
    moved = {k for k in old if not torch.equal(old[k], new[k])}
    assert moved and all(k.startswith("tip.") for k in moved)
    assert any(k.startswith("tip.wire") for k in moved)
    meta = document["meta"]
    assert meta["train_config"]["parts"] == "wire" and meta["train_config"]["loss"] == {"lambda_wire": 3}
    assert meta["train_config"]["grad_clip"] == 4
    assert set(meta["validation"]) >= {"wire_dice", "cnn_tip_error_px"}
    assert meta["epoch"] == 1 and meta["train_config"]["epochs"] == 3  # one epoch of a 3-epoch schedule


def test_bad_parts_and_loss_fields_are_refused_before_training(tmp_path):
    from model.shape.train import TrainConfig

    with pytest.raises(ValueError, match="parts"):
        TrainConfig(data_dirs=("d",), out_dir="o", parts="decoder")
    with pytest.raises(ValueError, match="U-Net"):
        TrainConfig(data_dirs=("d",), out_dir="o", parts="wire", model="unet")
    with pytest.raises(TypeError, match="lambda_wires"):
        TrainConfig(data_dirs=("d",), out_dir="o", loss={"lambda_wires": 1})


def test_zoom_crops_keep_the_tip_in_view_and_move_it_with_the_frame():
    from model.shape.augment import zoom_crops

    size = 64
    images = torch.full((6, 1, size, size), -1.0)
    tips = torch.tensor([[0.3, 0.7]] * 6)
    for b in range(6):
        images[b, 0, int(0.7 * size), int(0.3 * size)] = 1.0  # a bright pixel at the tip
    lines = [np.array([[0.3, 0.7], [0.9, 0.9]])] * 6
    out, moved, polylines = zoom_crops(images, tips, torch.ones(6, dtype=torch.bool), lines,
                                       torch.Generator().manual_seed(2), probability=1.0, max_zoom=2.5)
    for b in range(6):
        assert (0.0 <= moved[b]).all() and (moved[b] <= 1.0).all()
        peak = np.unravel_index(int(out[b, 0].argmax()), (size, size))  # (row, col)
        assert abs(peak[1] + 0.5 - moved[b, 0] * size) <= 2.5 and abs(peak[0] + 0.5 - moved[b, 1] * size) <= 2.5
        assert np.allclose(polylines[b][0], moved[b].numpy(), atol=1e-5)
    assert not torch.equal(out, images)


def test_evaluate_scores_a_wire_map_model_on_its_traced_curve(tmp_path):
    from model.shape.evaluate import evaluate_model
    from model.shape.frame_cache import load_frame_cache

    wire = _arc(128)
    data = tmp_path / "data"
    (data / "images").mkdir(parents=True)
    from common.formats.cvat import Annotation, write_cvat

    cv2.imwrite(str(data / "images" / "0.png"), _frame_with(wire * 2, size=256))  # a 256 frame, the model at 128
    write_cvat(data / "annotations.xml", [Annotation(name="images/0.png", width=256, height=256, points_px=wire * 2,
                                                     task="0-bca-angled-0-ap")])
    predictor = _map_predictor()
    cache = load_frame_cache([str(data)], 128, MAP_MODEL.max_tokens)
    summary = evaluate_model(predictor.model, cache)
    assert summary["curve_distance_px"]["median"] < 2.0  # px of the 256 frame
    assert summary["tip_error_px"]["median"] < 8.0
