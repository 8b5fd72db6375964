"""Pull back and re-approach when the wire has stood still too long: the scripted expert's rim rule, run
beside the learned policy.

A tip caught on the rim of an ostium it should pass (the LSA above all, on the way to the LCCA) makes the
policy turn the wire in place: insertion does not change, only rotation. The expert then pulls back 15 mm
and comes again with another bend orientation (hardware/sim/expert.py, `avoid_max_steps`). The policy's
own DAgger labels for this are unreliable: the expert running beside it keeps saying "pull back" long
after it decided to, in states the policy cannot tell from ordinary ones (`model.policy.samples.
unfollowed_retreat_steps`). So the rule is kept outside the network, from the robot's encoders only, and the
same class runs in `splineformer navigate` and in the console.

Handed back right after the pull-back, the policy steers the bend to the orientation it had before and
slips into the same ostium again. With `reapproach` on, the rule also makes the second attempt itself, as the
expert does: it turns the wire to the stall rotation plus the next of `turn_offsets_deg` and pushes straight
on until the tip is `pass_mm` past where it stood still, then hands back. The policy also learned to back
out of a side branch a few mm and come again, which never stands still but can go back and forth over the
same rim for the whole episode; `no_progress_steps` counts that as a stall too (the expert's 60-step
engagement limit, `ExpertConfig.engage_max_steps`, and its 1 mm of progress).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hardware.robot import MAX_ROTATE_DEG_PER_STEP


@dataclass
class StallRecovery:
    """`stall_steps` control steps with the insertion inside `still_mm`, or `no_progress_steps` without the
    wire getting `progress_mm` deeper than it has been (going back and forth over the same rim) -> pull back
    `pull_back_mm` at full speed while turning at `rotate` (action units), then (with `reapproach`) turn and
    push past the stall point, then hand back to the policy. 0 stall steps: never."""

    stall_steps: int = 0
    no_progress_steps: int = 0  # also a stall: this long without getting `progress_mm` deeper than before (0: off)
    progress_mm: float = 1.0
    pull_back_mm: float = 15.0
    still_mm: float = 2.0
    rotate: float = 0.5
    reapproach: bool = False
    turn_offsets_deg: tuple[float, ...] = (90.0, -90.0, 180.0, 45.0, -45.0, 135.0, -135.0)
    turn_tolerance_deg: float = 10.0
    pass_mm: float = 5.0
    phase_max_steps: int = 30  # a phase that takes longer than this ends (wire blocked, insertion limit)
    _recent_mm: deque = field(init=False, repr=False)
    _phase: str | None = field(init=False, default=None, repr=False)
    _phase_steps: int = field(init=False, default=0, repr=False)
    _stall_mm: float = field(init=False, default=0.0, repr=False)
    _turn_to_deg: float = field(init=False, default=0.0, repr=False)
    _deepest_mm: float = field(init=False, default=-np.inf, repr=False)
    _since_deeper: int = field(init=False, default=0, repr=False)
    recoveries: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if self.stall_steps < 0 or self.pull_back_mm <= 0 or self.still_mm <= 0:
            raise ValueError("StallRecovery needs stall_steps >= 0, pull_back_mm > 0 and still_mm > 0")
        if self.no_progress_steps < 0 or self.progress_mm <= 0:
            raise ValueError("StallRecovery needs no_progress_steps >= 0 and progress_mm > 0")
        if self.phase_max_steps < 1:
            raise ValueError("StallRecovery needs phase_max_steps >= 1")
        if self.reapproach and (not self.turn_offsets_deg or self.pass_mm < 0):
            raise ValueError("StallRecovery reapproach needs turn_offsets_deg and pass_mm >= 0")
        self.reset()

    def reset(self) -> None:
        self._recent_mm = deque(maxlen=max(self.stall_steps, 1))
        self._phase = None
        self._forget_insertions()
        self.recoveries = 0

    def _forget_insertions(self) -> None:
        """Start the still and no-progress counts afresh (at reset, and after each recovery)."""
        self._recent_mm.clear()
        self._deepest_mm, self._since_deeper = -np.inf, 0

    @property
    def phase(self) -> str | None:
        """"pull back", "turn", "push", or None while the policy drives."""
        return self._phase

    def filter(self, inserted_mm: float, action: np.ndarray, rotation_deg: float | None = None) -> np.ndarray:
        """The action to execute at this step: the policy's (2,), or the rule's while a recovery is under way.
        The re-approach needs the rotation encoder (`rotation_deg`); without it the pull-back alone runs."""
        if not self.stall_steps:
            return action
        if self._phase is not None:
            rule_action = self._recovery_action(float(inserted_mm), rotation_deg)
            if rule_action is not None:
                return rule_action
            self._forget_insertions()
        self._recent_mm.append(float(inserted_mm))
        if inserted_mm >= self._deepest_mm + self.progress_mm:
            self._deepest_mm, self._since_deeper = float(inserted_mm), 0
        else:
            self._since_deeper += 1
        still = len(self._recent_mm) == self.stall_steps and max(self._recent_mm) - min(self._recent_mm) < self.still_mm
        cycling = bool(self.no_progress_steps) and self._since_deeper >= self.no_progress_steps
        if still or cycling:
            self.recoveries += 1
            self._forget_insertions()
            self._stall_mm = float(inserted_mm)
            if rotation_deg is not None:
                offset = self.turn_offsets_deg[(self.recoveries - 1) % len(self.turn_offsets_deg)]
                self._turn_to_deg = float(rotation_deg) + offset
            self._enter("pull back")
            return np.array([-1.0, self.rotate])
        return action

    def _enter(self, phase: str | None) -> None:
        self._phase, self._phase_steps = phase, 0

    def _recovery_action(self, inserted_mm: float, rotation_deg: float | None) -> np.ndarray | None:
        """This step's move of the recovery under way, or None once it is over (the phase is advanced here)."""
        self._phase_steps += 1
        if self._phase == "pull back":
            if inserted_mm > self._stall_mm - self.pull_back_mm and self._phase_steps <= self.phase_max_steps:
                return np.array([-1.0, self.rotate])
            if not self.reapproach or rotation_deg is None:
                self._enter(None)
                return None
            self._enter("turn")
        if self._phase == "turn":
            error_deg = self._turn_to_deg - float(rotation_deg)
            if abs(error_deg) > self.turn_tolerance_deg and self._phase_steps <= self.phase_max_steps:
                return np.array([0.0, float(np.clip(error_deg / MAX_ROTATE_DEG_PER_STEP, -1.0, 1.0))])
            self._enter("push")
        if self._phase == "push":
            if inserted_mm < self._stall_mm + self.pass_mm and self._phase_steps <= self.phase_max_steps:
                return np.array([1.0, 0.0])
        self._enter(None)
        return None
