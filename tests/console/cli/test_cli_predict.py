"""`splineformer predict FRAME...` with the shipped shape model: 8-bit, 16-bit and JPEG frames of any size,
unreadable files, overlays, a corrupt checkpoint."""

import json
import shutil

import cv2
import numpy as np
import pytest

from console.cli import main
from model.defaults import SHAPE_CHECKPOINT
from model.shape.synthetic_curves import random_polyline, render_frame


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """An 8-bit PNG (200x150), a 16-bit PNG (320x240) and a colour JPEG (180x260), each showing a wire."""
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(11)
    made = {}
    for name, (width, height) in {"gray8.png": (200, 150), "gray16.png": (320, 240), "colour.jpg": (180, 260)}.items():
        square = render_frame(rng, random_polyline(rng, 256), 256)
        image = cv2.resize(square, (width, height), interpolation=cv2.INTER_AREA)
        if name == "gray16.png":
            image = image.astype(np.uint16) * 257
        elif name == "colour.jpg":
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        cv2.imwrite(str(folder / name), image)
        made[folder / name] = (width, height)
    assert cv2.imread(str(folder / "gray16.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    return made


def _run(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_json_gives_one_line_per_frame_in_its_own_pixels(frames, capsys):
    code, out, err = _run(["predict", *map(str, frames), "--json"], capsys)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 3
    for line, (path, (width, height)) in zip(lines, frames.items(), strict=True):
        record = json.loads(line)
        assert set(record) == {"file", "width", "height", "valid", "reason", "eos_confidence", "tip_px", "curve_px",
                               "control_points_px"}
        assert record["file"] == str(path) and (record["width"], record["height"]) == (width, height)
        curve = np.array(record["curve_px"], dtype=float)
        assert curve.ndim == 2 and curve.shape[1] == 2 and len(curve) >= 2
        assert np.all(curve[:, 0] >= -1) and np.all(curve[:, 0] <= width + 1)
        assert np.all(curve[:, 1] >= -1) and np.all(curve[:, 1] <= height + 1)
        assert np.allclose(record["tip_px"], curve[0], atol=1e-2)  # tip first
        assert len(record["control_points_px"]) >= 2 and 0.0 <= record["eos_confidence"] <= 1.0
        assert isinstance(record["valid"], bool) and isinstance(record["reason"], str)


def test_missing_and_corrupt_files_are_reported_and_the_others_still_run(frames, tmp_path, capsys):
    good = next(iter(frames))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    missing = tmp_path / "missing.png"
    code, out, err = _run(["predict", str(missing), str(good), str(corrupt)], capsys)
    assert code == 2
    assert len(out.strip().splitlines()) == 1 and str(good) in out  # the human line of the good frame
    problems = err.strip().splitlines()
    assert len(problems) == 2
    assert str(missing) in problems[0] and str(corrupt) in problems[1]


def test_overlay_writes_a_png_of_the_input_size_per_frame(frames, tmp_path, capsys):
    out_dir = tmp_path / "overlays"
    code, out, err = _run(["predict", *map(str, frames), "--overlay", str(out_dir), "--no-refine"], capsys)
    assert code == 0, err
    for path, (width, height) in frames.items():
        overlay = cv2.imread(str(out_dir / f"{path.stem}_overlay.png"), cv2.IMREAD_UNCHANGED)
        assert overlay is not None and overlay.shape == (height, width, 3) and overlay.dtype == np.uint8
        gray = overlay.min(axis=2) == overlay.max(axis=2)
        assert not gray.all()  # something coloured was drawn over the gray frame


def test_corrupt_checkpoint_is_one_error_line_naming_it(frames, tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file at all")
    shutil.copy(SHAPE_CHECKPOINT.with_suffix(".json"), tmp_path / "bad.json")
    code, out, err = _run(["predict", str(next(iter(frames))), "--checkpoint", str(bad)], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and str(bad) in err
