"""Tiny stand-ins for the simulator, the shape model and the policy, used only by the console tests while
(or where) the real parts are not needed. They live in an importable module so `spawn` workers can load them.
"""

from __future__ import annotations

import contextlib
import threading
import time
from types import SimpleNamespace

import numpy as np

from console.control.plant import TickResult
from console.messages import FrameMsg

SIZE = 128


@contextlib.contextmanager
def grbl_control_loop(board, rate_hz: float = 20.0):
    """The console's control loop on a thread, driving the fake GRBL `board`: yields (loop, channels) once
    connected; shuts the loop down after."""
    from console.control.channels import make_channels
    from console.control.config import ControlConfig
    from console.control.loop import ControlLoop

    channels = make_channels()
    loop = ControlLoop(ControlConfig(robot="grbl", serial_port=board.port, rate_hz=rate_hz), channels)
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: loop.plant is not None, 20, "the GRBL connection")
        yield loop, channels
    finally:
        channels.shutdown.set()
        thread.join(timeout=5)
        for q in (channels.commands, channels.status, channels.events, channels.frames):
            q.cancel_join_thread()


def wait_for(predicate, timeout_s=10.0, what="condition"):
    """Poll predicate() every 50 ms until it is true; AssertionError naming `what` after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class ToyPlant:
    """A straight 'wire' drawn from the bottom centre upwards; its length is the inserted length."""

    lockstep = False
    steps = 0
    default_rate_hz = 20.0

    def __init__(self, config) -> None:
        self.config = config
        self.inserted_mm = 0.0
        self.rotation_deg = 0.0
        self.frame_id = 0
        self.target = config.target
        self.seed = config.seed

    def new_episode(self, seed: int, target: str, wire: str) -> None:
        self.seed = seed
        self.steps = 0
        self.inserted_mm = 0.0
        self.rotation_deg = 0.0
        self.target = target

    def _image(self) -> np.ndarray:
        image = np.full((SIZE, SIZE), 180, np.uint8)
        length = int(min(SIZE - 10, 10 + self.inserted_mm))
        image[SIZE - length:SIZE, SIZE // 2 - 1:SIZE // 2 + 1] = 40
        return image

    def tick(self, action, source="operator"):
        import time

        if action is not None:
            self.inserted_mm = max(0.0, self.inserted_mm + 2.0 * float(action[0]))
            self.rotation_deg += 15.0 * float(action[1])
            self.steps += 1
        self.frame_id += 1
        image = self._image()
        truth = self.config.ground_truth_out  # as the simulator: no target or route with --marks operator
        marks = {"ap": np.array([SIZE / 2, 5.0]), "lat": np.array([SIZE / 2, 5.0])} if truth else {}
        frame = FrameMsg(self.frame_id, time.monotonic(), {"ap": image, "lat": image.copy()}, target=self.target,
                         target_px=marks, distance_to_target_mm=max(0.0, 100.0 - self.inserted_mm),
                         inserted_mm=self.inserted_mm, rotation_deg=self.rotation_deg, tip_force_n=0.0,
                         sim_time_s=self.frame_id * 0.05, step_index=self.steps, episode_seed=self.seed)
        return TickResult(connected=True, state="Idle" if action is None else "Jog", advance_mm=self.inserted_mm,
                          rotate_deg=self.rotation_deg, frame=frame if self.config.publish_frames else None, target=self.target,
                          distance_to_target_mm=frame.distance_to_target_mm, tip_force_n=0.0)

    def start_frames(self, publish, shutdown, request=None) -> None:
        pass  # frames come with every tick

    def stop_now(self) -> bool:
        return False

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


def make_toy_plant(config):
    return ToyPlant(config)


class ToyPredictor:
    """Finds the dark column's top end as the tip."""

    def predict(self, image):
        h, w = np.asarray(image).shape[:2]
        rows = np.where((np.asarray(image) < 100).any(axis=1))[0]
        top = float(rows.min()) if rows.size else float(h - 1)
        curve = np.stack([np.full(8, w / 2), np.linspace(top, h - 1, 8)], axis=1)
        att = np.zeros((16, 16), np.float32)
        att[min(15, int(top) * 16 // np.asarray(image).shape[0]), 8] = 1.0
        return SimpleNamespace(curve_px=curve, control_points_px=curve[::2], tip_px=curve[0], eos_confidence=0.95,
                               valid=True, encoder_attention=att, cross_attention=np.stack([att, att]),
                               pooled_features=np.zeros(4, np.float32), latency_ms=0.1)


def make_toy_predictor(config):
    return ToyPredictor()


class ToyPolicy:
    """Always advances at half speed (enough to see the wire move)."""

    views = ("ap",)

    def __init__(self) -> None:
        self.target = None

    def reset(self, target: str, wire: str = "angled") -> None:
        self.target = target

    def set_driving(self, active: bool) -> None:
        pass

    def act(self, observation):
        return np.array([0.5, 0.0])


def make_toy_policy(config):
    return ToyPolicy()


class MarkedTargetPolicy(ToyPolicy):
    """Acts only on a marked target, and its action says where the target was: (x, y) / SIZE in AP."""

    def act(self, observation):
        from common.agent import AgentRefusal

        if "ap" not in observation.target_px:
            raise AgentRefusal("target site not marked in plane(s) ['ap']")
        return np.asarray(observation.target_px["ap"], float) / SIZE


def make_marked_target_policy(config):
    return MarkedTargetPolicy()


TOY_FACTORIES = {"plant": make_toy_plant, "predictor": make_toy_predictor, "policy": make_toy_policy}
