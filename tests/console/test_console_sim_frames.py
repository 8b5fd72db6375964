"""The simulated fluoroscope on demand (the console's mode): the real MuJoCo simulator in the control loop,
frames to the screen at its frame rate whether or not the model asks, one frame per request of the model,
never faster than the frame rate, a physics step's own frame first (to the model as to the screen)."""

from __future__ import annotations

import contextlib
import queue
import threading
import time

import numpy as np
import pytest
from console_standins import wait_for

from console.control.channels import make_channels
from console.control.config import ControlConfig
from console.control.loop import ControlLoop
from console.messages import LiveFrame, MoveRequest

FPS = 20.0


@contextlib.contextmanager
def running_sim(**config):
    channels = make_channels()
    loop = ControlLoop(ControlConfig(frames_on_demand=True, fluoro_fps=FPS, seed=500000, **config), channels)
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    wait_for(lambda: loop.plant is not None and loop.plant._frame_thread is not None, 120, "the simulator")
    try:
        yield loop, channels
    finally:
        channels.shutdown.set()
        thread.join(timeout=10)


@pytest.fixture()
def sim_loop():
    with running_sim() as running:
        yield running


def test_with_operator_marks_the_simulator_sends_frames_without_its_target_route_or_distance():
    with running_sim() as (_, channels):
        channels.frame_request.set()
        truth = _frame(channels)
    assert set(truth.target_px) == set(truth.route_px) == {"ap", "lat"} and truth.distance_to_target_mm > 0
    with running_sim(ground_truth_out=False) as (loop, channels):
        channels.frame_request.set()
        frame = _frame(channels)
        live = channels.display_frames.get(timeout=10).frame
        status = channels.status.get(timeout=10)
    for seen in (frame, live):
        assert seen.target_px == {} and seen.route_px == {} and seen.distance_to_target_mm is None
        assert seen.episode_seed == 500000 and set(seen.images) == {"ap", "lat"}
        assert seen.inserted_mm is not None  # the robot's own position stays (its encoders)
    assert status.distance_to_target_mm is None
    assert np.array_equal(frame.images["ap"].shape, truth.images["ap"].shape)


def _frame(channels, timeout_s=10.0):
    return channels.frames.get(timeout=timeout_s)


def test_frames_come_on_request_at_most_at_the_frame_rate(sim_loop):
    loop, channels = sim_loop
    with pytest.raises(queue.Empty):
        channels.frames.get(timeout=0.5)  # nobody asked: nothing goes to the model
    acquired = []
    for _ in range(4):
        asked = time.monotonic()
        channels.frame_request.set()
        frame = _frame(channels)
        assert frame.acquired_s >= asked  # acquired after the request, not taken from a queue
        acquired.append(frame.acquired_s)
        assert set(frame.images) == {"ap", "lat"} and frame.images["ap"].dtype == np.uint8
    with pytest.raises(queue.Empty):
        channels.frames.get(timeout=0.3)  # one frame per request
    gaps = np.diff(acquired)
    assert np.all(gaps >= 1.0 / FPS - 0.01), gaps  # the imager's rate is a ceiling (render time may vary)


def test_a_physics_step_shows_its_own_frame_next(sim_loop):
    loop, channels = sim_loop
    channels.frame_request.set()
    first = _frame(channels)
    steps = loop.plant.steps
    channels.commands.put(MoveRequest((1.0, 0.0), "operator", time.monotonic()))
    wait_for(lambda: loop.plant.steps > steps, 30, "a physics step")
    # The wire settles for a few steps, then physics pauses; nobody asked for a frame meanwhile.
    settled = []
    wait_for(lambda: settled.append(loop.plant.steps) or settled[-12:].count(settled[-1]) == 12, 30, "physics to pause")
    snapshot = loop.plant.snapshot
    channels.frame_request.set()
    frame = _frame(channels)
    assert frame.step_index == snapshot.step_index > first.step_index
    # Exactly the env's own rendering of that step (what `splineformer navigate` gives the policy).
    assert np.array_equal(frame.images["ap"], snapshot.step_images["ap"])
    assert frame.inserted_mm > first.inserted_mm


def _drain(q) -> list:
    items = []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items


def test_the_screen_gets_frames_at_the_frame_rate_while_the_model_asks_for_none(sim_loop):
    loop, channels = sim_loop
    _drain(channels.display_frames)
    shown = []
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            shown.append(channels.display_frames.get(timeout=0.2))
    assert all(isinstance(item, LiveFrame) and set(item.frame.images) == {"ap", "lat"} for item in shown)
    assert len(shown) >= 5, len(shown)  # frames keep coming for the screen (20/s here; >= 5 on a loaded machine)
    acquired = [item.frame.acquired_s for item in shown]
    gaps = np.diff(acquired)  # stamped at each acquisition's start, paced from it: a slow render delays no stamp
    assert np.mean(gaps) >= 1.0 / FPS - 0.002 and np.all(gaps >= 0.5 / FPS), gaps  # never faster than the imager
    assert len({item.frame.frame_id for item in shown}) == len(shown)  # each a new acquisition
    with pytest.raises(queue.Empty):
        channels.frames.get_nowait()  # and none went to the model, which did not ask


def test_a_requested_frame_goes_to_the_model_and_to_the_screen(sim_loop):
    loop, channels = sim_loop
    channels.frame_request.set()
    frame = _frame(channels)
    seen: list = []
    wait_for(lambda: seen.extend(_drain(channels.display_frames)) or frame.frame_id in {i.frame.frame_id for i in seen},
             5, "the model's frame on the screen's queue")
