import json

import numpy as np
import pytest

from console.cli import main
from hardware.sim.env import EnvConfig, NavigationEnv
from hardware.sim.expert import ExpertConfig, ScriptedExpert
from hardware.sim.trials import format_table, run_trial, summarize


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


def test_trial_summary_counts_one_success_and_one_timeout_of_the_expert():
    # Anatomy 3, BCA: the expert reaches it (test_expert_reaches_the_bca); within 5 steps it cannot.
    reached = _expert_trial(max_steps=250)
    cut_short = _expert_trial(max_steps=5)
    assert reached.success and reached.reason == "success" and reached.path_length_mm > 10.0
    assert not cut_short.success and cut_short.steps == 5
    assert 0.0 <= reached.safe_steps <= 1.0
    summary = summarize([reached, cut_short], "expert")
    assert summary["trials"] == 2 and summary["successes"] == 1 and summary["success_rate"] == 0.5
    assert summary["time_s"]["mean"] == pytest.approx(reached.time_s)  # time to target: successes only
    assert summary["path_length_mm"]["mean"] == pytest.approx((reached.path_length_mm + cut_short.path_length_mm) / 2)
    assert summary["end_reasons"]["success"] == 1 and sum(summary["end_reasons"].values()) == 2
    assert "50.0 % (1/2)" in format_table(summary)


def _expert_trial(max_steps: int):
    env = NavigationEnv(EnvConfig(render=False, max_steps=max_steps))
    return run_trial(env, ScriptedExpert(env), seed=3, target="bca", wire="angled")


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


def _drive_until(env, expert, obs, condition, what: str, max_steps: int = 200):
    """Let the expert drive until `condition()` holds right after it chose an action; the observation then."""
    for _ in range(max_steps):
        action = expert.act(obs)
        if condition():
            return obs
        obs, done, _ = env.step(action)
        assert not done, f"the episode ended before {what}"
    pytest.fail(f"timed out waiting for {what}")


def test_expert_passes_a_close_ostium_before_engaging_and_gives_up_a_stalled_engagement():
    # Anatomy 10019: the LSA's junction lies 8 mm before the LCCA's. The LSA is avoided like any other
    # ostium; engaging the LCCA starts once past the LSA's rim.
    env = NavigationEnv(EnvConfig(render=False, max_steps=200))
    expert = ScriptedExpert(env)
    obs = env.reset(seed=10019, target="lcca")
    expert.reset("lcca", "angled")
    lsa_s, lcca_s = expert._junction_s["lsa"], expert._junction_s["lcca"]
    assert 0 < lcca_s - lsa_s < 10.0
    assert expert._engage_from_s == pytest.approx(min(lsa_s + float(env.tree["lsa"].radius_mm[0]) + 1.0,
                                                      lcca_s - 2.0))
    obs = _drive_until(env, expert, obs, lambda: expert._engage_steps == 1, "the expert to engage the LCCA")
    _, _, aorta_s = expert.locate(obs.tip_mm)
    assert aorta_s > expert._engage_from_s > lsa_s
    # The tip stays where it is (a stalled engagement): after engage_max_steps the expert pulls back.
    actions = [expert.act(obs) for _ in range(expert.config.engage_max_steps)]
    assert all(a[0] > -1.0 for a in actions[:-1])
    np.testing.assert_allclose(actions[-1], [-1.0, expert.config.retreat_rotate])
    assert expert._retreat_until == pytest.approx(lcca_s - expert.config.retreat_mm)


def test_expert_pulls_back_from_a_rim_it_cannot_pass():
    # Anatomy 12150, LCCA: the tip has to pass the LSA's ostium first. Held where it is while passing it (caught
    # on the rim), the expert pulls back after avoid_max_steps and re-approaches with the next bend orientation.
    env = NavigationEnv(EnvConfig(render=False, max_steps=200))
    expert = ScriptedExpert(env)
    obs = env.reset(seed=12150, target="lcca")
    expert.reset("lcca", "angled")
    obs = _drive_until(env, expert, obs, lambda: expert._avoiding, "the expert to pass a non-target ostium")
    _, _, aorta_s = expert.locate(obs.tip_mm)
    attempts = expert._attempts
    pulled_back_at = None
    for k in range(3 * expert.config.avoid_max_steps):
        action = expert.act(obs)
        if expert._attempts > attempts:
            pulled_back_at = k
            break
    assert pulled_back_at is not None, "the expert never gave up the stalled pass"
    assert pulled_back_at >= expert.config.avoid_max_steps - 1  # not before the stall has lasted
    np.testing.assert_allclose(action, [-1.0, expert.config.retreat_rotate])
    assert expert._attempts == attempts + 1  # the next approach uses another bend orientation
    assert expert._retreat_until == pytest.approx(aorta_s - expert.config.retreat_mm)


def _lcca_steps(env, expert, seed: int, max_steps: int) -> tuple[int | None, int]:
    """Steps until the expert reaches the LCCA (None: not within max_steps), and how many of its pushes were
    made while passing an ostium with the bend not yet turned away from it."""
    obs = env.reset(seed=seed, target="lcca")
    expert.reset("lcca", "angled")
    blind = 0
    for k in range(max_steps):
        action = expert.act(obs)
        blind += int(expert._avoiding and 0.0 < action[0] == expert.config.avoid_blind_push)
        obs, done, info = env.step(action)
        if done:
            return (k + 1 if info.reason == "success" else None), blind
    return None, blind


def test_expert_pushes_past_a_rim_its_bend_cannot_turn_away_from():
    # Anatomy 12244: the LSA's junction 9 mm before the LCCA's. Turning the bend in place at the LSA's rim, the
    # expert stays caught there (the default before avoid_blind_push) or frees itself only later (how long it stays
    # caught varies with the CPU's floating point: 104 steps on one machine, never within 150 on another);
    # pushing on while it turns, it glides past sooner.
    env = NavigationEnv(EnvConfig(render=False, max_steps=400))
    assert ScriptedExpert(env).config.avoid_blind_push == 1.0
    reached, blind_pushes = _lcca_steps(env, ScriptedExpert(env), 12244, 150)
    assert reached is not None and blind_pushes > 0
    reached_turning_in_place, _ = _lcca_steps(env, ScriptedExpert(env, ExpertConfig(avoid_blind_push=0.0)), 12244, 150)
    assert reached_turning_in_place is None or reached_turning_in_place > reached
