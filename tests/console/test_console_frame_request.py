"""The inference worker asks the simulated fluoroscope for its next frame as soon as it takes one, so that frame is
acquired while the model works on this one (no idle wait for the fluoroscope's next tick); run in a thread with a
stand-in shape model that takes 300 ms a frame."""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time

import numpy as np
from console_standins import wait_for
from slow_standins import SLOW_MODEL_S, make_slow_predictor

from console.inference_worker import InferenceChannels, InferenceConfig, InferenceLoop
from console.messages import FrameMsg
from console.signals import SharedFlag


class RecordingRequest:
    """A frame-request flag that keeps when it was set."""

    def __init__(self) -> None:
        self.set_s: list[float] = []

    def set(self) -> None:
        self.set_s.append(time.monotonic())

    def is_set(self) -> bool:
        return False


class RecordingQueue(queue.Queue):
    """A queue that keeps when it handed out an item."""

    def __init__(self) -> None:
        super().__init__()
        self.taken_s: list[float] = []

    def get(self, block=True, timeout=None):
        item = super().get(block, timeout)
        self.taken_s.append(time.monotonic())
        return item


def test_the_next_frame_is_requested_while_the_model_works_on_the_current_one():
    request, frames = RecordingRequest(), RecordingQueue()
    channels = InferenceChannels(frames=frames, results=queue.Queue(), events=queue.Queue(),
                                 commands=queue.Queue(), shutdown=SharedFlag(mp.get_context("spawn")),
                                 position=None, frame_request=request)
    loop = InferenceLoop(InferenceConfig(use_policy=False, predictor_factory=make_slow_predictor), channels)
    worker = threading.Thread(target=loop.run, daemon=True)
    worker.start()
    try:
        image = np.full((64, 64), 120, np.uint8)
        channels.frames.put(FrameMsg(1, time.monotonic(), {"ap": image, "lat": image.copy()}))
        wait_for(lambda: not channels.results.empty(), 30, "the result of frame 1")
        done_s = time.monotonic()
    finally:
        channels.shutdown.set()
        worker.join(timeout=10)
    taken_s = frames.taken_s[0]  # when the worker took frame 1
    assert done_s - taken_s >= SLOW_MODEL_S * 0.9  # the model took its time on it
    during = [t for t in request.set_s if taken_s <= t <= done_s - SLOW_MODEL_S / 2]
    assert during, "the next frame was requested only after the model was done"
