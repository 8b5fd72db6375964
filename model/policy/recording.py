"""Rerun recordings of closed-loop navigation trials (`splineformer navigate --record DIR`).

One `.rrd` file per trial: both views as JPEG (kept small), the predicted spline and tip of each view drawn
over them, the target site, the action, inserted length, rotation and tip force as scalars, and a text
log line at the start and end. Timelines: `step` (sequence) and `sim_time` (simulated seconds).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class TrialRecorder:
    """Writes `DIR/trial_<NNN>_<policy>_<target>.rrd`. Use `begin`, `log_step` per step, then `end`."""

    def __init__(self, folder: Path, *, jpeg_quality: int = 70, every_n_steps: int = 1) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        if every_n_steps < 1:
            raise ValueError(f"every_n_steps must be >= 1, got {every_n_steps}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = jpeg_quality
        self.every_n_steps = every_n_steps
        self._rec = None
        self.path: Path | None = None
        self.paths: list[Path] = []

    def begin(self, trial: int, *, policy: str, target: str, seed: int, wire: str = "angled") -> Path:
        import rerun as rr

        self.end_if_open()
        self.path = self.folder / f"trial_{trial:03d}_{policy}_{target}.rrd"
        self._rec = rr.RecordingStream("splineformer-navigate", recording_id=f"{policy}-{target}-{seed}-{trial}")
        self._rec.save(str(self.path))
        self._rec.log("log", rr.TextLog(f"trial {trial}: policy {policy}, target {target}, anatomy seed {seed}, "
                                        f"wire {wire}"), static=True)
        self.paths.append(self.path)
        return self.path

    def log_step(self, step: int, time_s: float, obs, action, agent_step=None) -> None:
        """One control step: frames (every `every_n_steps`), overlays, action and robot scalars."""
        import rerun as rr

        if self._rec is None:
            raise RuntimeError("TrialRecorder.log_step before begin()")
        rec = self._rec
        rec.set_time("step", sequence=int(step))
        rec.set_time("sim_time", duration=float(time_s))
        if step % self.every_n_steps == 0:
            for view, image in obs.images.items():
                rec.log(f"{view}/image", rr.Image(np.asarray(image)).compress(jpeg_quality=self.jpeg_quality))
                target = getattr(obs, "target_px", {}) or {}
                if view in target:
                    rec.log(f"{view}/target", rr.Points2D([np.asarray(target[view], float)], radii=4.0,
                                                          colors=[(255, 200, 0)]))
                if agent_step is not None and view in agent_step.curves_px:
                    curve = np.asarray(agent_step.curves_px[view], np.float32)
                    rec.log(f"{view}/predicted_spline", rr.LineStrips2D([curve], colors=[(0, 220, 255)], radii=1.0))
                    rec.log(f"{view}/predicted_tip", rr.Points2D([curve[0]], radii=3.0, colors=[(255, 60, 60)]))
        action = np.asarray(action, float).reshape(2)
        rec.log("action/translation", rr.Scalars([action[0]]))
        rec.log("action/rotation", rr.Scalars([action[1]]))
        rec.log("robot/inserted_mm", rr.Scalars([float(obs.inserted_mm)]))
        rec.log("robot/rotation_deg", rr.Scalars([float(obs.rotation_deg)]))
        rec.log("robot/tip_force_n", rr.Scalars([float(getattr(obs, "tip_force_n", 0.0))]))

    def end(self, *, success: bool, steps: int, time_s: float) -> None:
        import rerun as rr

        if self._rec is None:
            return
        self._rec.log("log", rr.TextLog(f"{'success' if success else 'failure'} after {steps} steps, "
                                        f"{time_s:.1f} s simulated"))
        self._rec.flush()
        self._rec.disconnect()
        self._rec = None

    def end_if_open(self) -> None:
        if self._rec is not None:
            self.end(success=False, steps=-1, time_s=float("nan"))
