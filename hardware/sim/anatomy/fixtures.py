"""A small hand-made vessel tree and wire polylines for tests and benchmarks of the renderer.

Not the phantom generator (hardware/sim/anatomy/phantom.py): a fixed, simple arch with the right proportions
(docs/design.md) so the renderer can be tested on its own.
"""

from __future__ import annotations

import numpy as np

from common.polyline import arc_lengths
from hardware.sim.anatomy.vessels import Vessel, VesselTree


def _arch_point(phi: float) -> np.ndarray:
    """Arch centreline: a half ellipse from the descending side (phi = 0) to the ascending side (pi)."""
    centre = np.array([0.0, 5.0, 0.0])
    return centre + np.cos(phi) * np.array([22.0, 20.0, 0.0]) + np.sin(phi) * np.array([0.0, 0.0, 35.0])


def simple_arch_tree(seed: int | None = None) -> VesselTree:
    """Descending aorta (from z = -170 mm) -> arch (top at z = 35) -> ascending aorta -> root (z = -45),
    plus LSA, LCCA and BCA rising from the top of the arch, ~2 mm centreline resolution."""
    descending = np.stack([np.full(86, 22.0), np.full(86, 25.0), np.linspace(-170.0, 0.0, 86)], axis=1)
    phis = np.linspace(0.0, np.pi, 60)
    arch = np.stack([_arch_point(p) for p in phis])[1:]
    ascending = np.stack([np.full(23, -22.0), np.full(23, -15.0), np.linspace(0.0, -45.0, 23)], axis=1)[1:]
    aorta_pts = np.vstack([descending, arch, ascending])  # (N, 3)
    # Radius 11 mm on the descending side growing to 14.5 mm at the root.
    arc = arc_lengths(aorta_pts)
    aorta_r = 11.0 + 3.5 * np.clip((arc - arc[-1] * 0.55) / (arc[-1] * 0.45), 0.0, 1.0)
    vessels = {"aorta": Vessel("aorta", aorta_pts, aorta_r, None)}
    # (name, arch angle, direction, radius): LSA first from the descending side, then LCCA, then BCA.
    for name, phi, direction, radius in (
        ("lsa", 0.30 * np.pi, (0.45, 0.15, 1.0), 5.0),
        ("lcca", 0.48 * np.pi, (0.12, -0.05, 1.0), 4.0),
        ("bca", 0.66 * np.pi, (-0.35, -0.1, 1.0), 6.0),
    ):
        on_arch = _arch_point(phi)
        arch_r = 11.0 + 1.5 * phi / np.pi
        d = np.asarray(direction) / np.linalg.norm(direction)
        ostium = on_arch + np.array([0.0, 0.0, 1.0]) * arch_r
        # Leave the arch upwards, bending gently towards the branch direction over 80 mm.
        s = np.linspace(0.0, 80.0, 41)[:, None]
        blend = np.clip(s / 30.0, 0.0, 1.0)
        heading = (1 - blend) * np.array([0.0, 0.0, 1.0]) + blend * d
        heading /= np.linalg.norm(heading, axis=1, keepdims=True)
        steps = np.vstack([[0.0, 0.0, 0.0], np.cumsum(heading[:-1] * 2.0, axis=0)])
        pts = ostium + steps
        vessels[name] = Vessel(name, pts, np.full(len(pts), radius), "aorta")
    return VesselTree(vessels, seed)


def wire_along(tree: VesselTree, branch: str = "lcca", *, into_branch_mm: float = 25.0,
               spacing_mm: float = 2.0, length_mm: float = 400.0) -> np.ndarray:
    """A wire polyline (N, 3), tip first, following the aorta centreline from the descending access and
    `into_branch_mm` into `branch` (an idealised wire position inside the lumen)."""
    aorta = np.asarray(tree["aorta"].centerline_mm, float)
    vessel = tree[branch]
    ostium = np.asarray(vessel.centerline_mm[0], float)
    k = int(np.argmin(np.linalg.norm(aorta - ostium, axis=1)))
    path = np.vstack([aorta[: k + 1], vessel.centerline_mm])
    arc = arc_lengths(path)
    branch_start = arc[k + 1]
    tip_s = min(arc[-1], branch_start + into_branch_mm)
    s = np.arange(tip_s, max(0.0, tip_s - length_mm), -spacing_mm)
    return np.stack([np.interp(s, arc, path[:, i]) for i in range(3)], axis=1)
