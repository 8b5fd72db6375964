"""A shape model stand-in slowed to 300 ms a frame (importable, so `spawn` workers can load it): the live
frames must not wait for it."""

from __future__ import annotations

import time

from console_standins import ToyPredictor

SLOW_MODEL_S = 0.3  # per frame, all planes


class SlowPredictor(ToyPredictor):
    def predict_batch(self, images, attention=False, attention_hw=None):
        time.sleep(SLOW_MODEL_S)
        return [self.predict(image) for image in images]


def make_slow_predictor(config):
    return SlowPredictor()
