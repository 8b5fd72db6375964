"""Scripted expert: the stand-in for a clinician teleoperating the robot (it may use simulator ground truth).

Rules (after docs/design.md):
- Plan a path: aorta centreline from the access point to the target's junction, then the target branch.
- Steer: rotate the tip bend (tip direction relative to the wire ~18 mm behind the tip) toward the path
  point ~14 mm ahead; push only while the angle error is under 35 degrees (otherwise rotate in place).
- While passing the ostium of a vessel that is not the target, push at full speed (a slow tip catches on
  its rim), point the tip bend away from that ostium
  and aim further along the arch (otherwise the wire falls into the LSA almost every time). A bend that is
  still turning away from it is pushed on too (`avoid_blind_push`): turned in place at the rim, the tip
  stays caught there (before this, the LCCA cases it failed on the LSA's rim). If the tip
  still starts to slip into it (> 2.5 mm), back out a little and retry with another bend orientation;
  after three slips pull back 15 mm and re-approach. A tip caught on the rim for 4 s (no progress along the
  arch) also pulls back and re-approaches with another bend orientation.
- Near the target ostium (from 12 mm before it, or once past the rim of the previous ostium, however close
  that one is) slow down, aim the tip at a point 10 mm inside the branch and dither around the ostium (creep
  forward before it, pull back slowly past it) while turning the bend toward it; a bend that cannot turn
  (pressed against the roof of the arch) is swept round. After 6 s of this without entering, pull back and
  re-approach.
- Pull back from wrong vessels (> 8 mm into a non-target branch, or 12 mm past the target along the aorta)
  and when stuck (pushing without progress, or rotating in place too long).

Success rule (the environment's, hardware/sim/env.py `NavigationEnv.is_success`): the tip lies inside the
target branch's lumen at least `EnvConfig.success_depth_mm` (5 mm by default) along the branch centreline
past its ostium.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hardware.sim.anatomy.lumen import cumulative_length, project_points
from hardware.sim.anatomy.vessels import VesselTree
from hardware.sim.expert_geometry import aortic_junctions, locate_tip, wire_directions


@dataclass(frozen=True)
class ExpertConfig:
    lookahead_mm: float = 14.0
    push_angle_deg: float = 35.0  # push only when the bend is within this of the desired direction
    straight_angle_deg: float = 12.0  # desired direction this close to the shaft: just push
    rotate_gain: float = 0.8
    bend_base_mm: float = 18.0  # the wire direction just proximal to the tip bend is measured from here
    engage_before_mm: float = 12.0  # from this far before the target junction (aorta arc length) ...
    engage_pullback_after_mm: float = 3.0  # ... push toward the ostium; past junction + this pull back slowly
    close_ostia_mm: float = 0.0  # a non-target junction closer than this before the target's is not avoided
    engage_max_steps: int = 60  # engaging this long without entering the target: pull back and re-approach
    engage_hold_mm: float = 3.0  # within this of the junction only creep
    sweep_above_deg: float = 90.0  # bend this far off while engaging: sweep the rotation one way
    sweep_rotate: float = 0.5
    engage_blind_push: float = 0.3  # push while engaging even when the tip is not yet aligned
    engage_depth_mm: float = 10.0  # aim at the branch centreline this deep
    slow_push: float = 0.5
    avoid_push: float = 1.0  # push while passing a non-target ostium (full speed glides past its rim)
    avoid_before_mm: float = 18.0  # point away from a non-target ostium from this far before it ...
    avoid_after_mm: float = 8.0  # ... until this far past it
    avoid_lookahead_mm: float = 30.0  # while avoiding, aim this far ahead along the path ...
    avoid_weight: float = 1.0  # ... plus this much of the unit vector pointing away from the ostium
    avoid_max_steps: int = 40  # passing an ostium this long without getting 1 mm further: pull back, new bend
    avoid_blind_push: float = 1.0  # passing an ostium with the bend off by more than push_angle_deg: push this
    slip_depth_mm: float = 2.5  # this deep into a non-target branch: back out a little, new orientation
    slips_before_retreat: int = 3  # after this many slips, pull back retreat_mm and re-approach
    wrong_depth_mm: float = 8.0  # this deep into a non-target branch = wrong vessel
    overshoot_mm: float = 12.0  # this far past the target junction in the aorta = wrong way
    retreat_mm: float = 15.0  # pull back until the tip is this far before the ostium it wrongly entered
    avoid_offsets_deg: tuple[float, ...] = (0.0, -60.0, 60.0, -100.0, 100.0, -30.0, 30.0)
    retreat_rotate: float = 0.5  # rotate while pulling back so the next attempt differs
    idle_steps: int = 8  # rotating without pushing this many steps = whipping tip
    stuck_steps: int = 6  # pushing this many steps without progress = stuck
    force_backoff_n: float = 1.5


class ScriptedExpert:
    """`reset(target, wire)` after `env.reset(...)`, then `act(observation) -> (2,)` in [-1, 1]."""

    name = "expert"

    def __init__(self, env, config: ExpertConfig | None = None) -> None:
        self.env = env
        self.config = config or ExpertConfig()
        self._tree: VesselTree | None = None

    # --- policy protocol ---------------------------------------------------------------------------------
    def reset(self, target: str, wire: str) -> None:
        self.target = target
        self.wire = wire
        tree: VesselTree = self.env.tree
        self._tree = tree
        aorta = tree["aorta"]
        self._aorta_cum = cumulative_length(aorta.centerline_mm)
        # Junction of each branch on the aorta (arc length of the aortic point nearest its ostium).
        self._junction_s, self._ostium_dir, self._leans_forward = aortic_junctions(tree, self._aorta_cum)
        s_j = self._junction_s[target]
        keep = self._aorta_cum < s_j
        branch = tree[target].centerline_mm
        self._path = np.concatenate([aorta.centerline_mm[keep], branch], axis=0)
        self._path_r = np.concatenate([aorta.radius_mm[keep], tree[target].radius_mm])
        self._path_cum = cumulative_length(self._path)
        self._target_path_s = float(cumulative_length(aorta.centerline_mm[keep])[-1]) if keep.any() else 0.0
        self.forget_plan()
        self._last_rotate_sign = 0.0
        self._avoid_flag = False
        self._attempts = 0
        self._slips = 0
        self._sweep_sign = 0.0
        # Engage the target only once past the last non-target ostium before it (their rims are avoided first).
        s_j = self._junction_s[target]
        start = s_j - self.config.engage_before_mm
        for name, s_other in self._junction_s.items():
            if name != target and s_j - self.config.close_ostia_mm < s_other < s_j:
                # Ostia this close are treated as one: engage the target straight away.
                continue
            if name != target and s_other < s_j:
                start = max(start, s_other + float(tree[name].radius_mm[0]) + 1.0)
        self._engage_from_s = min(start, s_j - 2.0)
        cum_b = cumulative_length(branch)
        depth = min(self.config.engage_depth_mm, cum_b[-1])
        self._engage_point = np.array([np.interp(depth, cum_b, branch[:, k]) for k in range(3)])

    def forget_plan(self) -> None:
        """Drop the decisions it keeps between steps (a pull-back to finish, a slip to back out of, counters
        toward the next pull-back); keeps the count of attempts, so the next approach still uses another bend.

        For DAgger labelling (model/policy/collect.py): when the driver has not followed its pull-back, the
        expert's next labels come from the state as it is, not from a plan the driver cannot see."""
        self._retreat_until: float | None = None
        self._micro = False
        self._backoff = 0
        self._best_progress = -np.inf
        self._no_progress = 0
        self._idle = 0
        self._engage_steps = 0
        self._avoid_stall, self._avoid_best_s = 0, -np.inf

    def act(self, observation) -> np.ndarray:
        cfg = self.config
        wire = np.asarray(observation.wire_mm)
        tip = wire[0]
        where, depth, aorta_s = self.locate(tip)
        # Wrong vessel: pull back until well before its ostium.
        if self._retreat_until is None:
            if where not in ("aorta", self.target) and depth > cfg.wrong_depth_mm:
                self._attempts += 1
                self._retreat_until = self._junction_s.get(where, aorta_s) - cfg.retreat_mm
            elif where == "aorta" and aorta_s > self._junction_s[self.target] + cfg.overshoot_mm:
                self._retreat_until = self._junction_s[self.target] - cfg.retreat_mm
        if self._retreat_until is not None:
            if where == "aorta" and aorta_s <= self._retreat_until:
                self._retreat_until = None
                self._no_progress = 0
                self._best_progress = -np.inf
            else:
                return np.array([-1.0, cfg.retreat_rotate])
        # Starting to slip into a non-target branch: back out a little and try another bend orientation.
        if self._micro:
            if where == "aorta" or where == self.target:
                self._micro = False
                self._attempts += 1
            else:
                return np.array([-cfg.slow_push, 0.0])
        elif where not in ("aorta", self.target) and depth > cfg.slip_depth_mm and self._leans_forward[where]:
            self._slips += 1
            if self._slips % cfg.slips_before_retreat == 0:
                # The same rim keeps catching the tip: change the approach from further back.
                self._attempts += 1
                self._retreat_until = self._junction_s.get(where, aorta_s) - cfg.retreat_mm
                return np.array([-1.0, cfg.retreat_rotate])
            self._micro = True
            return np.array([-cfg.slow_push, 0.0])
        if self._backoff > 0:
            self._backoff -= 1
            return np.array([-1.0, 0.5])
        if observation.tip_force_n > cfg.force_backoff_n:
            self._backoff = 2
            return np.array([-1.0, 0.0])

        tip_dir, shaft_dir, bend_base = wire_directions(wire, self.config.bend_base_mm)
        path_s = self._path_progress(tip)
        s_j = self._junction_s[self.target]
        engaging = self.engaging(where, depth, aorta_s)
        if engaging:
            # Point the tip at a spot inside the target branch; push while before the ostium, pull back
            # slowly when past it so the bent tip drops into the ostium.
            self._avoid_flag = False
            goal = self._engage_point
            desired = goal - tip
            desired = desired / max(np.linalg.norm(desired), 1e-9)
        else:
            desired = self._desired_direction(tip, bend_base, path_s, where, aorta_s, depth)
            if self._avoid_stalled(aorta_s):
                # Caught on the rim of an ostium it should pass (rotating back and forth in its mouth): come
                # again from further back with the next bend orientation.
                self._attempts += 1
                self._retreat_until = aorta_s - cfg.retreat_mm
                return np.array([-1.0, cfg.retreat_rotate])
        error_deg, rotate = self._steer(tip_dir, shaft_dir, desired, force=engaging or self._avoiding)
        if engaging:
            self._engage_steps += 1
            if self._engage_steps > cfg.engage_max_steps:
                # Dithering at the ostium without the tip dropping in: come again from further back.
                self._engage_steps = 0
                self._attempts += 1
                self._retreat_until = s_j - cfg.retreat_mm
                return np.array([-1.0, cfg.retreat_rotate])
            return self._engage_action(aorta_s - s_j, error_deg, rotate)
        self._engage_steps = 0
        push = 0.0
        if abs(error_deg) < cfg.push_angle_deg:
            push = cfg.slow_push if where == self.target else cfg.avoid_push if self._avoiding else 1.0
        # Rotating in place for too long (the tip whips instead of turning): back off a little and retry.
        if push == 0.0:
            self._idle += 1
            if self._idle >= cfg.idle_steps:
                self._idle = 0
                self._backoff = 2
        else:
            self._idle = 0
        # Stuck detection: pushing without progress.
        progress = aorta_s if where == "aorta" else self._junction_s.get(where, aorta_s) + depth
        if push > 0:
            if progress > self._best_progress + 0.5:
                self._best_progress = progress
                self._no_progress = 0
            else:
                self._no_progress += 1
                if self._no_progress >= cfg.stuck_steps:
                    self._no_progress = 0
                    self._best_progress = -np.inf
                    self._backoff = 3
        if push == 0.0 and self._avoiding:
            # A bend that will not turn away from the ostium in place: push past the rim anyway (counted above
            # as turning in place, so the idle back-off still runs).
            push = cfg.avoid_blind_push
        return np.array([push, rotate])

    # --- where the tip is, in the expert's terms (also used to relabel recorded demonstrations) ----------
    def _in_the_arch(self, where: str, depth: float) -> bool:
        """In the aorta, or shallow in a side branch that is not the target (still at its ostium)."""
        return where == "aorta" or (where != self.target and depth < self.config.wrong_depth_mm)

    def engaging(self, where: str, depth: float, aorta_s: float) -> bool:
        """The tip is in the aorta (or shallow in a side branch) near enough to the target ostium to engage it."""
        return (self._in_the_arch(where, depth)
                and self._engage_from_s < aorta_s < self._junction_s[self.target] + self.config.overshoot_mm)

    def passing_ostium(self, where: str, depth: float, aorta_s: float) -> str | None:
        """The non-target branch whose ostium the tip is passing on the way to the target, or None."""
        cfg = self.config
        if not self._in_the_arch(where, depth):
            return None
        for name, s_j in self._junction_s.items():
            if name == self.target or s_j > self._junction_s[self.target]:
                continue
            if s_j - cfg.avoid_before_mm < aorta_s < max(s_j + cfg.avoid_after_mm, self._engage_from_s):
                return name
        return None

    # --- helpers -----------------------------------------------------------------------------------------
    def _engage_action(self, offset_mm: float, error_deg: float, rotate: float) -> np.ndarray:
        """Near the target ostium (offset_mm = tip's aortic arc length minus the junction's): dither around the
        ostium while turning the bend toward it; a bend that cannot turn (pressed to the roof) is swept round."""
        cfg = self.config
        self._idle = 0
        self._no_progress = 0
        if abs(error_deg) > cfg.sweep_above_deg:
            if not self._sweep_sign:
                self._sweep_sign = 1.0 if error_deg >= 0 else -1.0
            rotate = cfg.sweep_rotate * self._sweep_sign
        else:
            self._sweep_sign = 0.0
        if offset_mm < -cfg.engage_hold_mm:
            push = cfg.slow_push if abs(error_deg) < cfg.push_angle_deg else cfg.engage_blind_push
        elif offset_mm <= cfg.engage_pullback_after_mm:
            push = cfg.slow_push if abs(error_deg) < cfg.push_angle_deg else 0.1
        else:
            push = -cfg.engage_blind_push
        return np.array([push, rotate])

    def _avoid_stalled(self, aorta_s: float) -> bool:
        """True once the tip has been passing a non-target ostium for `avoid_max_steps` without progress."""
        if not self._avoid_flag:
            self._avoid_stall, self._avoid_best_s = 0, -np.inf
            return False
        if aorta_s > self._avoid_best_s + 1.0:
            self._avoid_stall, self._avoid_best_s = 0, aorta_s
            return False
        self._avoid_stall += 1
        if self._avoid_stall < self.config.avoid_max_steps:
            return False
        self._avoid_stall, self._avoid_best_s = 0, -np.inf
        return True

    def _avoid_offset_deg(self) -> float:
        """Angle added to the 'away from the ostium' direction; changes with every pull-back so that a retry
        approaches the ostium differently."""
        offsets = self.config.avoid_offsets_deg
        return float(offsets[self._attempts % len(offsets)])

    @property
    def _avoiding(self) -> bool:
        return getattr(self, "_avoid_flag", False)

    def _steer(self, tip_dir, shaft_dir, desired, force: bool) -> tuple[float, float]:
        """Signed angle (deg) from the tip bend to the desired direction about the shaft, and the rotate action."""
        cfg = self.config
        bend = tip_dir - shaft_dir * (tip_dir @ shaft_dir)
        bend_norm = np.linalg.norm(bend)
        d_perp = desired - shaft_dir * (desired @ shaft_dir)
        d_norm = np.linalg.norm(d_perp)
        off_axis_deg = math.degrees(math.atan2(d_norm, desired @ shaft_dir))
        if bend_norm < 0.15 or not (force or off_axis_deg > cfg.straight_angle_deg):
            self._last_rotate_sign = 0.0
            return 0.0, 0.0
        b = bend / bend_norm
        d = d_perp / max(d_norm, 1e-9)
        error_deg = math.degrees(math.atan2(np.cross(b, d) @ shaft_dir, b @ d))
        if abs(error_deg) > 140.0 and self._last_rotate_sign:
            # Near 180 degrees the sign is ambiguous: keep turning the way we were.
            error_deg = abs(error_deg) * self._last_rotate_sign
        rotate = float(np.clip(cfg.rotate_gain * error_deg / 15.0, -1.0, 1.0))
        self._last_rotate_sign = float(np.sign(rotate)) if abs(error_deg) > 20.0 else 0.0
        return error_deg, rotate

    def locate(self, tip: np.ndarray) -> tuple[str, float, float]:
        """(vessel the tip is in, depth past that branch's ostium (mm), aorta arc length of the tip).

        Public for the relabeller (tools/relabel_demos.py), which places recorded tips the same way."""
        return locate_tip(self._tree, tip)

    def _path_progress(self, tip: np.ndarray) -> float:
        proj = project_points(tip[None], self._path, self._path_r)
        return float(proj.arclength[0])

    def _desired_direction(self, tip, bend_base, path_s, where, aorta_s, depth) -> np.ndarray:
        """Unit vector from the bend's base toward where the tip should point."""
        cfg = self.config
        self._avoid_flag = False
        lookahead = cfg.lookahead_mm
        away = None
        passing = self.passing_ostium(where, depth, aorta_s)
        if passing is not None:
            # Passing a non-target ostium: aim further along the arch and away from the ostium
            # (perpendicular to the wire, in the lumen's cross-section).
            self._avoid_flag = True
            lookahead = cfg.avoid_lookahead_mm
            away = bend_base - self._tree[passing].centerline_mm[0]
        s_look = min(path_s + lookahead, self._path_cum[-1])
        point = np.array([np.interp(s_look, self._path_cum, self._path[:, k]) for k in range(3)])
        d = point - bend_base
        d = d / max(np.linalg.norm(d), 1e-9)
        if away is not None:
            axis = d
            away = away - axis * (away @ axis)
            norm = np.linalg.norm(away)
            if norm > 1e-6:
                away = away / norm
                offset = math.radians(self._avoid_offset_deg())
                if offset:
                    away = math.cos(offset) * away + math.sin(offset) * np.cross(axis, away)
                d = d + cfg.avoid_weight * away
        return d / max(np.linalg.norm(d), 1e-9)
