"""DART / DAgger collection in the real simulator, and the learned agents in the loop (short episodes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_standins import DarkestPixelPredictor

from common.formats.demos import read_episodes
from model.policy.agents import SplineAgent
from model.policy.collect import CollectConfig, collect
from model.policy.config import PolicyConfig
from model.policy.episodes import load_episode_records
from model.policy.frame_states import FrameStates, cached_states
from model.policy.network import build_network
from model.policy.samples import build_policy_arrays
from model.policy.spline_policy import SplinePolicy

torch.set_num_threads(1)
SEED = 1234


@pytest.fixture(scope="module")
def env():
    from hardware.sim.env import EnvConfig, NavigationEnv

    return NavigationEnv(EnvConfig(max_steps=5))


def test_config_validation():
    with pytest.raises(ValueError, match="mode"):
        CollectConfig(seeds=(1,), mode="nonsense")
    with pytest.raises(ValueError, match="beta"):
        CollectConfig(seeds=(1,), mode="dagger", beta=2.0)
    with pytest.raises(ValueError, match="learned agent"):
        collect("/tmp/never", CollectConfig(seeds=(1,), mode="dagger"), env=object())


def test_dart_episode_labels_expert_and_executes_noise(env, tmp_path):
    config = CollectConfig(seeds=(SEED,), targets=("lcca",), mode="dart", noise_std=0.5, noise_free_fraction=0.0,
                           max_steps=5, rng_seed=3)
    stats = collect(tmp_path, config, env=env, progress=False, log=lambda m: None)
    assert stats["episodes"] == 1 and stats["steps"] == 5
    (demo,) = read_episodes(tmp_path)
    assert demo.seed == SEED and demo.target == "lcca" and demo.meta["source"] == "dart"
    labels = np.array([s.action for s in demo.steps])
    executed = np.array(demo.meta["executed_actions"])
    assert executed.shape == labels.shape == (5, 2)
    assert not np.allclose(labels, executed)  # noise was executed, the expert's action is the label
    assert set(demo.meta["target_px"]) == set(demo.meta["route_px"]) == {"ap", "lat"}
    assert (tmp_path / demo.steps[0].frame_ids["ap"]).exists()
    records = load_episode_records([tmp_path], ("ap", "lat"))
    np.testing.assert_allclose(records[0].route_px["lat"], env._route_px["lat"], atol=0.01)
    states = cached_states(records, ("ap", "lat"), state="gt")
    fs = states[tmp_path]
    assert fs.valid.any()
    route_cfg = PolicyConfig(route_features=True)
    arrays = build_policy_arrays(records, states, route_cfg)
    assert arrays.compact.shape == (5, route_cfg.compact_dim)


def test_dagger_with_shape_model_in_the_loop_caches_predictions(env, tmp_path):
    cfg = PolicyConfig(pooled_dim=6, hidden=16, layers=1)
    net = build_network(cfg)
    net.eval()
    agent = SplineAgent(SplinePolicy(cfg, net, {}), DarkestPixelPredictor())
    config = CollectConfig(seeds=(SEED,), targets=("bca",), mode="dagger", beta=0.0, max_steps=5)
    stats = collect(tmp_path, config, env=env, agent=agent, shape_checkpoint_id="fake", progress=False,
                    log=lambda m: None)
    assert stats["episodes"] == 1
    (demo,) = read_episodes(tmp_path)
    executed = np.array(demo.meta["executed_actions"])
    labels = np.array([s.action for s in demo.steps])
    assert not np.allclose(executed, labels)  # the untrained policy drove, the expert labelled
    cache = FrameStates.load(tmp_path / "cache" / "states_fake.npz")
    assert len(cache.index) == 10  # 5 steps x 2 views, predicted once in the loop
    assert cache.pooled.shape == (10, 6)
    assert agent.last is not None and set(agent.last.curves_px) == {"ap", "lat"}
    # train-policy finds every frame in the cache: no predictor needed
    records = load_episode_records([tmp_path], ("ap", "lat"))
    states = cached_states(records, ("ap", "lat"), state="predicted", predictor=None, checkpoint_id="fake")
    assert len(states[tmp_path].index) == 10


def test_dagger_handover_lets_the_expert_drive_until_close(env, tmp_path):
    cfg = PolicyConfig(hidden=16, layers=1)
    net = build_network(cfg)
    net.eval()
    agent = SplineAgent(SplinePolicy(cfg, net, {}), DarkestPixelPredictor())
    # The tip starts far (> 1 mm) from the target: with a 1 mm hand-over distance the expert drives throughout.
    config = CollectConfig(seeds=(SEED,), targets=("bca",), mode="dagger", beta=0.0, max_steps=5, handover_mm=1.0)
    collect(tmp_path, config, env=env, agent=agent, progress=False, log=lambda m: None)
    (demo,) = read_episodes(tmp_path)
    executed = np.array(demo.meta["executed_actions"])
    labels = np.array([s.action for s in demo.steps])
    assert np.allclose(executed, labels, atol=1e-3)
    assert demo.meta["handover_mm"] == 1.0
    with pytest.raises(ValueError, match="handover_mm"):
        CollectConfig(seeds=(1,), mode="dagger", handover_mm=0.0)


class _PushingAgent:
    """Always pushes straight on: a policy that never follows a pull-back."""

    last = None

    def reset(self, target, wire):
        pass

    def act(self, obs):
        return np.array([1.0, 0.0])


@pytest.mark.parametrize("forget_after", [None, 2])
def test_dagger_expert_forgets_a_pull_back_the_policy_does_not_follow(env, tmp_path, forget_after):
    from hardware.sim.expert import ScriptedExpert

    class PlansToPullBack(ScriptedExpert):
        """Decides at once to pull back to an arc length the tip never reaches (a plan the policy cannot see)."""

        def reset(self, target, wire):
            super().reset(target, wire)
            self._retreat_until = -1e9

    config = CollectConfig(seeds=(SEED,), targets=("bca",), mode="dagger", max_steps=5,
                           forget_unfollowed=forget_after)
    stats = collect(tmp_path, config, env=env, agent=_PushingAgent(), expert=PlansToPullBack(env), progress=False,
                    log=lambda m: None)
    (demo,) = read_episodes(tmp_path)
    labels = np.array([s.action for s in demo.steps])  # (5, 2)
    assert (np.array(demo.meta["executed_actions"])[:, 0] == 1.0).all()
    if forget_after is None:
        assert (labels[:, 0] == -1.0).all() and stats["forgotten_plans"] == 0
    else:
        # Two pull-backs not followed, then the state is labelled afresh: at the access the expert pushes.
        assert (labels[:2, 0] == -1.0).all() and (labels[2:, 0] > 0).all()
        assert demo.meta["forgotten_plans"] == stats["forgotten_plans"] == 1
    with pytest.raises(ValueError, match="forget_unfollowed"):
        CollectConfig(seeds=(1,), mode="dagger", forget_unfollowed=0)


def test_trial_metrics_and_recording(env, tmp_path):
    from hardware.sim.trials import run_trial, summarize
    from model.policy.recording import TrialRecorder

    cfg = PolicyConfig(hidden=16, layers=1)
    net = build_network(cfg)
    net.eval()
    agent = SplineAgent(SplinePolicy(cfg, net, {}), DarkestPixelPredictor())
    recorder = TrialRecorder(tmp_path, every_n_steps=2)
    result = run_trial(env, agent, seed=SEED, target="bca", wire="angled", recorder=recorder, trial=0,
                       policy_name="splineformer")
    assert result.steps == 5 and result.reason == "time_limit" and not result.success
    assert 0.0 <= result.safe_steps <= 1.0 and result.path_length_mm >= 0.0
    assert recorder.paths[0].exists() and recorder.paths[0].stat().st_size > 0
    summary = summarize([result], "splineformer")
    assert summary["success_rate"] == 0.0 and summary["time_s"]["mean"] is None
    assert summary["end_reasons"] == {"time_limit": 1}
