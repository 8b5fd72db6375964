"""model/shape/real_eval.py and real_truth.py on masks drawn in the test: skeleton ends, tip, gap bridging, metrics in px of 1024."""

import json

import cv2
import numpy as np
import pytest

from model.shape.bspline import rasterize_curve
from model.shape.real_eval import (
    FramePrediction,
    load_real_set,
    read_image,
    resample_polyline,
    score_frame,
    summarize_real,
)
from model.shape.real_truth import wire_truth, zhang_suen


def _wire(width: int) -> np.ndarray:
    """Dense sine-like polyline entering at the left border (x = 0.5) and ending inside; (K, 2), border end first."""
    x = np.linspace(0.5, 0.7 * width, 4000)
    y = 0.5 * width + 0.08 * width * np.sin(2 * np.pi * x / (0.5 * width))  # slope at most ~1
    return np.column_stack([x, y])


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _dashed_mask(points: np.ndarray, width: int, on: float, off: float) -> np.ndarray:
    """1-px line drawn only where the arc length modulo (on + off) is below `on` (lengths as shares of width)."""
    arc = _arc(points)
    keep = (arc % ((on + off) * width)) < on * width
    mask = np.zeros((width, width), np.uint8)
    start = None
    for i, k in enumerate(np.append(keep, False)):
        if k and start is None:
            start = i
        elif not k and start is not None:
            if i - start >= 2:  # vertices ~2 px apart: a clean 8-connected line, as in the Guide3D masks
                every = np.searchsorted(arc, np.arange(arc[start], arc[i - 1], 2.0))
                dash = np.concatenate([points[every], points[i - 1:i]])
                mask |= rasterize_curve(dash, (width, width), 1)
            start = None
    return mask


def _mask(style: str, width: int) -> np.ndarray:
    points = _wire(width)
    if style == "dashed":
        return _dashed_mask(points, width, on=0.04, off=0.012)  # gaps 1.2 % of the width: bridged
    return rasterize_curve(points, (width, width), 4)


@pytest.mark.parametrize("width", [1024, 263])
@pytest.mark.parametrize("style", ["dashed", "thick"])
def test_skeleton_ends_are_the_wire_ends_and_tip_is_the_end_away_from_the_border(style, width):
    points = _wire(width)
    truth = wire_truth(_mask(style, width) > 0)
    slack = 1.5 if style == "dashed" else 3.5  # a 4-px label's skeleton stops about half its width short
    assert np.linalg.norm(truth.tip_px - points[-1]) < slack
    assert np.linalg.norm(truth.end_px - points[0]) < slack
    length = _arc(truth.path_px)[-1]  # a pixel path is a staircase: a little longer than the line, never shorter
    assert 0.97 * _arc(points)[-1] < length < 1.1 * _arc(points)[-1]


@pytest.mark.parametrize("width", [1024, 263])
def test_dashed_line_is_bridged_into_one_path_end_to_end(width):
    mask = _mask("dashed", width)
    from scipy import ndimage

    assert ndimage.label(mask > 0, structure=np.ones((3, 3)))[1] >= 10  # really dashed
    truth = wire_truth(mask > 0)
    assert truth.bridges >= 9
    assert truth.path_px[:, 0].min() < 2 and truth.path_px[:, 0].max() > 0.7 * width - 2


def test_gap_wider_than_two_percent_of_the_width_is_not_bridged():
    width = 512
    points = _wire(width)
    arc = _arc(points)
    near_border = points[arc < 0.35 * arc[-1]]
    near_tip = points[arc > 0.35 * arc[-1] + 0.03 * width]  # a 3 % gap
    mask = rasterize_curve(near_border, (width, width), 1) | rasterize_curve(near_tip, (width, width), 1)
    truth = wire_truth(mask > 0)
    assert truth.bridges == 0
    assert np.linalg.norm(truth.tip_px - points[-1]) < 1.5  # the longer piece, the tip side
    assert np.linalg.norm(truth.end_px - near_tip[0]) < 2.5  # stops at the gap, far from the border end
    assert wire_truth(mask > 0, bridge_fraction=0.04).bridges == 1  # a wider limit does bridge it


def test_zhang_suen_thins_a_thick_label_to_one_pixel_along_the_wire():
    width = 263
    mask = _mask("thick", width) > 0
    skeleton = zhang_suen(mask)
    assert skeleton.sum() > 0 and not np.any(skeleton & ~mask)
    blocks = skeleton[:-1, :-1] & skeleton[1:, :-1] & skeleton[:-1, 1:] & skeleton[1:, 1:]
    assert not blocks.any()  # no 2x2 block left: one pixel wide
    assert skeleton.sum() < 1.3 * _arc(_wire(width))[-1]


