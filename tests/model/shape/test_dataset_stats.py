import json
from pathlib import Path

import numpy as np
import pytest

from common.formats.cvat import Annotation, write_cvat
from console.cli import main

REAL_EXPORT = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "guide3d_cvat_subset.xml"


def test_stats_reports_every_frame_and_failures(tmp_path, capsys):
    good = Annotation("a.png", 256, 256, np.stack([np.linspace(10, 200, 20), np.linspace(30, 90, 20)], 1), "t-1")
    collapsed = Annotation("b.png", 256, 256, np.array([[5.0, 5.0], [5.4, 5.1]]), "t-1")
    outside = Annotation("c.png", 256, 256, np.array([[5.0, 5.0], [400.0, 5.0]]), "t-2")
    path = tmp_path / "annotations.xml"
    write_cvat(path, [good, collapsed, outside])
    assert main(["dataset", "stats", str(path), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["frames"] == 3
    assert {f["frame"] for f in stats["failed"]} == {"b.png", "c.png"}
    assert "outside" in next(f["reason"] for f in stats["failed"] if f["frame"] == "c.png")
    assert stats["fit_error_px"]["max"] < 0.5
    assert stats["control_points"]["max"] <= 23
    assert stats["tasks"] == {"t-1": 2, "t-2": 1}


def test_stats_missing_file_is_a_clear_error(capsys):
    assert main(["dataset", "stats", "/nonexistent/annotations.xml"]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.skipif(not REAL_EXPORT.is_file(), reason="real Guide3D export not present")
def test_real_export_fits_within_one_pixel(capsys):
    assert main(["dataset", "stats", str(REAL_EXPORT), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["frames"] == 393 and stats["failed"] == []
    assert stats["fit_error_px"]["p95"] <= 1.0
    assert stats["control_points"]["max"] <= 23
