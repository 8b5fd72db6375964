"""common.roadmap: the operator's marks, their edits, their JSON file and what the policy reads from them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.polyline import resample_even
from common.roadmap import (
    MAX_WAYPOINTS,
    Roadmap,
    RoadmapError,
    ViewMarks,
    roadmap_from_simulator,
    route_length_mm,
)


def drawn(size=(256, 256)) -> Roadmap:
    r = Roadmap().with_target("ap", (200, 40), size)
    for xy in ((128, 250), (128, 120), (200, 60)):
        r = r.with_waypoint("ap", xy, size)
    return r


def test_edits_add_move_delete_clear_and_mark_the_roadmap_as_the_operators():
    r = drawn()
    assert r.views["ap"].route_px == ((128, 250), (128, 120), (200, 60)) and r.views["ap"].target_px == (200, 40)
    r = r.with_waypoint_moved("ap", 1, (100, 130))
    assert r.views["ap"].route_px[1] == (100, 130)
    r = r.without_waypoint("ap", 0)
    assert r.views["ap"].route_px == ((100, 130), (200, 60))
    assert r.cleared("ap").views["ap"] == ViewMarks((256, 256))
    assert r.cleared().views == {}
    assert r.origin == "operator"


def test_route_holds_at_most_max_waypoints_and_bad_points_are_named():
    r = Roadmap()
    for i in range(MAX_WAYPOINTS):
        r = r.with_waypoint("lat", (i, i), (256, 256))
    with pytest.raises(RoadmapError, match="already has 12 waypoints"):
        r.with_waypoint("lat", (1, 1))
    with pytest.raises(RoadmapError, match="'lat'.*finite"):
        r.with_target("lat", (float("nan"), 1))
    with pytest.raises(RoadmapError, match="no waypoint 20"):
        r.without_waypoint("lat", 20)


def test_marks_follow_the_frame_size_they_are_shown_on():
    r = drawn((256, 256)).with_target("ap", (100, 100), (512, 512))  # a click on a 512 frame rescales the view
    marks = r.views["ap"]
    assert marks.frame_size_px == (512, 512) and marks.route_px[0] == (256, 500) and marks.target_px == (100, 100)
    assert marks.scaled_to((1024, 1024)).target_px == (200, 200)


def test_json_file_round_trip_and_errors_name_file_and_field(tmp_path):
    path = tmp_path / "marks.json"
    drawn().save(path)
    assert Roadmap.load(path) == drawn()
    data = json.loads(path.read_text())
    data["views"]["ap"]["route_px"][1] = [128, 900]
    path.write_text(json.dumps(data))
    with pytest.raises(RoadmapError, match=r"marks\.json: views\.ap\.route_px\[1\].*outside the 256x256 frame"):
        Roadmap.load(path)
    data["views"]["ap"]["frame_size_px"] = [256]
    path.write_text(json.dumps(data))
    with pytest.raises(RoadmapError, match=r"views\.ap\.frame_size_px"):
        Roadmap.load(path)
    path.write_text("{not json")
    with pytest.raises(RoadmapError, match="not JSON"):
        Roadmap.load(path)
    with pytest.raises(RoadmapError, match="cannot read"):
        Roadmap.load(tmp_path / "absent.json")


def test_policy_marks_are_dense_along_the_clicked_segments_with_equal_counts_per_view():
    r = drawn()
    for xy in ((60, 250), (60, 100), (30, 50)):
        r = r.with_waypoint("lat", xy, (256, 256))
    r = r.with_target("lat", (30, 40))
    targets, routes = r.policy_marks({"ap": (256, 256), "lat": (256, 256)})
    assert set(targets) == set(routes) == {"ap", "lat"}
    assert len(routes["ap"]) == len(routes["lat"])
    ap = routes["ap"]
    assert np.allclose(ap[0], (128, 250)) and np.allclose(ap[-1], (200, 60))
    assert abs(len(ap) - (np.ceil(route_length_mm(r.views)) + 1)) <= 1  # about 1 mm apart
    steps = np.hypot(*np.diff(ap, axis=0).T)
    assert np.allclose(np.median(steps), steps.max()) and steps.min() > 0.5 * steps.max()  # even (a corner: a chord)


def test_the_route_length_comes_from_both_planes_together():
    t = np.linspace(0.0, 1.0, 400)
    route_mm = np.stack([40 * t, 30 * np.sin(3 * t), -120 * t], axis=1)  # x (AP), y (LAT depth), z (up)
    true_mm = np.linalg.norm(np.diff(route_mm[::40], axis=0), axis=1).sum()  # of the clicked waypoints' polyline
    px = 256 / 150.0  # px per mm at the simulator's 150 mm field
    ap = np.stack([128 + route_mm[:, 0] * px, 250 + route_mm[:, 2] * px], axis=1)  # image y = -z
    lat = np.stack([128 - route_mm[:, 1] * px, 250 + route_mm[:, 2] * px], axis=1)
    views = {"ap": ViewMarks((256, 256), route_px=tuple(map(tuple, ap[::40]))),
             "lat": ViewMarks((256, 256), route_px=tuple(map(tuple, lat[::40])))}
    both = route_length_mm(views)
    one = route_length_mm({"ap": views["ap"]})
    assert abs(both - true_mm) < 0.03 * true_mm < abs(one - true_mm)  # a projection alone is shorter


def test_a_route_of_fewer_than_three_waypoints_is_not_drawn():
    r = Roadmap().with_target("ap", (10, 10), (256, 256)).with_waypoint("ap", (0, 0)).with_waypoint("ap", (5, 5))
    assert "planned route not drawn" in r.why_incomplete(["ap"])
    assert r.policy_marks({"ap": (256, 256)})[1] == {}
    assert r.why_incomplete(["ap"], needs_route=False) is None
    assert "target site not marked in plane(s) ['lat']" in r.why_incomplete(["ap", "lat"])


def test_simulator_roadmap_goes_to_the_policy_exactly_and_becomes_waypoints_on_the_first_edit():
    route = np.stack([np.linspace(10, 200, 150), np.linspace(240, 30, 150)], axis=1)
    r = roadmap_from_simulator({"ap": np.array([205.0, 25.0])}, {"ap": route}, {"ap": (256, 256)})
    assert r.origin == "simulator"
    _, routes = r.policy_marks({"ap": (256, 256)})
    assert np.allclose(routes["ap"], route)  # index-aligned 3-D route, untouched
    edited = r.with_target("ap", (100, 100))
    assert edited.origin == "operator" and len(edited.views["ap"].route_px) == MAX_WAYPOINTS
    assert np.allclose(edited.views["ap"].route_px[-1], route[-1])


def test_a_simulator_roadmap_starting_below_the_frame_saves_loads_and_edits_inside_the_frame(tmp_path):
    route = np.stack([np.linspace(120, 200, 200), np.linspace(315, 30, 200)], axis=1)  # the access below 256 px
    r = roadmap_from_simulator({"ap": np.array([205.0, 25.0])}, {"ap": route}, {"ap": (256, 256)})
    r.save(tmp_path / "sim.json")
    assert Roadmap.load(tmp_path / "sim.json") == r
    waypoints = np.asarray(r.as_operator().views["ap"].route_px)
    assert len(waypoints) == MAX_WAYPOINTS and waypoints[:, 1].max() <= 256.0 and np.allclose(waypoints[-1], route[-1])
    r.as_operator().save(tmp_path / "edited.json")
    assert Roadmap.load(tmp_path / "edited.json").origin == "operator"


def test_resample_even_keeps_both_ends():
    points = resample_even([(0, 0), (10, 0), (10, 10)], 5)
    assert np.allclose(points, [(0, 0), (5, 0), (10, 0), (10, 5), (10, 10)])


def test_marks_that_do_not_fit_the_sources_planes_are_named():
    r = drawn().with_target("lat", (10, 10), (256, 256))
    assert r.mismatch({"ap": (1024, 1024), "lat": (512, 512)}) is None  # same shape, other size: rescaled
    assert "no view 'lat'" in drawn().mismatch({"ap": (256, 256), "lat": (256, 256)}, "f.json")
    assert "view 'lat' is not a plane of the source" in r.mismatch({"ap": (256, 256)})
    assert "views.ap.frame_size_px 256x256 does not fit the source's 1024x768" in r.mismatch(
        {"ap": (1024, 768), "lat": (256, 256)})