@pytest.mark.parametrize("width", [1024, 263])
@pytest.mark.parametrize("style", ["dashed", "thick"])
def test_prediction_on_the_wire_scores_zero_and_shifted_by_30px_scores_30px(style, width):
    points = _wire(width)
    truth = wire_truth(_mask(style, width) > 0)
    scale = 1024 / width
    exact = score_frame("f", truth, FramePrediction(points[::-1], points[-1], True))
    assert exact.tip_px1024 < 3.5 * scale
    # Curve samples over a dash's gap lie up to half the gap from the skeleton: a little above 0 when dashed.
    assert exact.curve_to_wire_px1024 < 2.0 * scale and exact.wire_to_curve_px1024 < 1.0 * scale
    assert exact.wire_covered > 0.98
    shifted = points[::-1] + np.array([0.0, 30.0])
    off = score_frame("f", truth, FramePrediction(shifted, shifted[0], False, "test"))
    assert off.tip_px1024 == pytest.approx(30 * scale, abs=3.5 * scale)
    assert off.wire_covered == 0.0
    assert off.curve_to_wire_px1024 > 15 * scale and off.wire_to_curve_px1024 > 15 * scale
    assert not off.valid and off.reason == "test"


def test_lengths_compare_across_frame_sizes_in_px_of_1024():
    scores = []
    for width in (1024, 263):
        points = _wire(width)
        truth = wire_truth(_mask("dashed", width) > 0)
        shifted = points[::-1] + np.array([0.0, 30.0 * width / 1024])
        scores.append(score_frame("f", truth, FramePrediction(shifted, shifted[0], True)).tip_px1024)
    assert scores[0] == pytest.approx(30, abs=2) and scores[1] == pytest.approx(30, abs=5)


def test_empty_prediction_counts_as_drawn_at_the_frame_centre():
    width = 263
    truth = wire_truth(_mask("thick", width) > 0)
    nothing = np.full((5, 2), np.nan)
    score = score_frame("f", truth, FramePrediction(nothing, np.array([np.nan, np.nan]), False, "none"))
    centre = np.array([width / 2, width / 2])
    assert score.tip_px1024 == pytest.approx(np.linalg.norm(centre - truth.tip_px) * 1024 / width)


def test_curve_samples_are_spread_evenly_along_the_arc():
    polyline = np.array([[0.0, 0.0], [1.0, 0.0], [100.0, 0.0], [100.0, 99.0]])  # uneven vertices
    samples = resample_polyline(polyline, 200)
    steps = np.linalg.norm(np.diff(samples, axis=0), axis=1)
    assert len(samples) == 200 and np.allclose(steps, 199 / 199, atol=1e-6)
    assert np.allclose(samples[0], polyline[0]) and np.allclose(samples[-1], polyline[-1])


def test_summary_has_every_key_and_counts_nowire_frames_flagged_invalid():
    width = 263
    truth = wire_truth(_mask("thick", width) > 0)
    points = _wire(width)[::-1]
    scores = [score_frame("a", truth, FramePrediction(points, points[0], True)),
              score_frame("b", truth, FramePrediction(points + 30, points[0] + 30, False, "bad"))]
    dummy = FramePrediction(points, points[0], True)
    result = summarize_real(scores, [("n1", dummy), ("n2", FramePrediction(points, points[0], False, "x")),
                                     ("n3", FramePrediction(points, points[0], False, "x"))])
    for key in ("tip_px1024", "tip_within_20px1024", "curve_to_wire_px1024", "wire_to_curve_px1024", "wire_covered",
                "valid_on_wire", "nowire_flagged_invalid", "frames", "nowire_frames", "per_frame"):
        assert key in result, key
    assert set(result["tip_px1024"]) == {"median", "mean", "p95"}
    assert result["frames"] == 2 and result["nowire_frames"] == 3
    assert result["valid_on_wire"] == 0.5 and result["tip_within_20px1024"] == 0.5
    assert result["nowire_flagged_invalid"] == pytest.approx(2 / 3)
    assert [f["name"] for f in result["per_frame"]] == ["a", "b", "n1", "n2", "n3"]
    assert result["per_frame"][1]["reason"] == "bad" and result["per_frame"][1]["valid"] is False


