"""The one interface every navigation agent implements: the scripted expert, the learned policies in
`splineformer navigate`, the demonstration collector and the console's autonomy alike.

An agent is reset at the start of each episode and then asked for one action per control step. The
observation holds what a real setup has (frames, the marked target site and route, the robot's
position); the simulator's observation adds its ground truth, which only the scripted expert reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What an agent sees at one control step on any source (the simulator's adds its ground truth)."""

    images: dict[str, np.ndarray]  # view -> (H, W) uint8 frame
    target_px: dict[str, np.ndarray]  # view -> (2,) target site, frame pixels
    route_px: dict[str, np.ndarray] = field(default_factory=dict)  # view -> (R, 2) planned route, frame pixels
    inserted_mm: float | None = None  # robot position; None = unknown
    rotation_deg: float | None = None
    predictions: dict[str, object] | None = None  # view -> shape prediction already made for these frames


class AgentRefusal(Exception):
    """The agent cannot act on this observation; the message says why (autonomy stops and shows it)."""


class Agent(Protocol):
    name: str

    def reset(self, target: str, wire: str = "angled") -> None:
        """A new episode toward `target` ("bca", "lcca", "lsa") with this guidewire."""

    def act(self, observation) -> np.ndarray:
        """(2,) action in [-1, 1]: translation, rotation (scaled by the robot's per-step maxima)."""
