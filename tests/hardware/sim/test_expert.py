import json

import numpy as np
import pytest

from console.cli import main
from hardware.sim.env import EnvConfig, NavigationEnv
from hardware.sim.expert import ScriptedExpert
from hardware.sim.trials import POLICIES, format_table, run_trial, summarize


def test_expert_reaches_the_bca():
    env = NavigationEnv(EnvConfig(render=False, max_steps=250))
    expert = ScriptedExpert(env)
    obs = env.reset(seed=3, target="bca", wire="angled")
    expert.reset("bca", "angled")
    info = None
    for _ in range(250):
        action = expert.act(obs)
        assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
        obs, done, info = env.step(action)
        if done:
            break
    assert info.success and info.reason == "success"
    assert env.is_success(obs.tip_mm)
    assert info.time_s < 25.0


def test_trial_summary_and_registry():
    env = NavigationEnv(EnvConfig(render=False, max_steps=30))
    policy = POLICIES["expert"].factory(None, env)
    result = run_trial(env, policy, seed=5, target="lcca", wire="straight")
    assert result.steps <= 30 and result.path_length_mm > 10.0
    assert 0.0 <= result.safe_steps <= 1.0
    summary = summarize([result], "expert")
    assert summary["trials"] == 1 and summary["success_rate"] in (0.0, 1.0)
    assert "success" in format_table(summary)


def test_navigate_command_json(capsys):
    assert main(["navigate", "--policy", "expert", "--target", "lcca", "--trials", "1", "--max-steps", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("policy", "target", "trials", "success_rate", "time_s", "path_length_mm", "max_force_n", "safe_steps"):
        assert key in out
    assert out["policy"] == "expert" and out["target"] == "lcca" and out["trials"] == 1
    assert set(out["time_s"]) == {"mean", "std"}


def test_navigate_command_rejects_unknown_policy(capsys):
    assert main(["navigate", "--policy", "nope", "--trials", "1"]) == 2
    assert "unknown policy 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize("wire", ["angled", "straight"])
def test_expert_runs_with_both_wires(wire):
    env = NavigationEnv(EnvConfig(render=False, max_steps=40))
    expert = ScriptedExpert(env)
    obs = env.reset(seed=8, target="lcca", wire=wire)
    expert.reset("lcca", wire)
    start = obs.inserted_mm
    for _ in range(40):
        obs, done, _ = env.step(expert.act(obs))
        if done:
            break
    assert obs.inserted_mm > start + 30.0  # it advances up the aorta
