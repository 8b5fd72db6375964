"""Pull back and re-approach when the wire has stood still too long: the scripted expert's rim rule, run
beside the learned policy.

A tip caught on the rim of an ostium it should pass (the LSA above all, on the way to the LCCA) makes the
policy turn the wire in place: insertion does not change, only rotation. The expert then pulls back 15 mm
and comes again with another bend orientation (hardware/sim/expert.py, `avoid_max_steps`). The policy's
own DAgger labels for this are unreliable: the expert running beside it keeps saying "pull back" long
after it decided to, in states the policy cannot tell from ordinary ones (`policy_train.
unfollowed_retreat_steps`). So the rule is kept outside the network, from the robot's encoders only, and the
same class runs in `splineformer navigate` and in the console.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StallRecovery:
    """`stall_steps` control steps with the insertion inside `still_mm` -> pull back `pull_back_mm` at full
    speed while turning at `rotate` (action units), then hand back to the policy. 0 stall steps: never."""

    stall_steps: int = 0
    pull_back_mm: float = 15.0
    still_mm: float = 2.0
    rotate: float = 0.5
    _recent_mm: deque = field(init=False, repr=False)
    _pull_back_to_mm: float | None = field(init=False, default=None, repr=False)
    recoveries: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if self.stall_steps < 0 or self.pull_back_mm <= 0 or self.still_mm <= 0:
            raise ValueError("StallRecovery needs stall_steps >= 0, pull_back_mm > 0 and still_mm > 0")
        self.reset()

    def reset(self) -> None:
        self._recent_mm = deque(maxlen=max(self.stall_steps, 1))
        self._pull_back_to_mm = None
        self.recoveries = 0

    @property
    def pulling_back(self) -> bool:
        return self._pull_back_to_mm is not None

    def filter(self, inserted_mm: float, action: np.ndarray) -> np.ndarray:
        """The action to execute at this step: the policy's (2,), or the pull-back while one is under way."""
        if not self.stall_steps:
            return action
        if self._pull_back_to_mm is not None:
            if inserted_mm > self._pull_back_to_mm:
                return np.array([-1.0, self.rotate])
            self._pull_back_to_mm = None
            self._recent_mm.clear()
        self._recent_mm.append(float(inserted_mm))
        if len(self._recent_mm) == self.stall_steps and max(self._recent_mm) - min(self._recent_mm) < self.still_mm:
            self._pull_back_to_mm = float(inserted_mm) - self.pull_back_mm
            self.recoveries += 1
            self._recent_mm.clear()
            return np.array([-1.0, self.rotate])
        return action
