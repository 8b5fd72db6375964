"""Frame sources: where fluoroscopy frames come from (simulator, video file, image folder, capture device)."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One acquisition: one grayscale image per plane (bi-planar sources have "ap" and "lat")."""

    frame_id: int
    time_s: float  # acquisition time (monotonic seconds for live sources, simulated seconds for the simulator)
    images: dict[str, np.ndarray]  # plane name -> (H, W) uint8
    # Optional exact ground truth (simulator only): plane name -> (K, 2) float pixels, tip first.
    ground_truth_px: dict[str, np.ndarray] = field(default_factory=dict)
    # Optional target marker per plane in pixels (simulator only): plane name -> (2,)
    target_px: dict[str, np.ndarray] = field(default_factory=dict)
    # Optional planned route per plane in pixels (simulator only; hardware/sim/anatomy/route.py): plane -> (R, 2)
    route_px: dict[str, np.ndarray] = field(default_factory=dict)
    # Optional distance from the wire tip to the target in mm (simulator only).
    distance_to_target_mm: float | None = None


class FrameSourceEnded(Exception):
    """The source has no more frames (end of a video or folder)."""


class FrameSource(abc.ABC):
    """Yields frames one at a time. `read()` raises FrameSourceEnded at the end and OSError on failure."""

    planes: tuple[str, ...] = ("ap",)

    @abc.abstractmethod
    def read(self) -> Frame: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
