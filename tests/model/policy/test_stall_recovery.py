"""The pull-back rule run beside the learned policy (model/policy/stall_recovery.py) in navigate and the console."""

from __future__ import annotations

import numpy as np
import pytest

from model.policy.stall_recovery import StallRecovery

TURN = np.array([0.0, 1.0])  # what a policy caught on a rim does: turn in place


def test_a_wire_standing_still_is_pulled_back_then_handed_back():
    rule = StallRecovery(stall_steps=5, pull_back_mm=6.0)
    inserted = 120.0
    for _ in range(4):
        np.testing.assert_array_equal(rule.filter(inserted, TURN), TURN)
    np.testing.assert_array_equal(rule.filter(inserted + 0.5, TURN), [-1.0, 0.5])  # 5th still step: pull back
    assert rule.recoveries == 1 and rule.phase == "pull back"
    taken = []
    inserted += 0.5
    while True:
        inserted -= 2.0  # the robot executes the pull-back, 2 mm a step
        action = rule.filter(inserted, TURN)
        taken.append(action[0])
        if action[0] != -1.0:
            break
    assert taken[:-1] == [-1.0, -1.0] and rule.phase is None  # 6 mm back, then the policy again
    # the stall count starts afresh: it takes another 5 still steps
    for _ in range(3):
        np.testing.assert_array_equal(rule.filter(inserted, TURN), TURN)
    assert rule.recoveries == 1


def test_a_moving_wire_or_a_policy_without_the_rule_is_left_alone():
    rule = StallRecovery(stall_steps=5)
    for k in range(40):  # advancing 1 mm a step, or pulling back on its own: never a stall
        np.testing.assert_array_equal(rule.filter(100.0 + (k if k < 20 else 40 - k), TURN), TURN)
    assert rule.recoveries == 0
    off = StallRecovery(stall_steps=0)
    for _ in range(100):
        np.testing.assert_array_equal(off.filter(100.0, TURN), TURN)
    with pytest.raises(ValueError, match="stall_steps"):
        StallRecovery(stall_steps=-1)


class _Robot:
    """Executes actions the way the simulator's robot does: 2 mm and 15 degrees a step at full command."""

    def __init__(self, inserted_mm: float, rotation_deg: float) -> None:
        self.inserted_mm, self.rotation_deg = inserted_mm, rotation_deg

    def execute(self, action: np.ndarray) -> None:
        self.inserted_mm += 2.0 * float(action[0])
        self.rotation_deg += 15.0 * float(action[1])


def test_the_reapproach_turns_to_the_next_bend_and_pushes_past_where_the_wire_stood_still():
    rule = StallRecovery(stall_steps=5, pull_back_mm=6.0, reapproach=True, turn_offsets_deg=(90.0, -90.0), pass_mm=3.0)
    robot = _Robot(120.0, 0.0)
    log = []  # (phase, inserted_mm, rotation_deg) seen at each step
    for _ in range(60):  # a policy that only ever turns in place, caught on a rim at 120 mm
        action = rule.filter(robot.inserted_mm, TURN, robot.rotation_deg)
        log.append((rule.phase, robot.inserted_mm, robot.rotation_deg))
        robot.execute(action)
        if len(log) > 5 and rule.phase is None:
            break
    phases = [p for p, _, _ in log]
    assert [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p] == [None, "pull back", "turn", "push",
                                                                                None]
    stall_rotation_deg = log[phases.index("pull back")][2]  # where the wire stood still, turning in place
    first_push = phases.index("push")
    assert min(m for p, m, _ in log if p == "pull back") <= 120.0 - 6.0 + 2.0  # pulled back 6 mm
    assert abs(log[first_push][2] - (stall_rotation_deg + 90.0)) <= 10.0  # turned to the first offset
    assert robot.inserted_mm >= 123.0 and log[-1][1] >= 123.0  # pushed 3 mm past the stall point, then handed back
    # the next stall tries the next offset, -90 degrees from where that one stood still
    for _ in range(5):
        stood_still_at_deg = robot.rotation_deg
        robot.execute(rule.filter(robot.inserted_mm, np.zeros(2), robot.rotation_deg))
        if rule.phase == "pull back":
            break
    assert rule.recoveries == 2
    assert rule._turn_to_deg == pytest.approx(stood_still_at_deg - 90.0)


