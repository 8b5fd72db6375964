"""Vessel-tree data types shared by the phantom generator, the MuJoCo scene and the X-ray renderer.

Coordinates in millimetres, patient frame: +x patient left, +y posterior, +z towards the head.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BRANCH_NAMES = ("bca", "lcca", "lsa")


@dataclass(frozen=True)
class Vessel:
    name: str  # "aorta", "bca", "lcca", "lsa"
    centerline_mm: np.ndarray  # (N, 3), ordered from proximal (root/ostium) to distal
    radius_mm: np.ndarray  # (N,)
    parent: str | None = None  # name of the vessel it branches from (None for the aorta)


@dataclass(frozen=True)
class VesselTree:
    """The aorta (centreline ordered from the descending access point, over the arch, to the aortic root)
    plus its branches, each branch's centreline starting at its ostium on the aortic wall."""

    vessels: dict[str, Vessel]
    seed: int | None = None

    def __getitem__(self, name: str) -> Vessel:
        return self.vessels[name]
