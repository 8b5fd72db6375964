"""The simulated operator's marks (hardware/sim/operator_marks.py): seeded, a few waypoints per view clicked a few
pixels off the true route, the target near the site, each view on its own."""

from __future__ import annotations

import numpy as np
import pytest

from common.roadmap import Roadmap
from hardware.sim.env import Observation
from hardware.sim.operator_marks import OperatorMarks, OperatorModel, simulated_operator_roadmap

W = 256
SIZES = {"ap": (W, W), "lat": (W, W)}
SIGMA_PX = OperatorModel().click_sigma * W


def _route(x0: float) -> np.ndarray:
    """(R, 2) a curved route about 1 px apart, its access end below the frame (as the simulator's is)."""
    t = np.linspace(0.0, 1.0, 400)
    return np.stack([x0 + 50.0 * np.sin(np.pi * t) + 20.0 * t ** 3, 330.0 - 290.0 * t], axis=1)


ROUTES = {"ap": _route(100.0), "lat": _route(80.0)}
TARGETS = {"ap": ROUTES["ap"][-1], "lat": ROUTES["lat"][-1]}


def _draw(seed: int, model: OperatorModel | None = None, **kwargs) -> Roadmap:
    return simulated_operator_roadmap(TARGETS, ROUTES, SIZES, np.random.default_rng(seed), model or OperatorModel(),
                                      **kwargs)


def _distance_to_route(points, route) -> np.ndarray:
    """(N,) distance of each point to the nearest point of the ~1 px dense route."""
    points = np.asarray(points, float).reshape(-1, 2)
    return np.hypot(*(points[:, None, :] - route[None]).transpose(2, 0, 1)).min(axis=1)


def _visible(route) -> np.ndarray:
    return route[route[:, 1] <= W]


def test_same_seed_gives_the_same_roadmap_and_another_seed_another():
    assert _draw(7).to_json() == _draw(7).to_json()
    assert _draw(7).to_json() != _draw(8).to_json()
    assert _draw(7).origin == "operator"


def test_each_view_has_four_to_eight_waypoints_from_the_visible_access_end_to_the_route_end():
    counts = set()
    for seed in range(60):
        for view, marks in _draw(seed).views.items():
            counts.add(len(marks.route_px))
            visible = _visible(ROUTES[view])
            assert np.hypot(*(np.asarray(marks.route_px[0]) - visible[0])) < 5 * SIGMA_PX
            assert np.hypot(*(np.asarray(marks.route_px[-1]) - visible[-1])) < 5 * SIGMA_PX
    assert counts == {4, 5, 6, 7, 8}


def test_clicks_lie_within_a_few_sigma_of_the_true_route_and_inside_the_frame():
    for seed in range(30):
        for view, marks in _draw(seed).views.items():
            points = np.asarray(marks.route_px)
            assert np.all(_distance_to_route(points, ROUTES[view]) < 5 * SIGMA_PX)
            assert np.all((points >= 0.0) & (points <= W))


def test_interior_waypoints_sit_at_even_fractions_of_the_route_jittered_by_at_most_30_percent_of_the_spacing():
    jitters = []
    for seed in range(30):
        for view, marks in _draw(seed, OperatorModel(click_sigma=0.0)).views.items():
            visible = _visible(ROUTES[view])
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(visible, axis=0).T))])
            nearest = [int(np.argmin(np.hypot(*(visible - p).T))) for p in marks.route_px]
            fractions = cum[nearest] / cum[-1]
            spacing = 1.0 / (len(fractions) - 1)
            jitter = (fractions - np.arange(len(fractions)) * spacing) / spacing
            assert np.all(np.abs(jitter) <= 0.3 + 0.02)  # 0.02: the route's 1 px sampling
            jitters.extend(jitter[1:-1])
    assert max(np.abs(jitters)) > 0.2  # the jitter is there


def test_target_is_clicked_one_to_three_percent_of_the_width_off_the_site():
    distances = []
    for seed in range(100):
        for view, marks in _draw(seed, OperatorModel(click_sigma=0.0)).views.items():
            distances.append(np.hypot(*(np.asarray(marks.target_px) - TARGETS[view])))
    assert min(distances) >= 0.01 * W - 1e-9 and max(distances) <= 0.03 * W + 1e-9
    # With the click error on top it still lies off the site on average.
    off = [np.hypot(*(np.asarray(_draw(s).views["ap"].target_px) - TARGETS["ap"])) for s in range(100)]
    assert np.mean(off) > 0.015 * W


