"""Typed messages between the console's processes (GUI, control loop, inference worker).

All are frozen dataclasses of plain values and numpy arrays, so they pickle across `spawn` processes.
Times are `time.monotonic()` seconds (CLOCK_MONOTONIC is system-wide on Linux, so they compare across
processes) unless the name says otherwise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from hardware.frames import Frame

# --- GUI -> control process ---------------------------------------------------------------------------


@dataclass(frozen=True)
class MoveRequest:
    """One control step of motion, in normalised units (action in [-1, 1]^2: 2 mm, 15 deg)."""

    action: tuple[float, float]
    source: str  # "operator" or "policy"
    sent_s: float  # monotonic time it was sent; the control loop ignores requests older than its max age
    frame_id: int | None = None  # the frame the policy saw (None for the operator)
    step_index: int | None = None  # simulator: the physics step count of that frame (lockstep autonomy)


@dataclass(frozen=True)
class NewEpisode:
    """Simulator only: reset the environment (new anatomy seed, target, wire)."""

    seed: int
    target: str  # "bca" or "lcca"
    wire: str = "angled"


@dataclass(frozen=True)
class ResetStop:
    """Operator pressed "Reset stop": clear the control loop's latch (the GUI also clears the Event)."""


@dataclass(frozen=True)
class CancelMoves:
    """The mode no longer lets these sources move: drop a pending request of theirs, unapplied.

    Sent inside the mode machine's lock, after every move sent while the old mode held, so a move the
    policy sent just before autonomy ended (up to the watchdog's age) cannot still move the robot."""

    sources: tuple[str, ...]  # "operator", "policy"


@dataclass(frozen=True)
class HaltRobot:
    """Stop the robot now (GRBL: jog cancel; simulator: queued motion dropped) and drop pending moves,
    without latching STOP: the controlling browser was lost. The GUI has already left TELEOP/AUTONOMOUS."""

    reason: str


@dataclass(frozen=True)
class RobotAction:
    """An operator action on the real robot (only from the controlling browser; GRBL only):
    "set_origin" (the wire is at the access: position known), "unlock" (GRBL `$X`, after the operator
    confirmed), "reconnect" (re-open the serial port after a lost cable: position unknown)."""

    name: str


@dataclass(frozen=True)
class Shutdown:
    """Leave the control loop: stop the robot, disconnect, exit."""


# --- control process -> GUI ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlStatus:
    """Published every control tick (or a few times a second for a real robot)."""

    tick: int
    time_s: float  # monotonic
    connected: bool
    state: str
    advance_mm: float | None
    rotate_deg: float | None
    position_known: bool
    alarm: str | None
    stopped: bool  # the control loop's latch (STOP seen)
    applied_action: tuple[float, float]  # what was sent to the robot on this tick (normalised)
    applied_source: str  # "operator", "policy" or "none"
    tick_ms: float  # how long the tick's work took
    rate_hz: float  # measured tick rate
    target: str | None = None
    distance_to_target_mm: float | None = None
    tip_force_n: float | None = None
    episode_done: bool = False
    episode_success: bool = False
    warning: str | None = None
    tick_started_s: float = 0.0  # monotonic time the tick's robot work began (STOP checks: moves after a STOP)
    step_index: int | None = None  # simulator: physics steps done after this tick (frames carry the same count)
    position_lost: str | None = None  # why the robot's position is unknown until the origin is set (reset, cable)
    halts: int = 0  # HaltRobot messages the loop has carried out since it started
    halted_s: float = 0.0  # monotonic time the last one had stopped the robot


@dataclass(frozen=True)
class StopAck:
    """The control loop saw the STOP event and stopped the robot."""

    event_set_s: float  # monotonic time the STOP was requested (from the shared Value)
    seen_s: float  # monotonic time the control process saw it and latched (no further move is sent)
    robot_stopped_s: float  # monotonic time the robot reported stopped (real robot) / the in-flight step ended (sim)


@dataclass(frozen=True)
class WorkerEvent:
    """A worker reports something the operator must see (source ended, model failed to load...)."""

    worker: str  # "control" or "inference"
    kind: str  # "ready", "warning", "error", "source_ended"
    message: str


# --- frames and predictions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameMsg:
    """A frame travelling from its source through the model to the GUI."""

    frame_id: int
    acquired_s: float  # monotonic time the frame was acquired (the simulator: when its rendering began)
    images: dict[str, np.ndarray]  # plane -> (H, W) uint8
    target: str | None = None
    target_px: dict[str, np.ndarray] = field(default_factory=dict)  # plane -> (2,)
    route_px: dict[str, np.ndarray] = field(default_factory=dict)  # plane -> (R, 2) planned route (roadmap)
    distance_to_target_mm: float | None = None
    inserted_mm: float | None = None
    rotation_deg: float | None = None
    tip_force_n: float | None = None
    sim_time_s: float | None = None
    step_index: int | None = None  # simulator: physics steps done when this frame was rendered
    episode_seed: int | None = None  # simulator: the anatomy seed of the episode this frame shows


@dataclass(frozen=True)
class LiveFrame:
    """A frame on its way to the screen (console.live_feed), apart from the model's path: every frame the
    source produces, on a bounded latest-only queue. A large frame travels downscaled (console.live_frames)."""

    frame: FrameMsg  # its target_px / route_px stay in the source's pixels
    image_scale: float = 1.0  # the images' pixels per source pixel (1.0: as the source made them)


@dataclass(frozen=True)
class PlanePrediction:
    """The shape model's answer for one plane, made small enough to pass between processes."""

    curve_px: np.ndarray  # (S, 2) float32 dense curve, tip first
    control_points_px: np.ndarray  # (n, 2) float32
    tip_px: np.ndarray  # (2,) float32
    eos_confidence: float
    valid: bool
    encoder_attention: np.ndarray | None  # (h, w) uint8 0..255, coarse; upsampled for display
    cross_attention: np.ndarray | None  # (n, h, w) uint8 0..255, one map per predicted token
    latency_ms: float
    reason: str = ""  # why the prediction is invalid ("" when valid)


@dataclass(frozen=True)
class InferenceResult:
    frame: FrameMsg
    predictions: dict[str, PlanePrediction]  # plane -> prediction
    policy_action: tuple[float, float] | None  # None without a policy (or when it could not act)
    model_latency_ms: float  # all planes
    policy_latency_ms: float
    done_s: float  # monotonic
    dropped_frames: int  # frames skipped since the previous result (stale ones)
    error: str | None = None  # the prediction failed for this frame (the message says why)
    policy_note: str | None = None  # why the policy gave no action for this frame (None when it acted)
    policy_ran: bool = False  # the policy was asked on this frame (once per simulator step; every frame otherwise)
    policy_rule: str | None = None  # the stall recovery's phase when it, not the network, gave the action


def to_frame_msg(frame: Frame, target: str | None = None) -> FrameMsg:
    """A live source's frame (hardware.sources) as the console's message, stamped with its arrival time."""
    return FrameMsg(
        frame_id=int(frame.frame_id),
        acquired_s=time.monotonic(),
        images=dict(frame.images),
        target=target,
        target_px={k: np.asarray(v, float) for k, v in frame.target_px.items()},
        route_px={k: np.asarray(v, float) for k, v in frame.route_px.items()},
        distance_to_target_mm=frame.distance_to_target_mm,
    )
