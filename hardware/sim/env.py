"""Closed-loop navigation environment: phantom + MuJoCo guidewire + (optionally) bi-planar fluoroscopy.

`NavigationEnv(EnvConfig()).reset(seed, target, wire) -> Observation`, then
`.step(action) -> (Observation, done, StepInfo)` with `action (2,) in [-1, 1]`: up to 2 mm of translation
(positive = advance) and up to 15 degrees of rotation per control step (hardware/robot.py scale).

Success: the tip lies inside the target branch's lumen at least `success_depth_mm` along the branch
centreline past its ostium. Episodes also end when the tip contact force exceeds `force_limit_n`
(reason "force"), at `max_steps` (reason "time_limit"), or if the simulation leaves the lumen
(reason "left_lumen"; should never happen in normal use).

Every observation carries the target site and the planned route (hardware/sim/anatomy/route.py) projected into each
view, as marked on a roadmap; with `render=False` the frames are skipped but the projections (including the
ground-truth wire) are still given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
from hardware.sim.anatomy.lumen import cumulative_length, lumen_clearance, project_points
from hardware.sim.anatomy.phantom import generate_phantom, load_vessel_tree_json
from hardware.sim.anatomy.route import planned_route_mm
from hardware.sim.anatomy.vessels import BRANCH_NAMES, VesselTree
from hardware.sim.scene import WIRE_TYPES, SceneConfig, SceneInfo, WireConfig, build_scene
from hardware.sim.wire_model import WireModel

MM = 1e-3


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings (validated on creation)."""

    image_size_px: int = 256  # rendered frame side
    views: tuple[str, ...] = ("ap", "lat")  # fluoroscopy planes
    control_dt_s: float = 0.1  # simulated seconds per control step
    physics_dt_s: float = 0.002  # MuJoCo timestep
    max_steps: int = 400  # control steps before "time_limit" (40 s simulated; CathSim uses 300)
    max_insertion_mm: float = 250.0  # the robot will not push the wire further than this
    min_insertion_mm: float = 5.0  # nor pull it back further than this (tip stays outside the sheath)
    force_limit_n: float = 3.0  # tip contact force that ends the episode (reason "force")
    tip_force_length_mm: float = 20.0  # distal length whose contact forces count as tip force
    success_depth_mm: float = 5.0  # success: tip this far into the target branch past the ostium
    render: bool = True  # render fluoroscopy frames (False: physics and projections only, no images)
    contrast: bool | None = None  # None: contrast on or off at random per episode
    wire_length_mm: float = 280.0
    wire_joints: str = "ball"  # "ball" or "hinge3" (see scene.WireConfig)
    wire_twist_ratio: float = 1.0  # hinge3: torsional / bending joint stiffness
    random_initial_rotation: bool = True  # random twist of the wire at reset (episode variety)
    vessel_tree_json: str | None = None  # use this tree (load_vessel_tree_json) instead of the phantom

    def __post_init__(self) -> None:
        if not 16 <= self.image_size_px <= 1024:
            raise ValueError(f"EnvConfig.image_size_px must be in [16, 1024], got {self.image_size_px}")
        if not self.views or any(v not in ("ap", "lat") for v in self.views):
            raise ValueError(f"EnvConfig.views must be a non-empty subset of ('ap', 'lat'), got {self.views}")
        if not 0 < self.physics_dt_s <= self.control_dt_s:
            raise ValueError("EnvConfig: need 0 < physics_dt_s <= control_dt_s")
        ratio = self.control_dt_s / self.physics_dt_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError("EnvConfig.control_dt_s must be a whole multiple of physics_dt_s")
        if self.max_steps < 1:
            raise ValueError(f"EnvConfig.max_steps must be >= 1, got {self.max_steps}")
        if not 0 <= self.min_insertion_mm < self.max_insertion_mm <= self.wire_length_mm - 20.0:
            raise ValueError("EnvConfig: need 0 <= min_insertion_mm < max_insertion_mm <= wire_length_mm - 20")
        if self.force_limit_n <= 0 or self.success_depth_mm < 0 or self.tip_force_length_mm <= 0:
            raise ValueError("EnvConfig: force_limit_n and tip_force_length_mm must be > 0, success_depth_mm >= 0")