def test_folder_reports_and_skips_unusable_frames(tmp_path):
    width = 128
    (tmp_path / "wire").mkdir()
    (tmp_path / "nowire").mkdir()
    frame = np.random.default_rng(0).integers(0, 255, (width, width), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "wire" / "good_image.png"), frame)
    cv2.imwrite(str(tmp_path / "wire" / "good_mask.png"), _mask("thick", width))
    cv2.imwrite(str(tmp_path / "wire" / "orphan_mask.png"), _mask("thick", width))
    cv2.imwrite(str(tmp_path / "wire" / "broken_mask.png"), _mask("thick", width))
    (tmp_path / "wire" / "broken_image.png").write_bytes(b"not a png")
    cv2.imwrite(str(tmp_path / "nowire" / "empty.png"), frame)
    warnings = []
    real = load_real_set(tmp_path, warn=warnings.append)
    assert [f.name for f in real.wire] == ["good"] and [n for n, _ in real.nowire] == ["empty"]
    assert len(warnings) == 2 and len(real.skipped) == 2
    assert any("orphan_mask.png" in w and "without an image" in w for w in warnings)
    assert any("broken_image.png" in w for w in warnings)


def test_missing_folder_or_folder_without_wire_and_nowire_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent"):
        load_real_set(tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match="neither wire/ nor nowire/"):
        load_real_set(tmp_path)


def test_read_image_keeps_16_bit_and_names_a_corrupt_file(tmp_path):
    deep = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 20)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    image = read_image(tmp_path / "deep.png")
    assert image.dtype == np.uint16 and np.array_equal(image, deep)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="bad.png"):
        read_image(tmp_path / "bad.png")


# ---------------------------------------------------------------- `splineformer evaluate --real` end to end

REAL_KEYS = ("tip_px1024", "tip_within_20px1024", "curve_to_wire_px1024", "wire_to_curve_px1024", "wire_covered",
             "valid_on_wire", "nowire_flagged_invalid", "frames", "nowire_frames", "per_frame")


@pytest.fixture(scope="module")
def tiny_real(tmp_path_factory):
    """3 wire frames (128 px, image + 1-px mask), 2 frames without a wire, and a mask without its image."""
    from model.shape.synthetic_curves import random_polyline, render_frame

    folder = tmp_path_factory.mktemp("real")
    (folder / "wire").mkdir()
    (folder / "nowire").mkdir()
    rng = np.random.default_rng(7)
    size = 128
    for index in range(3):
        points = random_polyline(rng, size)
        cv2.imwrite(str(folder / "wire" / f"f{index}_image.png"), render_frame(rng, points, size))
        cv2.imwrite(str(folder / "wire" / f"f{index}_mask.png"), rasterize_curve(points, (size, size), 1))
    cv2.imwrite(str(folder / "wire" / "orphan_mask.png"), rasterize_curve(points, (size, size), 1))
    for index in range(2):
        noise = cv2.GaussianBlur(rng.normal(150, 30, (size, size)).astype(np.float32), (0, 0), 3)
        cv2.imwrite(str(folder / "nowire" / f"n{index}.png"), np.clip(noise, 0, 255).astype(np.uint8))
    return folder


def _run(args, capsys):
    from console.cli import main

    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_evaluate_real_json_has_every_key_and_the_frame_counts(tiny_real, capsys):
    code, out, err = _run(["evaluate", "--real", str(tiny_real), "--json"], capsys)
    assert code == 0, err
    result = json.loads(out)
    assert result["refined"] is True and "baseline" not in result
    real = result["real"]
    for key in REAL_KEYS:
        assert key in real, key
    assert real["frames"] == 3 and real["nowire_frames"] == 2
    assert len(real["per_frame"]) == 5
    assert set(real["per_frame"][0]) >= {"name", "tip", "covered", "valid", "reason"}
    assert 0 <= real["wire_covered"]["median"] <= 1 and real["tip_px1024"]["median"] >= 0
    # The mask without an image: one line on stderr naming it, the frame left out, the rest evaluated.
    assert "orphan_mask.png" in err and "without an image" in err
    assert any("orphan" in s for s in result["skipped_frames"])


def test_evaluate_real_with_unet_baseline_and_without_refinement(tiny_real, capsys):
    code, out, err = _run(["evaluate", "--real", str(tiny_real), "--json", "--baseline", "unet", "--no-refine"], capsys)
    assert code == 0, err
    result = json.loads(out)
    assert result["refined"] is False and result["baseline"]["model"] == "unet"
    for real in (result["real"], result["baseline"]["real"]):
        for key in REAL_KEYS:
            assert key in real, key
        assert real["frames"] == 3 and real["nowire_frames"] == 2
    code, out, err = _run(["evaluate", "--real", str(tiny_real), "--baseline", "unet"], capsys)  # the table
    assert code == 0, err
    assert "SplineFormer" in out and "U-Net" in out and "f0" in out and "n1" in out


def test_evaluate_real_on_a_missing_or_wrong_folder_is_one_error_line(tmp_path, capsys):
    code, out, err = _run(["evaluate", "--real", str(tmp_path / "absent"), "--json"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "absent" in err
    code, out, err = _run(["evaluate", "--real", str(tmp_path), "--json"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(tmp_path) in err and "wire/" in err
