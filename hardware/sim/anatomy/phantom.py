"""Procedural aortic-arch phantom and loader for a user's own vessel tree.

Frame (mm): +x patient left, +y posterior, +z towards the head. The aorta's centreline runs from the access
point at the bottom of the descending aorta, up, over the arch and down the ascending aorta to the root.
The branches rise from the top of the arch in the order LSA (nearest the descending side), LCCA, BCA.

Variation by seed (after stEVE's generator): arch type I, II or III (type II/III: the ascending limb drops
further, so the great vessels arise lower relative to the arch top), arch width, height and vessel diameter
each scaled by 0.7-1.3, arch-plane orientation, out-of-plane tilt, ostium positions and take-off angles.
Everything is sampled at 2 mm along the centrelines.

JSON vessel trees (`load_vessel_tree_json`)::

    {"vessels": [
        {"name": "aorta", "parent": null, "centerline_mm": [[x, y, z], ...], "radius_mm": [r, ...]},
        {"name": "bca", "parent": "aorta", "centerline_mm": [...], "radius_mm": [...]}
    ]}

The aorta must start at the access point and its first 12 mm should be straight (the introducer sheath sits
there); each branch's centreline starts at its ostium on the parent's wall. Names "bca", "lcca", "lsa" are
the navigation targets.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.sim.anatomy.lumen import project_points, resample_polyline
from hardware.sim.anatomy.vessels import Vessel, VesselTree

RESOLUTION_MM = 2.0
ARCH_TYPES = ("I", "II", "III")


@dataclass(frozen=True)
class ArchParameters:
    """The sampled shape parameters of one phantom (kept for reports and tests)."""

    arch_type: str
    width_mm: float  # horizontal distance between the descending and ascending centrelines
    height_mm: float  # rise of the arch top above the descending limb's top
    drop_mm: float  # extra drop of the ascending limb (arch types II/III)
    radius_scale: float
    plane_angle_deg: float  # orientation of the arch plane about +z
    tilt_mm: float  # out-of-plane bulge of the arch


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _sample_parameters(rng: np.random.Generator) -> ArchParameters:
    arch_type = ARCH_TYPES[int(rng.integers(len(ARCH_TYPES)))]
    radius_scale = float(rng.uniform(0.7, 1.3))
    width = 60.0 * float(rng.uniform(0.7, 1.3))
    width = max(width, (11.0 + 14.5) * radius_scale + 14.0)  # keep the two limbs apart
    height = 36.0 * float(rng.uniform(0.7, 1.3))
    height = max(height, 14.5 * radius_scale + 10.0)
    drop = {"I": 0.0, "II": float(rng.uniform(5.0, 10.0)), "III": float(rng.uniform(10.0, 18.0))}[arch_type]
    return ArchParameters(
        arch_type=arch_type,
        width_mm=width,
        height_mm=height,
        drop_mm=drop,
        radius_scale=radius_scale,
        plane_angle_deg=float(rng.uniform(30.0, 60.0)),
        tilt_mm=float(rng.uniform(-8.0, 8.0)),
    )


class _Arch:
    """Analytic aorta in arch-plane coordinates (a along descending->ascending, b out of plane, z up)."""

    def __init__(self, p: ArchParameters, descending_mm: float, ascending_mm: float) -> None:
        self.p = p
        self.descending_mm = descending_mm
        self.ascending_mm = ascending_mm
        self.r_desc = 11.0 * p.radius_scale
        self.r_asc = 14.5 * p.radius_scale

    def arch_point(self, theta: np.ndarray) -> np.ndarray:
        """theta in [0, pi]: 0 = top of the descending limb, pi = top of the ascending limb. -> (T, 3) (a, b, z)."""
        p = self.p
        theta = np.atleast_1d(theta)
        half = p.width_mm / 2.0
        a = half * (1.0 - np.cos(theta))
        # Descending half rises by height; ascending half falls by height + drop (arch types II/III).
        z = np.where(theta <= np.pi / 2, p.height_mm * np.sin(theta), p.height_mm - (p.height_mm + p.drop_mm) * (1 - np.sin(theta)))
        b = p.tilt_mm * np.sin(theta)
        return np.stack([a, b, z], axis=1)

    def radius_at_theta(self, theta: np.ndarray) -> np.ndarray:
        w = _smoothstep(np.asarray(theta) / np.pi)
        return self.r_desc * (1 - w) + self.r_asc * w

    def aorta(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense aorta centreline (N, 3) in arch coordinates and radii (N,), access point first."""
        desc_z = np.linspace(-self.descending_mm, 0.0, int(self.descending_mm / 0.5), endpoint=False)
        desc = np.stack([np.zeros_like(desc_z), np.zeros_like(desc_z), desc_z], axis=1)
        theta = np.linspace(0.0, np.pi, 720)
        arch = self.arch_point(theta)
        end = arch[-1]
        asc_z = np.linspace(0.5, self.ascending_mm, int(self.ascending_mm / 0.5))
        asc = np.stack([np.full_like(asc_z, end[0]), np.full_like(asc_z, end[1]), end[2] - asc_z], axis=1)
        points = np.concatenate([desc, arch, asc], axis=0)
        radii = np.concatenate(
            [np.full(len(desc), self.r_desc), self.radius_at_theta(theta), np.full(len(asc), self.r_asc)]
        )
        return points, radii