def test_a_blocked_recovery_hands_back_and_without_the_rotation_encoder_only_pulls_back():
    rule = StallRecovery(stall_steps=3, pull_back_mm=4.0, reapproach=True, phase_max_steps=5)
    phases = []
    for _ in range(30):  # the wire never moves, whatever is commanded (at the insertion limit, jammed)
        rule.filter(10.0, TURN, 0.0)
        phases.append(rule.phase)
    assert max(len(run) for run in "".join("p" if p else "." for p in phases).split(".")) <= 3 * 6
    assert rule.recoveries >= 2  # every phase ended on its step limit and the policy drove again in between
    no_encoder = StallRecovery(stall_steps=3, pull_back_mm=4.0, reapproach=True)
    robot, seen = _Robot(100.0, 0.0), []
    for _ in range(12):
        action = no_encoder.filter(robot.inserted_mm, np.zeros(2))
        seen.append(no_encoder.phase)
        robot.execute(action)
    assert "pull back" in seen and "turn" not in seen and "push" not in seen


def test_going_back_and_forth_over_the_same_rim_counts_as_a_stall_when_asked():
    cycle = [130.0 + 2.0 * k for k in range(8)] + [144.0 - 2.0 * k for k in range(8)]  # 130 -> 144 -> 130 mm
    plain = StallRecovery(stall_steps=10)
    watching = StallRecovery(stall_steps=10, no_progress_steps=20)
    fired_at = None
    for step in range(100):
        inserted = cycle[step % len(cycle)]
        plain.filter(inserted, TURN)  # never within 2 mm for 10 steps: the still rule alone never fires
        if watching.filter(inserted, TURN)[0] == -1.0 and fired_at is None:
            fired_at = step
    assert plain.recoveries == 0
    assert fired_at == 7 + 20  # the deepest point (144 mm) came at step 7; 20 steps later without getting deeper
    pushing = StallRecovery(stall_steps=10, no_progress_steps=20)
    for step in range(100):  # a wire that keeps getting deeper, even slowly, is left alone
        np.testing.assert_array_equal(pushing.filter(100.0 + 0.6 * step, TURN), TURN)
    assert pushing.recoveries == 0
    with pytest.raises(ValueError, match="no_progress_steps"):
        StallRecovery(stall_steps=10, no_progress_steps=-1)


def test_console_agent_and_navigate_agent_run_the_checkpoints_rule():
    from policy_standins import StandInPrediction

    from console.inference_worker import console_agent, policy_answer
    from console.messages import FrameMsg
    from model.policy.agents import SplineAgent
    from model.policy.config import PolicyConfig
    from model.policy.network import build_network
    from model.policy.spline_policy import SplinePolicy

    cfg = PolicyConfig(hidden=16, layers=1, stall_recovery_steps=3)
    policy = SplinePolicy(cfg, build_network(cfg).eval(), {})
    assert SplineAgent(policy, state="gt").recovery.stall_steps == 3
    runner = console_agent(policy)
    runner.reset("bca")
    curve = np.stack([np.full(8, 100.0), np.linspace(120.0, 200.0, 8)], axis=1)
    raw = {v: StandInPrediction(curve, curve[0], np.zeros(0, np.float32)) for v in ("ap", "lat")}
    images = {v: np.zeros((256, 256), np.uint8) for v in ("ap", "lat")}
    target = {v: np.array([150.0, 20.0]) for v in ("ap", "lat")}

    def still_frames(count: int) -> list:
        return [policy_answer(runner, FrameMsg(i, 0.0, images, "bca", target, inserted_mm=80.0, rotation_deg=0.0),
                              raw, None) for i in range(count)]

    still_frames(5)  # IDLE / TELEOP: the policy answers but does not drive, so the wire standing still is fine
    assert runner.recovery.recoveries == 0
    runner.set_driving(True)  # AUTONOMOUS
    actions = still_frames(3)
    np.testing.assert_array_equal(actions[-1], [-1.0, 0.5])  # third frame at the same insertion: pull back
    assert runner.recovery.recoveries == 1 and runner.rule_phase == "pull back"  # the status line says so
    runner.set_driving(False)  # an override ends the pull-back at once
    assert runner.recovery.phase is None and runner.rule_phase is None
    runner.reset("bca")
    assert runner.recovery.phase is None and runner.recovery.recoveries == 0
