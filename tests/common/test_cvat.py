from pathlib import Path

import numpy as np
import pytest

from common.formats.cvat import Annotation, read_cvat, write_cvat

REAL_EXPORT = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "guide3d_cvat_subset.xml"


def test_write_then_read_round_trip(tmp_path):
    annotations = [
        Annotation("images/0/ap_0001.png", 256, 256, np.array([[10.5, 20.25], [30.0, 40.0], [50.0, 255.0]]), "1-bca-angled-0-ap"),
        Annotation("images/0/lat_0001.png", 256, 256, np.array([[1.0, 2.0], [3.0, 4.0]]), "1-bca-angled-0-lat"),
    ]
    path = tmp_path / "annotations.xml"
    write_cvat(path, annotations)
    back = read_cvat(path)
    assert [a.name for a in back] == [a.name for a in annotations]
    assert [a.task for a in back] == [a.task for a in annotations]
    np.testing.assert_allclose(back[0].points_px, annotations[0].points_px, atol=0.01)
    assert back[0].width == 256


def test_tip_conventions(tmp_path):
    # The far end touches the left border: "auto" must take the other end as the tip.
    points = np.array([[0.0, 100.0], [50.0, 100.0], [120.0, 110.0]])
    path = tmp_path / "a.xml"
    write_cvat(path, [Annotation("x.png", 256, 256, points)])
    np.testing.assert_allclose(read_cvat(path, tip="first")[0].points_px[0], [0.0, 100.0])
    np.testing.assert_allclose(read_cvat(path, tip="last")[0].points_px[0], [120.0, 110.0])
    np.testing.assert_allclose(read_cvat(path, tip="auto")[0].points_px[0], [120.0, 110.0])
    with pytest.raises(ValueError, match="tip convention"):
        read_cvat(path, tip="middle")


def test_other_labels_are_ignored(tmp_path):
    path = tmp_path / "a.xml"
    write_cvat(path, [Annotation("x.png", 64, 64, np.array([[1.0, 1.0], [9.0, 9.0]]))], label="catheter")
    assert read_cvat(path) == []
    assert len(read_cvat(path, label="catheter")) == 1


@pytest.mark.parametrize(
    "body, message",
    [
        ("<annotations><image name='a.png' width='10' height='10'><polyline label='guidewire' points='1,2;x,4'/></image></annotations>", "a.png"),
        ("<annotations><image name='b.png' height='10'><polyline label='guidewire' points='1,2;3,4'/></image></annotations>", "width/height"),
        ("<annotations><image", "not valid XML"),
        ("<root/>", "expected <annotations>"),
    ],
)
def test_malformed_files_name_the_problem(tmp_path, body, message):
    path = tmp_path / "bad.xml"
    path.write_text(body)
    with pytest.raises(ValueError, match=message):
        read_cvat(path)


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        read_cvat("/nonexistent/nope.xml")


@pytest.mark.skipif(not REAL_EXPORT.is_file(), reason="real Guide3D export not present")
def test_reads_real_guide3d_export():
    annotations = read_cvat(REAL_EXPORT)
    assert len(annotations) == 393
    assert len({a.task for a in annotations}) == 15
    assert all(a.width == 1024 and 16 <= len(a.points_px) <= 33 for a in annotations)
    assert annotations[0].task == "0-bca-straight-4-1"
