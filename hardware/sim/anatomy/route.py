"""The planned route to a target branch, as drawn on a roadmap: aorta centreline from the access point to the
target's junction, then the target branch's first centimetres.

The route is sampled at a fixed 3-D spacing (`ROUTE_SPACING_MM`), so its projections into the AP and lateral
planes are index-aligned: point i of one view and point i of the other are the same 3-D point. The policy
uses that to find the route point nearest the tip in both planes at once (model/policy/features.py).
"""

from __future__ import annotations

import numpy as np

from hardware.sim.anatomy.lumen import cumulative_length, project_points
from hardware.sim.anatomy.vessels import VesselTree

ROUTE_SPACING_MM = 1.0  # distance between consecutive route points (3-D)
ROUTE_BRANCH_DEPTH_MM = 30.0  # how far into the target branch the route goes


def planned_route_mm(tree: VesselTree, target: str, *, spacing_mm: float = ROUTE_SPACING_MM,
                     branch_depth_mm: float = ROUTE_BRANCH_DEPTH_MM) -> np.ndarray:
    """(R, 3) route points, access end first, `spacing_mm` apart along the route."""
    if target not in tree.vessels or target == "aorta":
        raise ValueError(f"no target branch {target!r} in the vessel tree")
    aorta = tree["aorta"].centerline_mm
    branch = tree[target].centerline_mm
    junction_s = float(project_points(branch[:1], aorta, tree["aorta"].radius_mm).arclength[0])
    aorta_cum = cumulative_length(aorta)
    keep = aorta_cum < junction_s
    branch_cum = cumulative_length(branch)
    branch_keep = branch_cum <= branch_depth_mm
    path = np.concatenate([aorta[keep], branch[branch_keep]], axis=0)
    cum = cumulative_length(path)
    s = np.arange(0.0, cum[-1] + 1e-9, spacing_mm)
    return np.stack([np.interp(s, cum, path[:, k]) for k in range(3)], axis=1)  # (R, 3)