@dataclass(frozen=True)
class Observation:
    images: dict[str, np.ndarray]  # view -> (H, W) uint8; empty when rendering is off
    ground_truth_px: dict[str, np.ndarray]  # view -> (K, 2) px, tip first, cut to the field of view
    target_px: dict[str, np.ndarray]  # view -> (2,) px of the target point
    wire_mm: np.ndarray  # (N, 3) inserted wire centreline, tip first, ends at the sheath exit
    tip_mm: np.ndarray  # (3,)
    time_s: float  # simulated time since reset
    inserted_mm: float  # wire length beyond the sheath exit
    rotation_deg: float  # base rotation of the wire
    tip_force_n: float  # max tip contact force over the last control step
    distance_to_target_mm: float  # tip to the target point (straight line)
    contrast: bool = False  # whether the frame shows contrast-filled vessels
    wire_force_n: float = 0.0  # max total contact force on the whole wire over the last control step
    route_px: dict[str, np.ndarray] = field(default_factory=dict)  # view -> (R, 2) planned route (route.py)


@dataclass(frozen=True)
class StepInfo:
    success: bool
    tip_force_n: float
    time_s: float
    inserted_mm: float
    rotation_deg: float
    distance_to_target_mm: float
    reason: str | None = None  # None | "success" | "force" | "time_limit" | "left_lumen"
    step: int = 0
    wire_force_n: float = 0.0
    commanded_advance_mm: float = 0.0
    commanded_rotate_deg: float = 0.0


@dataclass
class _Episode:
    seed: int
    target: str
    wire: str
    contrast: bool
    rng: np.random.Generator
    steps: int = 0
    push_setpoint_m: float = 0.0
    twist_setpoint_rad: float = 0.0
    done: bool = False
    tip_path: list[np.ndarray] = field(default_factory=list)


