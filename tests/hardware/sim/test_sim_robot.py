"""The simulated robot: moves become normalised simulator actions, one control step per tick."""

from dataclasses import dataclass

import pytest

from hardware.robot import RobotFault
from hardware.safety import SafetyConfig, SafetyLayer
from hardware.sim.robot import SimRobot, split_move


@dataclass(frozen=True)
class Info:
    inserted_mm: float
    rotation_deg: float
    tip_force_n: float


class FakeStepper:
    """Integrates actions like the simulator (2 mm, 15 deg per unit action); ends after `episode_steps`."""

    def __init__(self, episode_steps=1000, fail=False):
        self.inserted_mm = 20.0  # attribute readout (the real env has methods; both are accepted)
        self.rotation_deg = 0.0
        self.actions = []
        self.episode_steps = episode_steps
        self.fail = fail
        self.resets = 0

    def step(self, action):
        if self.fail:
            raise RuntimeError("physics exploded")
        self.actions.append(tuple(action))
        self.inserted_mm += 2.0 * action[0]
        self.rotation_deg += 15.0 * action[1]
        done = len(self.actions) >= self.episode_steps
        info = Info(self.inserted_mm, self.rotation_deg, tip_force_n=0.1 * len(self.actions))
        return {"step": len(self.actions)}, done, info

    def reset(self, seed=0):
        self.resets += 1
        self.actions.clear()
        return {"seed": seed}


def test_split_move_uses_the_fewest_equal_steps():
    assert split_move(0.0, 0.0) == []
    assert split_move(2.0, 15.0) == [(1.0, 1.0)]
    assert split_move(5.0, 0.0) == [(5.0 / 6.0, 0.0)] * 3
    assert split_move(0.5, -45.0) == [(0.25 / 3.0, -1.0)] * 3
    with pytest.raises(ValueError, match="finite"):
        split_move(float("inf"), 0.0)


def test_move_is_queued_and_ticked_one_control_step_at_a_time():
    stepper = FakeStepper()
    robot = SimRobot(stepper, step_when_idle=False)
    with robot:
        robot.move(3.0, -15.0)
        assert robot.status().state == "Jog" and robot.pending_steps == 2
        assert stepper.actions == []  # move() does not step by itself
        robot.tick()
        assert stepper.actions == [(0.75, -0.5)]
        assert robot.run_until_idle() == 1
        status = robot.status()
        assert status.state == "Idle" and status.position_known
        assert status.advance_mm == pytest.approx(23.0) and status.rotate_deg == pytest.approx(-15.0)
        assert robot.tip_force_n == pytest.approx(0.2)
        assert robot.tick() is None  # idle and not stepping when idle


def test_idle_ticks_step_with_zero_action_and_call_back():
    stepper = FakeStepper()
    seen = []
    robot = SimRobot(stepper)
    robot.on_step.append(lambda obs, done, info: seen.append(obs["step"]))
    robot.connect()
    robot.tick()
    robot.move_action((0.5, 0.0))
    robot.tick()
    assert stepper.actions == [(0.0, 0.0), (0.5, 0.0)]
    assert seen == [1, 2]


def test_stop_drops_queued_motion_and_emergency_stop_latches():
    stepper = FakeStepper()
    robot = SimRobot(stepper, step_when_idle=False)
    robot.connect()
    robot.move(10.0, 0.0)
    robot.tick()
    robot.stop()
    assert robot.run_until_idle() == 0 and len(stepper.actions) == 1
    robot.move(4.0, 0.0)
    robot.emergency_stop()
    assert robot.status().state == "Alarm" and "emergency stop" in robot.status().alarm
    assert robot.tick() is None and len(stepper.actions) == 1
    with pytest.raises(RobotFault, match="emergency stop latched"):
        robot.move(1.0, 0.0)
    robot.unlock()
    robot.move(1.0, 0.0)
    robot.run_until_idle()
    assert stepper.actions[-1] == (0.5, 0.0)


def test_episode_end_drops_motion_until_reset():
    stepper = FakeStepper(episode_steps=2)
    robot = SimRobot(stepper, step_when_idle=False)
    robot.connect()
    robot.move(10.0, 0.0)
    assert robot.run_until_idle() == 2
    assert robot.status().state == "Done" and robot.pending_steps == 0
    robot.move(1.0, 0.0)
    assert robot.pending_steps == 0
    assert robot.reset(seed=3) == {"seed": 3}
    assert robot.status().state == "Idle"
    robot.move(1.0, 0.0)
    assert robot.pending_steps == 1


def test_simulator_failure_is_a_robot_fault():
    robot = SimRobot(FakeStepper(fail=True))
    robot.connect()
    robot.move(1.0, 0.0)
    with pytest.raises(RobotFault, match="physics exploded"):
        robot.tick()
    assert "physics exploded" in robot.status().alarm
    with pytest.raises(RobotFault):
        robot.move(1.0, 0.0)


def test_not_connected_and_wrong_stepper():
    robot = SimRobot(FakeStepper())
    with pytest.raises(RobotFault, match="not connected"):
        robot.move(1.0, 0.0)
    assert robot.status().state == "Disconnected"
    with pytest.raises(TypeError, match="step"):
        SimRobot(object())


def test_behind_the_safety_layer():
    stepper = FakeStepper()
    robot = SimRobot(stepper, step_when_idle=False)
    safety = SafetyLayer(robot, SafetyConfig(), watchdog_thread=False)
    with safety:
        safety.move(10.0, 0.0, source="policy")  # clamped to one 2 mm step
        robot.run_until_idle()
    assert stepper.actions == [(1.0, 0.0)]


def test_drives_the_real_simulator_wire():
    pytest.importorskip("mujoco")
    from hardware.sim.env import EnvConfig, NavigationEnv

    env = NavigationEnv(EnvConfig(render=False, random_initial_rotation=False, max_steps=50))
    robot = SimRobot(env, step_when_idle=False)
    robot.reset(seed=0, target="bca", wire="angled")
    robot.connect()
    start = robot.status()
    robot.move(3.0, 15.0)  # two control steps of (0.75, 0.5)
    assert robot.run_until_idle() == 2
    end = robot.status()
    observation, done, info = robot.last_step
    assert end.advance_mm - start.advance_mm == pytest.approx(3.0, abs=0.5)
    assert end.rotate_deg - start.rotate_deg == pytest.approx(15.0, abs=8.0)
    assert info.commanded_advance_mm == pytest.approx(1.5)
    assert info.inserted_mm == pytest.approx(end.advance_mm)
    assert robot.tip_force_n == info.tip_force_n
