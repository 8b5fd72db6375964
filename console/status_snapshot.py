"""The numbers on the console's status panel, as one dict (also read by tests)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from console.liveness import CONTROL_PROCESS, INFERENCE_WORKER

if TYPE_CHECKING:
    from console.app import ConsoleApp


def status_snapshot(app: ConsoleApp) -> dict:
    status = app.latest_status
    result = app.latest_result
    policy = app.last_policy
    return {
        "mode": app.modes.mode.value,
        "mode_reason": app.modes.reason,
        "robot_connected": app._robot_connected(),  # False too while the control process does not respond
        "control_responding": app.worker_watch.responding(CONTROL_PROCESS),
        "inference_responding": app.worker_watch.responding(INFERENCE_WORKER),
        "frame_hold": app.frame_hold.note,  # TELEOP on a stale frame: "frame stale (X.X s): holding still"
        "robot_halts": status.halts if status else 0,
        "robot_state": status.state if status else "Unknown",
        "advance_mm": status.advance_mm if status else None,
        "rotate_deg": status.rotate_deg if status else None,
        "position_known": bool(status and status.position_known),
        "position_lost": status.position_lost if status else None,  # why the origin must be set again
        "control_rate_hz": status.rate_hz if status else 0.0,
        "stopped_latch": bool(status and status.stopped),
        "fps": app.timings.fps,
        "frames_processed": app.frames_processed,
        "frames_dropped": app.frames_dropped,
        "model_latency_ms": result.model_latency_ms if result else None,
        "policy_latency_ms": policy.latency_ms if policy else None,
        "policy_action": policy.action if policy else None,
        "policy_note": policy.note if policy else None,
        "policy_rule": policy.rule if policy else None,
        "distance_to_target_mm": status.distance_to_target_mm if status else None,
        "tip_force_n": status.tip_force_n if status else None,
        "recording": str(app.run_path) if app.run_path else None,
        "frames_recorded": app.recorder.frames_recorded if app.recorder else 0,
        "stop_latency_ms": list(app.timings.stop_latency_ms),
        "display_latency_ms": list(app.timings.display_latency_ms),  # overlays: their frame -> handed to viser
        "live_latency_ms": list(app.timings.live_latency_ms),  # live frames: acquired -> handed to viser
        **app.live_feed.stats.snapshot(),  # live_fps, overlay_fps, display_bytes_per_s (client id -> B/s), ...
        "warnings": [w for _, w in app.warnings],
        "worker_dead": app.worker_dead,
        "target": app.target,
    }
