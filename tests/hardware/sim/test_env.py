import numpy as np
import pytest

from hardware.sim.anatomy.lumen import lumen_clearance
from hardware.sim.env import EnvConfig, NavigationEnv


@pytest.fixture(scope="module")
def env():
    return NavigationEnv(EnvConfig(render=False, max_steps=400))


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"image_size_px": 8}, "image_size_px"),
        ({"views": ("side",)}, "views"),
        ({"control_dt_s": 0.105}, "whole multiple"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_insertion_mm": 400.0}, "max_insertion_mm"),
        ({"force_limit_n": 0.0}, "force_limit_n"),
    ],
)
def test_config_validation(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        EnvConfig(**kwargs)


def test_reset_and_step_contract(env):
    obs = env.reset(seed=0, target="lcca", wire="angled")
    assert env.target == "lcca" and env.tree["lcca"].parent == "aorta"
    assert obs.images == {}  # render=False: no frames, but the projections are still there
    assert set(obs.ground_truth_px) == set(obs.target_px) == set(obs.route_px) == {"ap", "lat"}
    assert obs.wire_mm.ndim == 2 and obs.wire_mm.shape[1] == 3
    np.testing.assert_array_equal(obs.tip_mm, obs.wire_mm[0])
    assert obs.inserted_mm == pytest.approx(20.0, abs=0.5)
    assert obs.time_s == 0.0
    obs2, done, info = env.step(np.array([1.0, 0.0]))
    assert not done and info.reason is None and not info.success
    assert info.time_s == pytest.approx(0.1)
    assert obs2.inserted_mm == pytest.approx(obs.inserted_mm + 2.0, abs=0.3)  # 2 mm per full step
    # The inserted wire ends at the sheath exit and its length matches the inserted length.
    length = np.linalg.norm(np.diff(obs2.wire_mm, axis=0), axis=1).sum()
    assert length == pytest.approx(obs2.inserted_mm, rel=0.02)
    np.testing.assert_allclose(obs2.wire_mm[-1], env.scene.sheath_exit_mm, atol=0.5)
    rot_before = obs2.rotation_deg
    obs3, _, info3 = env.step(np.array([0.0, 1.0]))
    assert obs3.rotation_deg - rot_before == pytest.approx(15.0, abs=2.0)
    assert info3.tip_force_n >= 0.0 and info3.wire_force_n >= info3.tip_force_n
    with pytest.raises(ValueError):
        env.reset(seed=0, target="heart")
    with pytest.raises(ValueError):
        env.reset(seed=0, wire="curly")


def test_insertion_limits_are_enforced():
    env = NavigationEnv(EnvConfig(render=False, min_insertion_mm=10.0))
    env.reset(seed=1, target="bca")
    for _ in range(15):
        obs, _, _ = env.step([-1.0, 0.0])
    assert obs.inserted_mm >= 9.5


def test_success_rule(env):
    env.reset(seed=0, target="bca")
    assert env.is_success(env.target_point_mm() + 0.5 * (env.tree["bca"].centerline_mm[6] - env.target_point_mm()))
    assert not env.is_success(env.tree["bca"].centerline_mm[1])  # too shallow
    assert not env.is_success(env.tree["aorta"].centerline_mm[60])
    assert not env.is_success(env.tree["lcca"].centerline_mm[10])


def _random_run(env, seed, wire, steps, rng):
    """Randomised pushes and rotations, biased forward; returns the worst lumen clearance of the wire (mm)."""
    obs = env.reset(seed=seed, target="bca", wire=wire)
    worst = np.inf
    trajectory = []
    for _ in range(steps):
        action = np.array([rng.uniform(-0.6, 1.0), rng.uniform(-1.0, 1.0)])
        obs, done, info = env.step(action)
        trajectory.append(obs.tip_mm)
        worst = min(worst, float(lumen_clearance(env.tree, obs.wire_mm[:-1]).min()))
        if done:
            break
    return worst, np.array(trajectory)


@pytest.mark.parametrize("seed, wire", [(10, "angled"), (11, "straight"), (12, "angled")])
def test_wire_stays_inside_the_lumen(env, seed, wire):
    worst, traj = _random_run(env, seed, wire, 110, np.random.default_rng(seed))
    assert len(traj) > 50
    # Centreline points never beyond the lumen surface (the wall's inner face) by more than 0.3 mm; the wall is
    # 3 mm thick, so no point is ever outside the wall.
    assert worst > -0.3


def test_same_seed_same_trajectory(env):
    a, ta = _random_run(env, 3, "angled", 40, np.random.default_rng(7))
    other = NavigationEnv(EnvConfig(render=False))
    b, tb = _random_run(other, 3, "angled", 40, np.random.default_rng(7))
    np.testing.assert_array_equal(ta, tb)
    c, tc = _random_run(other, 3, "angled", 40, np.random.default_rng(8))
    assert not np.allclose(ta, tc)


def test_rendered_observation_matches_ground_truth():
    env = NavigationEnv(EnvConfig(render=True, image_size_px=128, contrast=True))
    obs = env.reset(seed=4, target="bca")
    for _ in range(20):
        obs, _, _ = env.step([1.0, 0.2])
    assert set(obs.images) == {"ap", "lat"}
    for view, image in obs.images.items():
        assert image.shape == (128, 128) and image.dtype == np.uint8
        truth = obs.ground_truth_px[view]
        tip_px = env.renderer.project(view, obs.tip_mm[None])[0]
        if len(truth):
            np.testing.assert_allclose(truth[0], tip_px, atol=1e-6)
        assert obs.target_px[view].shape == (2,)
        np.testing.assert_allclose(obs.target_px[view], env.renderer.target_px(view, env.target_point_mm()))


def test_route_projections_are_index_aligned_and_end_in_the_target_branch():
    from hardware.sim.anatomy.lumen import project_points
    from hardware.sim.anatomy.route import ROUTE_SPACING_MM, planned_route_mm

    env = NavigationEnv(EnvConfig(render=False, max_steps=5))
    obs = env.reset(seed=11, target="lcca")
    route = planned_route_mm(env.tree, "lcca")  # (R, 3)
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert np.all(steps <= ROUTE_SPACING_MM + 1e-6) and np.median(steps) > 0.8 * ROUTE_SPACING_MM
    # Starts where the wire enters (near the tip at reset), ends inside the target branch.
    assert np.linalg.norm(route[0] - obs.tip_mm) < 40.0
    vessel = env.tree["lcca"]
    end = project_points(route[-1:], vessel.centerline_mm, vessel.radius_mm)
    assert end.distance[0] < 0.5 and end.arclength[0] > 10.0
    for view, route_px in obs.route_px.items():
        assert route_px.shape == (len(route), 2)
        np.testing.assert_allclose(route_px, env._geometries[view].project(route))
    with pytest.raises(ValueError, match="no target branch"):
        planned_route_mm(env.tree, "aorta")