def test_clicks_near_the_frame_edge_are_clamped_inside():
    corner = {"ap": np.array([0.5, W - 0.5])}
    for seed in range(20):
        marks = simulated_operator_roadmap(corner, {}, {"ap": (W, W)}, np.random.default_rng(seed)).views["ap"]
        x, y = marks.target_px
        assert 0.0 <= x <= W and 0.0 <= y <= W


def test_views_are_marked_independently():
    same = {"ap": ROUTES["ap"], "lat": ROUTES["ap"]}
    targets = {"ap": TARGETS["ap"], "lat": TARGETS["ap"]}
    differ_in_count = differ_in_place = False
    for seed in range(20):
        views = simulated_operator_roadmap(targets, same, SIZES, np.random.default_rng(seed)).views
        ap, lat = views["ap"].route_px, views["lat"].route_px
        differ_in_count |= len(ap) != len(lat)
        if len(ap) == len(lat):
            differ_in_place |= np.abs(np.subtract(ap[1:-1], lat[1:-1])).max() > 4 * SIGMA_PX
    assert differ_in_count and differ_in_place


def test_policy_marks_of_an_operator_roadmap_follow_the_true_route():
    means = []
    for seed in range(20):
        targets, routes = _draw(seed).policy_marks(SIZES)
        assert set(targets) == set(routes) == {"ap", "lat"}
        assert len(routes["ap"]) == len(routes["lat"]) > 100  # dense, index-aligned by fraction
        for view, route in routes.items():
            distance = _distance_to_route(route, ROUTES[view])
            assert distance.max() < 6 * SIGMA_PX
            means.append(distance.mean())
    assert np.mean(means) < 2 * SIGMA_PX  # a few px at 256


def test_target_only_marks_the_targets_and_no_route():
    roadmap = _draw(3, target_only=True)
    assert all(m.target_px is not None and m.route_px == () for m in roadmap.views.values())
    targets, routes = roadmap.policy_marks(SIZES)
    assert set(targets) == {"ap", "lat"} and routes == {}


@pytest.mark.parametrize("kwargs", [{"min_waypoints": 2}, {"max_waypoints": 13}, {"min_waypoints": 6,
                                    "max_waypoints": 5}, {"spacing_jitter": 0.5}, {"target_offset": (0.03, 0.01)}])
def test_operator_model_rejects_impossible_settings(kwargs):
    with pytest.raises(ValueError, match="OperatorModel"):
        OperatorModel(**kwargs)


def _observation(target_px, route_px) -> Observation:
    return Observation(images={v: np.zeros((W, W), np.uint8) for v in SIZES}, ground_truth_px={},
                       target_px=target_px, wire_mm=np.zeros((2, 3)), tip_mm=np.zeros(3), time_s=0.0,
                       inserted_mm=20.0, rotation_deg=0.0, tip_force_n=0.0, distance_to_target_mm=50.0,
                       route_px=route_px)


def test_the_observation_filter_draws_once_per_trial_from_its_seed():
    marks = OperatorMarks(seed=1000)
    first = marks(_observation(TARGETS, ROUTES))
    later = marks(_observation({"ap": np.zeros(2), "lat": np.zeros(2)}, {}))  # the marks stay as first drawn
    for view in SIZES:
        assert not np.allclose(first.target_px[view], TARGETS[view])
        np.testing.assert_array_equal(later.target_px[view], first.target_px[view])
        np.testing.assert_array_equal(later.route_px[view], first.route_px[view])
    assert first.inserted_mm == 20.0  # the rest of the observation is untouched
    again = OperatorMarks(seed=1000)(_observation(TARGETS, ROUTES))
    np.testing.assert_array_equal(again.route_px["ap"], first.route_px["ap"])
    other = OperatorMarks(seed=1001)(_observation(TARGETS, ROUTES))
    assert not np.allclose(other.target_px["ap"], first.target_px["ap"])
