"""Rerun trial recordings written by model/policy/recording.py, read back with Rerun's own reader."""

from __future__ import annotations

import types
import warnings

import numpy as np
import pytest

from model.policy.agents import AgentStep
from model.policy.recording import TrialRecorder


def _read_entities(path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        counts: dict[str, int] = {}
        for chunk in RrdReader(path).stream():
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.to_record_batch().num_rows
    return counts


def test_recording_holds_frames_spline_and_actions(tmp_path):
    recorder = TrialRecorder(tmp_path, jpeg_quality=60, every_n_steps=2)
    rng = np.random.default_rng(0)
    path = recorder.begin(3, policy="splineformer", target="lcca", seed=500000)
    for k in range(6):
        obs = types.SimpleNamespace(
            images={"ap": rng.integers(0, 255, (128, 128), dtype=np.uint8), "lat": np.zeros((128, 128), np.uint8)},
            target_px={"ap": [10.0, 10.0], "lat": [20.0, 20.0]}, inserted_mm=2.0 * k, rotation_deg=0.0,
            tip_force_n=0.1)
        step = AgentStep(np.zeros(2), {"ap": rng.uniform(0, 128, (20, 2)), "lat": rng.uniform(0, 128, (20, 2))},
                         {}, {}, {}, {})
        recorder.log_step(k, 0.2 * k, obs, [0.5, -0.1], step)
    recorder.end(success=True, steps=6, time_s=1.2)
    assert path.name == "trial_003_splineformer_lcca.rrd"
    counts = _read_entities(path)
    assert counts["/ap/image"] == 3  # every second step
    assert counts["/ap/predicted_spline"] == 3
    assert counts["/action/translation"] == 6
    assert counts["/robot/tip_force_n"] == 6
    assert counts["/log"] == 2
    assert path.stat().st_size < 400_000  # JPEG frames keep it small


def test_recorder_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="jpeg_quality"):
        TrialRecorder(tmp_path, jpeg_quality=0)
    with pytest.raises(RuntimeError, match="before begin"):
        TrialRecorder(tmp_path).log_step(0, 0.0, types.SimpleNamespace(images={}), [0, 0])