class NavigationEnv:
    """Guidewire navigation from the descending aorta to a target branch (bca, lcca or lsa)."""

    SUBSTEP_CHUNK = 5  # physics steps between set-point updates / force samples
    SETTLE_STEPS = 100  # physics steps at reset for the tip bend to relax (not counted in time_s)

    def __init__(self, config: EnvConfig | None = None) -> None:
        import mujoco  # heavy import kept local

        self._mj = mujoco
        self.config = config or EnvConfig()
        self.tree: VesselTree | None = None
        self.target: str | None = None
        self.wire: str | None = None
        self.scene: SceneInfo | None = None
        self.model = None
        self.data = None
        self.renderer = None
        self._episode: _Episode | None = None
        self._wire_model: WireModel | None = None  # rebuilt with the model
        self._cache_key: tuple | None = None
        self._renderer_key: tuple | None = None
        self._geometry_key: tuple | None = None
        self._geometries: dict = {}
        self._route_px: dict[str, np.ndarray] = {}
        self._target_px: dict[str, np.ndarray] = {}
        self._last_obs: Observation | None = None

    # --- public API --------------------------------------------------------------------------------------
    def reset(self, seed: int = 0, target: str = "bca", wire: str = "angled") -> Observation:
        if target not in BRANCH_NAMES:
            raise ValueError(f"target must be one of {BRANCH_NAMES}, got {target!r}")
        if wire not in WIRE_TYPES:
            raise ValueError(f"wire must be one of {WIRE_TYPES}, got {wire!r}")
        cfg = self.config
        mujoco = self._mj
        key = (int(seed) if cfg.vessel_tree_json is None else cfg.vessel_tree_json, wire)
        if key != self._cache_key:
            if cfg.vessel_tree_json is not None:
                tree = load_vessel_tree_json(cfg.vessel_tree_json)
            else:
                tree = generate_phantom(int(seed))
            if target not in tree.vessels:
                raise ValueError(f"the vessel tree has no {target!r} branch")
            scene_cfg = SceneConfig(timestep_s=cfg.physics_dt_s, wire=WireConfig(
                kind=wire, length_mm=cfg.wire_length_mm, joints=cfg.wire_joints, twist_ratio=cfg.wire_twist_ratio))
            self.scene = build_scene(tree, scene_cfg)
            self.model = mujoco.MjModel.from_xml_string(self.scene.xml)
            self.data = mujoco.MjData(self.model)
            self.tree = tree
            self._cache_key = key
            self._wire_model = WireModel(self.model, self.scene, cfg.tip_force_length_mm)
        if target not in self.tree.vessels:
            raise ValueError(f"the vessel tree has no {target!r} branch")
        self.target = target
        self.wire = wire
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE17]))
        contrast = bool(rng.random() < 0.5) if cfg.contrast is None else bool(cfg.contrast)
        mujoco.mj_resetData(self.model, self.data)
        twist = float(rng.uniform(-math.pi, math.pi)) if cfg.random_initial_rotation else 0.0
        # Start straight along the sheath axis (rest bends undone) and let the tip relax into the lumen.
        for qadr, quat in self._wire_model.straight_qpos:
            self.data.qpos[qadr : qadr + 4] = quat
        self.data.qpos[self._wire_model.twist_q] = twist
        self.data.ctrl[self._wire_model.twist_act] = twist
        self.data.ctrl[self._wire_model.push_act] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._episode = _Episode(seed=int(seed), target=target, wire=wire, contrast=contrast, rng=rng,
                                 twist_setpoint_rad=twist)
        # Settle the wire (rest shape) before the first observation.
        mujoco.mj_step(self.model, self.data, nstep=self.SETTLE_STEPS)
        self.data.time = 0.0
        if cfg.render:
            rkey = (key[0], tuple(cfg.views), cfg.image_size_px)
            if rkey != self._renderer_key:
                from hardware.sim.fluoro.renderer import (
                    FluoroRenderer,  # cv2 and scipy: only when frames are rendered
                )

                self.renderer = FluoroRenderer(self.tree, views=cfg.views, size_px=cfg.image_size_px, seed=int(seed))
                self._renderer_key = rkey
        self._target_point = self.target_point_mm(target)
        gkey = (key[0], tuple(cfg.views), cfg.image_size_px)
        if gkey != self._geometry_key:
            from hardware.sim.fluoro.renderer import view_geometries

            self._geometries = view_geometries(self.tree, cfg.views, cfg.image_size_px)
            self._geometry_key = gkey
        route = planned_route_mm(self.tree, target)
        self._route_px = {v: g.project(route) for v, g in self._geometries.items()}
        self._target_px = {v: g.project(self._target_point[None])[0] for v, g in self._geometries.items()}
        obs = self._observe(tip_force=0.0, wire_force=0.0)
        self._episode.tip_path.append(obs.tip_mm)
        return obs

    def step(self, action) -> tuple[Observation, bool, StepInfo]:
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        if self._episode.done:
            raise RuntimeError("the episode is over; call reset()")
        cfg = self.config
        ep = self._episode
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:2], -1.0, 1.0)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite numbers, got {action!r}")
        advance_mm = float(a[0]) * MAX_ADVANCE_MM_PER_STEP
        rotate_deg = float(a[1]) * MAX_ROTATE_DEG_PER_STEP
        d = self.data
        # New set-points: the push set-point cannot run ahead of the wire by more than a few mm (no wind-up
        # while the wire is blocked); the insertion range is enforced here, as on the robot.
        actual_push = float(d.qpos[self._wire_model.push_q])
        lo = (cfg.min_insertion_mm - self.scene.initial_insertion_mm) * MM
        hi = (cfg.max_insertion_mm - self.scene.initial_insertion_mm) * MM
        start_push = ep.push_setpoint_m
        goal_push = float(np.clip(start_push + advance_mm * MM, actual_push - 3.0 * MM, actual_push + 3.0 * MM))
        goal_push = float(np.clip(goal_push, lo, hi))
        start_twist = ep.twist_setpoint_rad
        goal_twist = start_twist + math.radians(rotate_deg)
        n_phys = int(round(cfg.control_dt_s / cfg.physics_dt_s))
        chunk = self.SUBSTEP_CHUNK
        tip_force = 0.0
        wire_force = 0.0
        done_steps = 0
        while done_steps < n_phys:
            k = min(chunk, n_phys - done_steps)
            w = (done_steps + k) / n_phys
            d.ctrl[self._wire_model.push_act] = start_push + (goal_push - start_push) * w
            d.ctrl[self._wire_model.twist_act] = start_twist + (goal_twist - start_twist) * w
            self._mj.mj_step(self.model, d, nstep=k)
            done_steps += k
            tf, wf = self.contact_forces()
            tip_force = max(tip_force, tf)
            wire_force = max(wire_force, wf)
        ep.push_setpoint_m = goal_push
        ep.twist_setpoint_rad = goal_twist
        ep.steps += 1
        obs = self._observe(tip_force=tip_force, wire_force=wire_force)
        ep.tip_path.append(obs.tip_mm)
        success = self.is_success(obs.tip_mm)
        reason = None
        if success:
            reason = "success"
        elif self._left_lumen(obs.wire_mm):
            reason = "left_lumen"
        elif tip_force > cfg.force_limit_n:
            reason = "force"
        elif ep.steps >= cfg.max_steps:
            reason = "time_limit"
        done = reason is not None
        ep.done = done
        info = StepInfo(
            success=success,
            tip_force_n=tip_force,
            time_s=obs.time_s,
            inserted_mm=obs.inserted_mm,
            rotation_deg=obs.rotation_deg,
            distance_to_target_mm=obs.distance_to_target_mm,
            reason=reason,
            step=ep.steps,
            wire_force_n=wire_force,
            commanded_advance_mm=advance_mm,
            commanded_rotate_deg=rotate_deg,
        )
        return obs, done, info

    # --- state queries (ground truth; the expert and tests use these) -----------------------------------
    @property
    def steps(self) -> int:
        return 0 if self._episode is None else self._episode.steps

    @property
    def contrast(self) -> bool:
        return bool(self._episode and self._episode.contrast)

    @property
    def tip_path_mm(self) -> np.ndarray:
        """(T, 3) tip positions at reset and after every step."""
        return np.array(self._episode.tip_path) if self._episode else np.zeros((0, 3))

    def target_point_mm(self, target: str | None = None) -> np.ndarray:
        """The success point: `success_depth_mm` along the target branch centreline from its ostium."""
        vessel = self.tree[target or self.target]
        cum = cumulative_length(vessel.centerline_mm)
        s = min(self.config.success_depth_mm, cum[-1])
        return np.array([np.interp(s, cum, vessel.centerline_mm[:, k]) for k in range(3)])

    def is_success(self, tip_mm: np.ndarray) -> bool:
        vessel = self.tree[self.target]
        proj = project_points(tip_mm[None], vessel.centerline_mm, vessel.radius_mm)
        return bool(proj.distance[0] <= proj.radius[0] and proj.arclength[0] >= self.config.success_depth_mm)

    def wire_points_mm(self, include_sheath: bool = False) -> np.ndarray:
        """(N, 3) wire centreline points (joint positions and the tip), tip first. By default only the inserted
        part, ending at the sheath exit."""
        d = self.data
        wire_model = self._wire_model
        pts = np.concatenate([d.site_xpos[wire_model.tip_site][None], d.xpos[wire_model.body_ids][::-1]], axis=0) / MM
        if include_sheath:
            return pts
        inserted = self.inserted_mm()
        keep = wire_model.arc_from_tip_mm < inserted
        out = pts[keep]
        n = int(keep.sum())
        if n < len(pts):
            # Interpolate the point at the sheath exit on the first segment that crosses it.
            a0, a1 = wire_model.arc_from_tip_mm[n - 1], wire_model.arc_from_tip_mm[n]
            w = (inserted - a0) / max(a1 - a0, 1e-9)
            out = np.concatenate([out, (pts[n - 1] * (1 - w) + pts[n] * w)[None]], axis=0)
        return out

    def inserted_mm(self) -> float:
        return float(self.data.qpos[self._wire_model.push_q]) / MM + self.scene.initial_insertion_mm

    def rotation_deg(self) -> float:
        return math.degrees(float(self.data.qpos[self._wire_model.twist_q]))

    def contact_forces(self) -> tuple[float, float]:
        """(tip force, whole-wire force) in N: sums of contact force magnitudes over the wire's geoms in the
        distal `tip_force_length_mm`, and over all wire geoms."""
        return self._wire_model.contact_forces(self.data)

    # --- internals ---------------------------------------------------------------------------------------
    def _left_lumen(self, wire_mm: np.ndarray) -> bool:
        return bool(np.min(lumen_clearance(self.tree, wire_mm[:-1])) < -2.0) if len(wire_mm) > 1 else False

    def _observe(self, tip_force: float, wire_force: float) -> Observation:
        ep = self._episode
        wire = self.wire_points_mm()
        tip = wire[0].copy()
        images: dict[str, np.ndarray] = {}
        truth: dict[str, np.ndarray] = {}
        target_px: dict[str, np.ndarray] = {}
        if self.config.render and self.renderer is not None:
            views = self.renderer.render(wire, contrast=ep.contrast, rng=ep.rng)
            for name, view in views.items():
                images[name] = view.image
                truth[name] = view.wire_px
                target_px[name] = self._target_px[name]
        else:  # physics only: the projections are cheap, so the ground truth is still there
            from hardware.sim.fluoro.renderer import cut_polyline_to_image  # cv2 and scipy

            size = (self.config.image_size_px, self.config.image_size_px)
            for name, geometry in self._geometries.items():
                truth[name] = cut_polyline_to_image(geometry.project(wire), size)
                target_px[name] = self._target_px[name]
        obs = Observation(
            images=images,
            ground_truth_px=truth,
            target_px=target_px,
            wire_mm=wire,
            tip_mm=tip,
            time_s=float(self.data.time),
            inserted_mm=self.inserted_mm(),
            rotation_deg=self.rotation_deg(),
            tip_force_n=float(tip_force),
            distance_to_target_mm=float(np.linalg.norm(tip - self._target_point)),
            contrast=ep.contrast,
            wire_force_n=float(wire_force),
            route_px=self._route_px,
        )
        self._last_obs = obs
        return obs
