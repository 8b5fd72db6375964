"""MJCF scene builder: lumen walls from a VesselTree plus a guidewire as a chain of capsules.

MuJoCo works in SI units (m, kg, N); the phantom is in mm and is scaled by 1e-3 here.

Walls: rings of thin boxes tangent to the lumen (16 around the aorta, 12 around branches, 4 mm rings, 3 mm
thick), each box widened by 2*thickness*tan(pi/N) plus 5% so seams stay closed. Branch walls start inside the
parent (the centreline is extended back) and every box whose inner face lies inside another vessel's lumen is
split into pieces; pieces inside another lumen are dropped, so junctions are open and sealed. Branch ends and
the aortic root are capped. The wire enters through a straight square sheath (4 long boxes) that reaches
`SHEATH_INSIDE_MM` into the aorta from the access point.

Wire (docs/design.md): 0.89 mm capsules, 8 mm shaft segments and 2 mm in the distal 40 mm, ball joints
with stiffness EI/l (EI tapering from 2e-4 to 5e-6 N m^2 over the distal 100 mm), damping 0.02 s * stiffness,
density x100 (quasi-static), base = slide joint + hinge about the wire axis, driven by position actuators
(push force limited to 1 N). The "angled" wire has a 45 degree tip bend spread over 8-18 mm from the tip,
built in as rest rotations of the bodies; the "straight" wire has none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.polyline import arc_lengths
from hardware.sim.anatomy.lumen import (
    extended_centerline,
    parallel_transport_frames,
    project_points,
    resample_polyline,
)
from hardware.sim.anatomy.vessels import VesselTree

MM = 1e-3
WIRE_TYPES = ("angled", "straight")
SHEATH_INSIDE_MM = 12.0  # the sheath's exit lies this far along the aorta from the access point


@dataclass(frozen=True)
class WallConfig:
    ring_mm: float = 4.0
    thickness_mm: float = 3.0
    aorta_sides: int = 16
    branch_sides: int = 12
    seam_margin: float = 0.05  # widen panels by this fraction
    split_axial: int = 4  # pieces per panel when it crosses another lumen
    split_tangential: int = 3


@dataclass(frozen=True)
class WireConfig:
    """Guidewire geometry and mechanics (SI units inside; mm in names where given in mm)."""

    kind: str = "angled"  # "angled" (Radifocus-like) or "straight" (Nitrex-like)
    length_mm: float = 280.0
    diameter_mm: float = 0.89
    shaft_segment_mm: float = 8.0
    tip_segment_mm: float = 2.0
    tip_region_mm: float = 40.0  # distal length built from tip segments
    ei_shaft_nm2: float = 2e-4
    ei_tip_nm2: float = 5e-6
    taper_mm: float = 100.0  # EI tapers over this distal length ...
    taper: str = "log"  # ... "log" (log-linear, a floppy distal few cm) or "linear"
    damping_s: float = 0.02  # joint damping = damping_s * stiffness
    density_kg_m3: float = 6450.0 * 100.0  # nitinol x100 for a quasi-static, stable chain
    bend_deg: float = 45.0
    bend_from_mm: float = 8.0  # bend spread over [bend_from_mm, bend_to_mm] from the tip
    bend_to_mm: float = 18.0
    push_force_n: float = 1.0
    push_kp_n_per_m: float = 400.0
    push_damping_ns_per_m: float = 5.0
    twist_kp_nm_per_rad: float = 0.3
    twist_damping_nms_per_rad: float = 0.002
    friction: float = 0.1
    joints: str = "ball"  # "ball" (isotropic stiffness) or "hinge3" (two bending hinges + a twist hinge)
    twist_ratio: float = 1.0  # hinge3 only: twist stiffness / bending stiffness

    def __post_init__(self) -> None:
        if self.kind not in WIRE_TYPES:
            raise ValueError(f"wire kind must be one of {WIRE_TYPES}, got {self.kind!r}")
        if self.joints not in ("ball", "hinge3"):
            raise ValueError(f"wire joints must be 'ball' or 'hinge3', got {self.joints!r}")
        if self.length_mm <= self.tip_region_mm:
            raise ValueError("wire length_mm must exceed tip_region_mm")


@dataclass(frozen=True)
class SceneConfig:
    timestep_s: float = 0.002
    wall: WallConfig = field(default_factory=WallConfig)
    wire: WireConfig = field(default_factory=WireConfig)
    initial_insertion_mm: float = 20.0  # wire length beyond the sheath exit at reset


@dataclass(frozen=True)
class SceneInfo:
    """What the environment needs to know about a built scene (mm, patient frame)."""

    xml: str
    wire_bodies: tuple[str, ...]  # proximal -> distal
    segment_lengths_mm: np.ndarray  # (S,) proximal -> distal
    sheath_exit_mm: np.ndarray  # (3,) where the wire leaves the sheath into the aorta
    sheath_axis: np.ndarray  # (3,) unit vector into the patient
    base_mm: np.ndarray  # (3,) proximal end of the wire at zero slide
    initial_insertion_mm: float
    wall_geoms: int


def _fmt(values: np.ndarray | list[float]) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation (columns = body axes in world) -> quaternion (w, x, y, z)."""
    m = rot
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 0.5 / math.sqrt(trace + 1.0)
        q = [0.25 / s, (m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s, (m[1, 0] - m[0, 1]) * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - z * (helper @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def wall_boxes(tree: VesselTree, wall: WallConfig = WallConfig()) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All wall boxes as (centre_mm (3,), rotation (3, 3) columns = box axes, half_size_mm (3,))."""
    lumens = {name: extended_centerline(tree, v) for name, v in tree.vessels.items()}
    boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    t = wall.thickness_mm
    for name, vessel in tree.vessels.items():
        line, radii = lumens[name]
        sides = wall.aorta_sides if vessel.parent is None else wall.branch_sides
        others = [lumens[o] for o in tree.vessels if o != name]

        def inside_other(points: np.ndarray, others=others) -> np.ndarray:
            hit = np.zeros(len(points), dtype=bool)
            for o_line, o_r in others:
                proj = project_points(points, o_line, o_r)
                hit |= proj.distance < proj.radius
            return hit

        # Rings centred every ring_mm; evaluate frames at ring centres and at the half-ring boundaries.
        total = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        rings = max(1, int(math.ceil(total / wall.ring_mm - 1e-6)))
        fine, fine_r = resample_polyline(line, radii, total / (2 * rings))  # 2 * rings + 1 points
        tangents, u, v = parallel_transport_frames(fine)
        half_tan = math.tan(math.pi / sides)
        for i in range(1, len(fine) - 1, 2):
            r = fine_r[i]
            width = (2.0 * r * half_tan + 2.0 * t * half_tan) * (1.0 + wall.seam_margin)
            phis = 2.0 * math.pi * np.arange(sides) / sides
            for phi in phis:
                radial = math.cos(phi) * u[i] + math.sin(phi) * v[i]
                radial -= tangents[i] * (radial @ tangents[i])
                radial /= np.linalg.norm(radial)
                tangential = np.cross(radial, tangents[i])  # right-handed: x = y cross z
                # Axial extent: distance between wall points at the two half-ring boundaries (outer face).
                ends = []
                for j in (i - 1, i + 1):
                    rj = math.cos(phi) * u[j] + math.sin(phi) * v[j]
                    ends.append(fine[j] + (fine_r[j] + t) * rj)
                length = max(np.linalg.norm(ends[1] - ends[0]), wall.ring_mm) * (1.0 + wall.seam_margin)
                centre = fine[i] + (r + t / 2.0) * radial
                rot = np.stack([tangential, radial, tangents[i]], axis=1)
                half = np.array([width / 2.0, t / 2.0, length / 2.0])
                # Inner-face sample points to decide whether the panel crosses another lumen.
                gx = np.linspace(-1, 1, wall.split_tangential * 2 + 1)[1::2] * half[0]
                gz = np.linspace(-1, 1, wall.split_axial * 2 + 1)[1::2] * half[2]
                gxx, gzz = np.meshgrid(gx, gz, indexing="ij")
                inner = (
                    centre[None]
                    - radial[None] * (t / 2.0)
                    + gxx.reshape(-1, 1) * tangential[None]
                    + gzz.reshape(-1, 1) * tangents[i][None]
                )
                hit = inside_other(inner) if others else np.zeros(len(inner), dtype=bool)
                if not hit.any():
                    boxes.append((centre, rot, half))
                    continue
                if hit.all():
                    continue
                piece = np.array([half[0] / wall.split_tangential, half[1], half[2] / wall.split_axial]) * 1.05
                for k, keep in enumerate(~hit):
                    if keep:
                        offset = gxx.reshape(-1)[k] * tangential + gzz.reshape(-1)[k] * tangents[i]
                        boxes.append((centre + offset, rot, piece))
        # Cap the distal end (branches and the aortic root).
        end, end_dir = line[-1], line[-1] - line[-2]
        end_dir /= np.linalg.norm(end_dir)
        size = radii[-1] + t
        boxes.append((end + end_dir * (t / 2.0), _frame_with_z(end_dir), np.array([size, size, t / 2.0])))
    return boxes


def _wire_segments(wire: WireConfig) -> np.ndarray:
    """Segment lengths (S,) in mm, proximal -> distal."""
    n_tip = int(round(wire.tip_region_mm / wire.tip_segment_mm))
    shaft = wire.length_mm - n_tip * wire.tip_segment_mm
    n_shaft = max(1, int(math.ceil(shaft / wire.shaft_segment_mm)))
    shaft_len = shaft / n_shaft
    return np.array([shaft_len] * n_shaft + [wire.tip_segment_mm] * n_tip)


def _ei_at(distance_from_tip_mm: float, wire: WireConfig) -> float:
    """Bending stiffness at a distance from the tip: log-linear from ei_tip to ei_shaft over taper_mm."""
    w = min(max(distance_from_tip_mm / wire.taper_mm, 0.0), 1.0)
    if wire.taper == "linear":
        return wire.ei_tip_nm2 + (wire.ei_shaft_nm2 - wire.ei_tip_nm2) * w
    return wire.ei_tip_nm2 * (wire.ei_shaft_nm2 / wire.ei_tip_nm2) ** w


def build_scene(tree: VesselTree, config: SceneConfig = SceneConfig()) -> SceneInfo:
    """Build the MJCF for a tree and a wire. Positions in the XML are in metres."""
    wire = config.wire
    aorta = tree["aorta"]
    line = aorta.centerline_mm
    # Sheath axis from the first ~SHEATH_INSIDE_MM of the aorta (which should be straight).
    cum = arc_lengths(line)
    k = int(np.searchsorted(cum, SHEATH_INSIDE_MM))
    k = min(max(k, 1), len(line) - 1)
    axis = line[k] - line[0]
    axis /= np.linalg.norm(axis)
    exit_mm = line[0] + axis * SHEATH_INSIDE_MM
    segments = _wire_segments(wire)
    length = float(segments.sum())
    base_mm = exit_mm + axis * (config.initial_insertion_mm - length)
    base_rot = _frame_with_z(axis)

    boxes = wall_boxes(tree, config.wall)
    geoms = []
    for centre, rot, half in boxes:
        geoms.append(
            f'<geom class="wall" pos="{_fmt(centre * MM)}" quat="{_fmt(_quat_from_matrix(rot))}" size="{_fmt(half * MM)}"/>'
        )
    # Sheath: a square channel of 4 long boxes around the axis, from the exit back past the wire's base.
    radius = wire.diameter_mm / 2.0
    gap = radius + 0.2
    sheath_len = length + 40.0
    sheath_centre = exit_mm - axis * (sheath_len / 2.0)
    sx, sy = base_rot[:, 0], base_rot[:, 1]
    wall_t = 1.0
    for offset, along in ((sx, sy), (-sx, sy), (sy, sx), (-sy, sx)):
        centre = sheath_centre + offset * (gap + wall_t / 2.0)
        rot = np.stack([along, offset, axis], axis=1)
        rot[:, 0] = np.cross(rot[:, 1], rot[:, 2])
        half = np.array([gap + wall_t, wall_t / 2.0, sheath_len / 2.0])
        geoms.append(
            f'<geom class="sheath" pos="{_fmt(centre * MM)}" quat="{_fmt(_quat_from_matrix(rot))}" size="{_fmt(half * MM)}"/>'
        )

    # Wire chain, proximal -> distal. Body i sits at the proximal end of segment i; capsule along local +z.
    n = len(segments)
    dist_from_tip = np.cumsum(segments[::-1])[::-1]  # (S,) distance from the tip to each segment's proximal end
    bend_joints = [i for i in range(1, n) if wire.bend_from_mm - 1e-6 <= dist_from_tip[i] <= wire.bend_to_mm + 1e-6]
    bend_step = wire.bend_deg / max(len(bend_joints), 1) if wire.kind == "angled" else 0.0
    names = []
    body_xml_open = []
    for i, seg in enumerate(segments):
        name = f"wire{i}"
        names.append(name)
        geom = (
            f'<geom class="wire" type="capsule" fromto="0 0 0 0 0 {seg * MM:.6g}" size="{radius * MM:.6g}"/>'
        )
        if i == 0:
            joints = (
                '<joint name="push" type="slide" axis="0 0 1" '
                f'damping="{wire.push_damping_ns_per_m:.6g}"/>'
                '<joint name="twist" type="hinge" axis="0 0 1" '
                f'damping="{wire.twist_damping_nms_per_rad:.6g}"/>'
            )
            body_xml_open.append(
                f'<body name="{name}" pos="{_fmt(base_mm * MM)}" quat="{_fmt(_quat_from_matrix(base_rot))}">{joints}{geom}'
            )
        else:
            span = 0.5 * (segments[i - 1] + seg) * MM
            stiffness = _ei_at(dist_from_tip[i], wire) / span
            rest_rad = math.radians(bend_step) if (i in bend_joints and bend_step) else 0.0
            damping = stiffness * wire.damping_s
            if wire.joints == "ball":
                quat = f"{math.cos(rest_rad / 2):.8g} {math.sin(rest_rad / 2):.8g} 0 0" if rest_rad else "1 0 0 0"
                joint_xml = f'<joint type="ball" stiffness="{stiffness:.6g}" damping="{damping:.6g}"/>'
            else:
                # Two bending hinges (rest angle as springref) and a stiffer twist hinge.
                quat = "1 0 0 0"
                twist_k = stiffness * wire.twist_ratio
                joint_xml = (
                    f'<joint type="hinge" axis="1 0 0" stiffness="{stiffness:.6g}" springref="{rest_rad:.8g}" damping="{damping:.6g}"/>'
                    f'<joint type="hinge" axis="0 1 0" stiffness="{stiffness:.6g}" damping="{damping:.6g}"/>'
                    f'<joint type="hinge" axis="0 0 1" stiffness="{twist_k:.6g}" damping="{twist_k * wire.damping_s:.6g}"/>'
                )
            body_xml_open.append(
                f'<body name="{name}" pos="0 0 {segments[i - 1] * MM:.6g}" quat="{quat}">{joint_xml}{geom}'
            )
    wire_xml = "".join(body_xml_open) + f'<site name="tip" pos="0 0 {segments[-1] * MM:.6g}"/>' + "</body>" * n
    push_range = 2.0 * wire.length_mm * MM
    xml = f"""<mujoco model="guidewire">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep_s}" integrator="discrete" cone="elliptic" gravity="0 0 0"/>
  <size memory="64M"/>
  <default>
    <geom solref="0.002 1" solimp="0.99 0.999 0.0005" condim="3"/>
    <default class="wall"><geom type="box" contype="0" conaffinity="1" friction="{wire.friction} 0.005 0.0001" rgba="0.8 0.3 0.3 0.3"/></default>
    <default class="sheath"><geom type="box" contype="0" conaffinity="1" friction="0 0 0" rgba="0.3 0.3 0.8 0.3"/></default>
    <default class="wire"><geom contype="1" conaffinity="0" density="{wire.density_kg_m3:.6g}" friction="{wire.friction} 0.005 0.0001" rgba="0.1 0.1 0.1 1"/></default>
  </default>
  <worldbody>
    {"".join(geoms)}
    {wire_xml}
  </worldbody>
  <actuator>
    <position name="push" joint="push" kp="{wire.push_kp_n_per_m:.6g}" forcerange="{-wire.push_force_n:.6g} {wire.push_force_n:.6g}" ctrlrange="{-push_range:.6g} {push_range:.6g}"/>
    <position name="twist" joint="twist" kp="{wire.twist_kp_nm_per_rad:.6g}" ctrlrange="-1000 1000"/>
  </actuator>
</mujoco>
"""
    return SceneInfo(
        xml=xml,
        wire_bodies=tuple(names),
        segment_lengths_mm=segments,
        sheath_exit_mm=exit_mm,
        sheath_axis=axis,
        base_mm=base_mm,
        initial_insertion_mm=config.initial_insertion_mm,
        wall_geoms=len(boxes),
    )
