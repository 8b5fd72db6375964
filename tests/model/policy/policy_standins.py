"""Stand-in for the shape model in the policy tests (collection, navigate): no checkpoint needed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StandInPrediction:
    curve_px: np.ndarray  # (8, 2) px, tip first
    tip_px: np.ndarray  # (2,)
    pooled_features: np.ndarray  # (pooled_dim,)
    eos_confidence: float = 0.9
    valid: bool = True


class DarkestPixelPredictor:
    """A short vertical curve from the darkest pixel of each frame (the wire is the darkest thing in view);
    pooled features are the frame mean repeated `pooled_dim` times."""

    def __init__(self, pooled_dim: int = 6) -> None:
        self.pooled_dim = pooled_dim

    def predict_batch(self, images, attention=True):
        out = []
        for image in images:
            y, x = np.unravel_index(int(np.argmin(image)), image.shape)
            curve = np.stack([np.full(8, float(x)), np.linspace(float(y), float(y) + 40.0, 8)], axis=1)
            out.append(StandInPrediction(curve, curve[0], np.full(self.pooled_dim, float(image.mean()), np.float32)))
        return out
