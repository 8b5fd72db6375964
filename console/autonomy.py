"""When the policy may drive: the checks before AUTONOMOUS, on every frame while it drives, and between frames.

Only decisions live here; the console acts on them (a mode fault, a policy poke, a move).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from console.config import ConsoleConfig
from console.messages import ControlStatus, InferenceResult

STALE_FRAME_STOP = "autonomy stopped: stale frame"  # both ways frames can come too slowly start with it


class PolicyAnswer(NamedTuple):
    """The policy's last answer, as the GUI got it."""

    action: tuple[float, float] | None  # (advance, rotate) in [-1, 1]; None when it could not act
    note: str | None  # why it could not act
    latency_ms: float
    step_index: int | None  # the simulator step of the frame it answered
    frame_id: int
    rule: str | None  # the stall recovery's phase when it, not the network, gave the action


@dataclass(frozen=True)
class FrameVerdict:
    """What to do with one frame while the policy drives (all False/None: nothing)."""

    fault: str | None = None  # leave AUTONOMOUS with this reason
    poke: bool = False  # hold still and ask the policy again on the next frame
    drive: bool = False  # forward the policy's action


def unsure_planes(result: InferenceResult, min_confidence: float) -> list[str]:
    """The planes whose prediction is invalid or below `min_confidence`."""
    return [p for p, pred in result.predictions.items() if not pred.valid or pred.eos_confidence < min_confidence]


def _finite(prediction) -> bool:
    return bool(np.isfinite(prediction.curve_px).all() and np.isfinite(prediction.tip_px).all()
                and np.isfinite(prediction.control_points_px).all())


class AutonomyGuard:
    """Counts bad frames in a row while the policy drives and says when autonomy must stop."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.stale_frame_s = config.stale_frame_s
        self.min_confidence = config.min_confidence
        self.max_bad_predictions = config.max_bad_predictions
        self.bad_predictions = 0  # invalid / low-confidence frames in a row

    def reset(self) -> None:
        """Autonomy (re)starts: no bad frames counted."""
        self.bad_predictions = 0

    def why_not_ready(self, policy_available: bool, robot_connected: bool, result: InferenceResult | None,
                      result_age_s: float | None, last_policy: PolicyAnswer | None,
                      status: ControlStatus | None) -> str:
        """Why AUTONOMOUS may not start now ('' when it may)."""
        if not policy_available:
            return "no navigation policy loaded"
        if not robot_connected:
            return "robot not connected"
        if status is not None and not status.position_known:
            return "robot position unknown: set the origin"
        if result is None or result_age_s is None or result_age_s > self.stale_frame_s:
            return "no fresh frame"
        if result.error:
            return result.error
        bad = [f"{p.upper()} {'invalid' if not result.predictions[p].valid else 'low confidence'}"
               for p in unsure_planes(result, self.min_confidence)]
        if bad:
            return "the shape model does not see the wire well: " + ", ".join(bad)
        if last_policy is not None and last_policy.note:
            return f"the policy cannot act: {last_policy.note}"
        if status is not None and status.episode_done:
            return "the simulator episode has ended: start a new episode"
        return ""

    def judge_frame(self, result: InferenceResult, frame_age_s: float) -> FrameVerdict:
        """While the policy drives: check a processed frame (acquired `frame_age_s` ago)."""
        if frame_age_s > self.stale_frame_s:
            return FrameVerdict(fault=f"{STALE_FRAME_STOP} ({frame_age_s * 1e3:.0f} ms old)")
        # A frame that could not be read or a model that put out NaN is a fault, not a doubt: stop at once.
        if result.error:
            return FrameVerdict(fault=f"autonomy stopped: {result.error}")
        broken = [p for p, pred in result.predictions.items() if not _finite(pred)]
        if broken:
            return FrameVerdict(fault="autonomy stopped: prediction not finite (NaN or infinity) on "
                                      + ", ".join(p.upper() for p in broken))
        # Every frame is checked (not only those the policy answers): the model must keep seeing the wire.
        bad = unsure_planes(result, self.min_confidence)
        if result.error or bad:
            self.bad_predictions += 1
            if self.bad_predictions >= self.max_bad_predictions:
                detail = result.error or ", ".join(
                    f"{p.upper()} "
                    + (f"invalid ({result.predictions[p].reason or 'no reason given'})" if not result.predictions[p].valid
                       else f"low confidence ({result.predictions[p].eos_confidence:.2f})")
                    for p in bad)
                return FrameVerdict(fault=f"autonomy stopped: prediction {detail}")
            # Hold still on this frame and let the policy answer the same step again on a better frame.
            return FrameVerdict(poke=result.policy_ran)
        self.bad_predictions = 0
        if not result.policy_ran:
            return FrameVerdict()  # the policy answers once per simulator step; this frame shows the same step
        if result.policy_note or result.policy_action is None:
            return FrameVerdict(fault=f"autonomy stopped: {result.policy_note or 'no policy action'}")
        return FrameVerdict(drive=True)

    def between_frames(self, result_age_s: float | None, robot_connected: bool) -> list[str]:
        """While the policy drives, checked every 50 ms: the faults (in order) that stop it."""
        faults = []
        if result_age_s is None or result_age_s > self.stale_frame_s:
            faults.append(f"{STALE_FRAME_STOP} (no frame processed "
                          f"{'yet' if result_age_s is None else f'for {result_age_s * 1e3:.0f} ms'})")
        if not robot_connected:
            faults.append("autonomy stopped: robot lost")
        return faults
