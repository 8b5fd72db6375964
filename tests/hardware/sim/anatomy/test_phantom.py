import json

import numpy as np
import pytest

from hardware.sim.anatomy.lumen import cumulative_length, project_points
from hardware.sim.anatomy.phantom import (
    generate_phantom,
    load_vessel_tree_json,
    phantom_parameters,
    save_vessel_tree_json,
)


def test_same_seed_same_tree_and_seeds_differ():
    a, b, c = generate_phantom(5), generate_phantom(5), generate_phantom(6)
    for name in ("aorta", "bca", "lcca", "lsa"):
        np.testing.assert_array_equal(a[name].centerline_mm, b[name].centerline_mm)
        np.testing.assert_array_equal(a[name].radius_mm, b[name].radius_mm)
    assert not np.allclose(a["aorta"].centerline_mm[:50], c["aorta"].centerline_mm[:50])


@pytest.mark.parametrize("seed", range(8))
def test_anatomy_is_plausible(seed):
    tree = generate_phantom(seed)
    aorta = tree["aorta"]
    scale = phantom_parameters(seed).radius_scale
    # 2 mm resolution everywhere.
    for vessel in tree.vessels.values():
        steps = np.linalg.norm(np.diff(vessel.centerline_mm, axis=0), axis=1)
        assert np.all(np.abs(steps - 2.0) < 0.05)
    # Access at the bottom, heading up; radius grows from descending (~11) to ascending (~14.5) times the scale.
    assert aorta.centerline_mm[0, 2] == pytest.approx(aorta.centerline_mm[:, 2].min())
    assert aorta.radius_mm[0] == pytest.approx(11.0 * scale, rel=1e-6)
    assert aorta.radius_mm[-1] == pytest.approx(14.5 * scale, rel=1e-6)
    # Branch order along the arch: LSA (descending side), then LCCA, then BCA; all from the top of the arch.
    junction = {}
    for name, base in (("lsa", 5.0), ("lcca", 4.0), ("bca", 6.0)):
        vessel = tree[name]
        assert vessel.parent == "aorta"
        proj = project_points(vessel.centerline_mm[:1], aorta.centerline_mm, aorta.radius_mm)
        junction[name] = proj.arclength[0]
        # The ostium lies on the aortic wall.
        assert proj.distance[0] == pytest.approx(proj.radius[0], rel=0.25)
        assert vessel.radius_mm[0] == pytest.approx(base * scale, rel=0.11)
        assert vessel.centerline_mm[-1, 2] > vessel.centerline_mm[0, 2] + 40.0  # heads to the head
        assert cumulative_length(vessel.centerline_mm)[-1] > 80.0  # dead end far away
    assert junction["lsa"] < junction["lcca"] < junction["bca"]


def test_arch_types_vary():
    types = {phantom_parameters(seed).arch_type for seed in range(30)}
    assert types == {"I", "II", "III"}


def test_json_round_trip(tmp_path):
    tree = generate_phantom(1)
    path = tmp_path / "tree.json"
    save_vessel_tree_json(tree, path)
    loaded = load_vessel_tree_json(path)
    assert set(loaded.vessels) == set(tree.vessels)
    np.testing.assert_allclose(loaded["bca"].centerline_mm, tree["bca"].centerline_mm, atol=1e-3)
    assert loaded["bca"].parent == "aorta"


def _write(tmp_path, data):
    path = tmp_path / "bad.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _aorta(**changes):
    item = {"name": "aorta", "parent": None, "centerline_mm": [[0, 0, 0], [0, 0, 2], [0, 0, 4]], "radius_mm": [10, 10, 10]}
    item.update(changes)
    return item


@pytest.mark.parametrize(
    "data, fragment",
    [
        ("{not json", "not valid JSON"),
        ({"vessels": []}, "non-empty 'vessels'"),
        ({"vessels": [_aorta(radius_mm=[10, 10])]}, "radius_mm: expected 3 values"),
        ({"vessels": [_aorta(radius_mm=[10, -1, 10])]}, "radius_mm: radii must be positive"),
        ({"vessels": [_aorta(centerline_mm=[[0, 0], [0, 1]])]}, "centerline_mm: expected at least 2 points"),
        ({"vessels": [_aorta(name="bca", parent="aorta")]}, "no vessel named 'aorta'"),
        ({"vessels": [_aorta(), _aorta(name="bca", parent="heart")]}, "(bca).parent: unknown vessel 'heart'"),
        ({"vessels": [_aorta(), _aorta()]}, "duplicate vessel name"),
        ({"vessels": [_aorta(name="")]}, "vessels[0].name"),
    ],
)
def test_json_errors_name_file_and_field(tmp_path, data, fragment):
    path = _write(tmp_path, data)
    with pytest.raises(ValueError) as error:
        load_vessel_tree_json(path)
    assert str(path) in str(error.value)
    assert fragment in str(error.value)


def test_json_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_vessel_tree_json(tmp_path / "missing.json")