def _branch_centerline(ostium: np.ndarray, d0: np.ndarray, d1: np.ndarray, length_mm: float, bend_mm: float) -> np.ndarray:
    """Integrate a centreline that leaves `ostium` along d0 and turns to d1 over `bend_mm`. -> (N, 3)."""
    step = 0.5
    s = np.arange(0.0, length_mm + step / 2, step)
    w = _smoothstep(s / bend_mm)[:, None]
    dirs = d0[None] * (1 - w) + d1[None] * w
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return ostium[None] + np.concatenate([[np.zeros(3)], np.cumsum(dirs[:-1] * step, axis=0)], axis=0)


# Per branch: (theta range / pi, base radius mm, take-off lean toward the ascending side deg, lateral tilt of
# the distal direction (+ = patient left, along +x)).
_BRANCH_SPECS = {
    "lsa": ((0.36, 0.44), 5.0, (-35.0, -15.0), (0.25, 0.5)),
    "lcca": ((0.47, 0.55), 4.0, (-5.0, 15.0), (-0.1, 0.15)),
    "bca": ((0.56, 0.66), 6.0, (20.0, 45.0), (-0.5, -0.25)),
}


def generate_phantom(seed: int, *, branch_length_mm: float = 90.0, descending_mm: float = 90.0) -> VesselTree:
    """A random aortic arch with BCA, LCCA and LSA (deterministic for a seed)."""
    return _generate(seed, branch_length_mm, descending_mm)[0]


def phantom_parameters(seed: int) -> ArchParameters:
    """The arch parameters of generate_phantom(seed)."""
    return _generate(seed, 90.0, 90.0)[1]


def _generate(seed: int, branch_length_mm: float, descending_mm: float) -> tuple[VesselTree, ArchParameters]:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA0127A]))
    for _attempt in range(200):
        result = _try_generate(rng, seed, branch_length_mm, descending_mm)
        if result is not None:
            return result
    raise RuntimeError(f"could not generate a valid phantom for seed {seed}")


def _try_generate(
    rng: np.random.Generator, seed: int, branch_length_mm: float, descending_mm: float
) -> tuple[VesselTree, ArchParameters] | None:
    p = _sample_parameters(rng)
    arch = _Arch(p, descending_mm=descending_mm, ascending_mm=50.0 * float(rng.uniform(0.9, 1.1)))
    angle = np.deg2rad(p.plane_angle_deg)
    e1 = np.array([-np.cos(angle), -np.sin(angle), 0.0])  # towards patient right and anterior
    e3 = np.array([0.0, 0.0, 1.0])
    e2 = np.cross(e3, e1)
    # Centre the arch on the origin horizontally; arch top near z = +30 mm.
    origin = -0.5 * p.width_mm * e1 + np.array([0.0, 0.0, 30.0 - p.height_mm])

    def to_world(abz: np.ndarray) -> np.ndarray:
        return origin + abz[..., 0:1] * e1 + abz[..., 1:2] * e2 + abz[..., 2:3] * e3

    aorta_abz, aorta_r = arch.aorta()
    aorta_pts, aorta_r = resample_polyline(to_world(aorta_abz), aorta_r, RESOLUTION_MM)
    vessels = {"aorta": Vessel("aorta", aorta_pts, aorta_r, None)}

    ostia: dict[str, tuple[np.ndarray, float]] = {}
    for name, (theta_range, base_r, lean_range, lateral_range) in _BRANCH_SPECS.items():
        theta = np.pi * float(rng.uniform(*theta_range))
        centre = to_world(arch.arch_point(np.array([theta])))[0]
        ahead = to_world(arch.arch_point(np.array([theta + 1e-3])))[0]
        tangent = _unit(ahead - centre)
        r_aorta = float(arch.radius_at_theta(theta))
        lean = np.deg2rad(float(rng.uniform(*lean_range)))
        d0 = _unit(e3 + np.tan(lean) * e1 + float(rng.uniform(-0.15, 0.15)) * e2)
        lateral = float(rng.uniform(*lateral_range))
        d1 = _unit(e3 + np.array([lateral, float(rng.uniform(-0.1, 0.1)), 0.0]))
        perp = d0 - tangent * (d0 @ tangent)
        # Ostium: where the branch axis leaves the aortic wall.
        ostium = centre + d0 * r_aorta / max(np.linalg.norm(perp), 0.3)
        r_branch = base_r * p.radius_scale * float(rng.uniform(0.9, 1.1))
        line = _branch_centerline(ostium, d0, d1, branch_length_mm, bend_mm=float(rng.uniform(20.0, 35.0)))
        radii = r_branch * (1.0 - 0.15 * np.linspace(0.0, 1.0, len(line)))
        line, radii = resample_polyline(line, radii, RESOLUTION_MM)
        vessels[name] = Vessel(name, line, radii, "aorta")
        ostia[name] = (ostium, r_branch)

    # Reject overlapping ostia or branches that run into each other or back into the aorta.
    names = list(ostia)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            (pa, ra), (pb, rb) = ostia[a], ostia[b]
            if np.linalg.norm(pa - pb) < ra + rb + 4.0:
                return None
            proj = project_points(vessels[a].centerline_mm[3:], vessels[b].centerline_mm, vessels[b].radius_mm)
            if np.any(proj.distance < vessels[a].radius_mm[3:] + proj.radius + 4.0):
                return None
        far = vessels[a].centerline_mm[8:]
        proj = project_points(far, aorta_pts, aorta_r)
        if np.any(proj.distance < proj.radius + vessels[a].radius_mm[8:] + 4.0):
            return None
    return VesselTree(vessels=vessels, seed=int(seed)), p


