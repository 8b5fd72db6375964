"""Where the guidewire is in the vessel tree, in the scripted expert's terms (hardware/sim/expert.py).

Arc lengths are along the aorta's centreline from the access point; a branch's junction is the aortic
point nearest its ostium (the first point of its centreline).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hardware.sim.anatomy.lumen import cumulative_length, project_points
from hardware.sim.anatomy.vessels import VesselTree


class AorticJunctions(NamedTuple):
    """Per branch that leaves the aorta (name -> value)."""

    arclength_mm: dict[str, float]  # the junction's aortic arc length
    ostium_dir: dict[str, np.ndarray]  # (3,) unit vector from the junction to the ostium
    leans_forward: dict[str, bool]  # the branch starts along the wire's travel, not back toward the descending aorta


def aortic_junctions(tree: VesselTree, aorta_cum: np.ndarray) -> AorticJunctions:
    """The junctions of the aorta's branches; aorta_cum (P,) is cumulative_length of its centreline."""
    aorta = tree["aorta"]
    junctions = AorticJunctions({}, {}, {})
    for name, vessel in tree.vessels.items():
        if vessel.parent != "aorta":
            continue
        proj = project_points(vessel.centerline_mm[:1], aorta.centerline_mm, aorta.radius_mm)
        junctions.arclength_mm[name] = float(proj.arclength[0])
        out = vessel.centerline_mm[0] - proj.nearest[0]
        junctions.ostium_dir[name] = out / max(np.linalg.norm(out), 1e-9)
        # Does the branch lean forward (along the wire's travel) or back toward the descending aorta? A tip
        # dipping into the mouth of a backward-leaning branch glides past its rim when pushed on.
        k = int(np.searchsorted(aorta_cum, proj.arclength[0]))
        k = min(max(k, 1), len(aorta_cum) - 1)
        tangent = aorta.centerline_mm[k] - aorta.centerline_mm[k - 1]
        tangent /= max(np.linalg.norm(tangent), 1e-9)
        start_dir = vessel.centerline_mm[min(3, len(vessel.centerline_mm) - 1)] - vessel.centerline_mm[0]
        junctions.leans_forward[name] = bool(start_dir @ tangent > 0.0)
    return junctions


def locate_tip(tree: VesselTree, tip: np.ndarray) -> tuple[str, float, float]:
    """tip (3,) mm -> (vessel it is in, depth past that branch's ostium (mm), aortic arc length of the tip)."""
    aorta = tree["aorta"]
    a_proj = project_points(tip[None], aorta.centerline_mm, aorta.radius_mm)
    best_name, best_depth = "aorta", 0.0
    best_clear = a_proj.radius[0] - a_proj.distance[0]
    for name, vessel in tree.vessels.items():
        if name == "aorta":
            continue
        proj = project_points(tip[None], vessel.centerline_mm, vessel.radius_mm)
        depth = float(proj.arclength[0])
        clear = proj.radius[0] - proj.distance[0]
        if clear > -1.0 and depth > 1.0 and (clear > best_clear or best_clear < 0 or depth > 4.0):
            best_name, best_depth, best_clear = name, depth, clear
    return best_name, best_depth, float(a_proj.arclength[0])


def wire_directions(wire: np.ndarray, bend_base_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """wire (N, 3) tip first -> tip direction (3,), shaft direction (3,) behind the bend, and the point (3,)
    `bend_base_mm` along the wire where the bend starts."""
    arc = cumulative_length(wire)
    tip_dir = wire[0] - wire[min(1, len(wire) - 1)]
    tip_dir = tip_dir / max(np.linalg.norm(tip_dir), 1e-9)
    a = int(np.searchsorted(arc, bend_base_mm))
    b = int(np.searchsorted(arc, bend_base_mm + 4.0))
    a = min(a, len(wire) - 2)
    b = min(max(b, a + 1), len(wire) - 1)
    shaft = wire[a] - wire[b]
    norm = np.linalg.norm(shaft)
    shaft = shaft / norm if norm > 1e-9 else tip_dir
    return tip_dir, shaft, wire[a]