def load_vessel_tree_json(path: str | Path) -> VesselTree:
    """Load a user's vessel tree (see the module docstring for the format). Raises ValueError naming the file
    and the field on bad input, FileNotFoundError when the file is missing."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: vessel tree file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error
    if not isinstance(data, dict) or not isinstance(data.get("vessels"), list) or not data["vessels"]:
        raise ValueError(f"{path}: expected an object with a non-empty 'vessels' list")
    vessels: dict[str, Vessel] = {}
    parents: dict[str, str | None] = {}
    for index, item in enumerate(data["vessels"]):
        where = f"{path}: vessels[{index}]"
        if not isinstance(item, dict):
            raise ValueError(f"{where}: expected an object")
        name = item.get("name")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}.name: expected a non-empty string")
        where = f"{path}: vessels[{index}] ({name})"
        if name in vessels:
            raise ValueError(f"{where}.name: duplicate vessel name")
        parent = item.get("parent")
        if parent is not None and not isinstance(parent, str):
            raise ValueError(f"{where}.parent: expected a vessel name or null")
        try:
            line = np.asarray(item.get("centerline_mm"), dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}.centerline_mm: expected a list of [x, y, z] numbers") from error
        if line.ndim != 2 or line.shape[1] != 3 or line.shape[0] < 2:
            raise ValueError(f"{where}.centerline_mm: expected at least 2 points of [x, y, z], got shape {line.shape}")
        if not np.all(np.isfinite(line)):
            raise ValueError(f"{where}.centerline_mm: contains non-finite values")
        if np.any(np.linalg.norm(np.diff(line, axis=0), axis=1) < 1e-6):
            raise ValueError(f"{where}.centerline_mm: consecutive points coincide")
        try:
            radius = np.asarray(item.get("radius_mm"), dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}.radius_mm: expected a list of numbers") from error
        if radius.ndim != 1 or radius.shape[0] != line.shape[0]:
            raise ValueError(f"{where}.radius_mm: expected {line.shape[0]} values (one per centreline point), got shape {radius.shape}")
        if not np.all(np.isfinite(radius)) or np.any(radius <= 0):
            raise ValueError(f"{where}.radius_mm: radii must be positive finite numbers")
        vessels[name] = Vessel(name, line, radius, parent)
        parents[name] = parent
    if "aorta" not in vessels:
        raise ValueError(f"{path}: vessels: no vessel named 'aorta' (the access vessel)")
    if parents["aorta"] is not None:
        raise ValueError(f"{path}: vessels (aorta).parent: the aorta must have parent null")
    for name, parent in parents.items():
        if name != "aorta" and parent is None:
            raise ValueError(f"{path}: vessels ({name}).parent: only the aorta may have parent null")
        if parent is not None and parent not in vessels:
            raise ValueError(f"{path}: vessels ({name}).parent: unknown vessel {parent!r}")
    return VesselTree(vessels=vessels, seed=None)


def save_vessel_tree_json(tree: VesselTree, path: str | Path) -> None:
    """Write a tree in the format load_vessel_tree_json reads."""
    items = [
        {
            "name": v.name,
            "parent": v.parent,
            "centerline_mm": np.round(v.centerline_mm, 4).tolist(),
            "radius_mm": np.round(v.radius_mm, 4).tolist(),
        }
        for v in tree.vessels.values()
    ]
    Path(path).write_text(json.dumps({"vessels": items}))
