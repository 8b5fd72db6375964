"""The run recorder (console.recorder.RunRecorder) read back with Rerun's own reader."""

from __future__ import annotations

import time

import cv2
import numpy as np

from console.messages import FrameMsg, InferenceResult, PlanePrediction
from console.recorder import FrameRecord, RunRecorder, thin_curve
from console.rrd_reader import read_columns


def _record(index: int, wall_s: float, with_maps: bool) -> FrameRecord:
    rng = np.random.default_rng(index)
    image = rng.integers(60, 200, (96, 96), dtype=np.uint8)  # (H, W)
    curve = np.stack([np.linspace(5, 90, 41), np.linspace(90, 10, 41)], axis=1).astype(np.float32)  # (S, 2)
    encoder = rng.integers(0, 255, (64, 64), dtype=np.uint8) if with_maps else None  # (64, 64)
    cross = rng.integers(0, 255, (5, 64, 64), dtype=np.uint8) if with_maps else None  # (n, 64, 64)
    prediction = PlanePrediction(curve, curve[::8].copy(), curve[0].copy(), 0.8, True, encoder, cross, 5.0)
    frame = FrameMsg(index, time.monotonic(), {"ap": image, "lat": image[::-1].copy()}, "bca",
                     {"ap": np.array([40.0, 8.0]), "lat": np.array([50.0, 9.0])}, inserted_mm=float(index),
                     rotation_deg=0.0, step_index=index)
    result = InferenceResult(frame, {"ap": prediction, "lat": prediction}, (0.5, 0.0), 5.0, 0.1, time.monotonic(), 0)
    return FrameRecord(index, wall_s, result, (0.5, 0.0), "policy", float(index), 0.0, "Jog", 20.0)


def test_every_frame_recorded_attention_once_a_second_and_small(tmp_path):
    path = tmp_path / "run.rrd"
    recorder = RunRecorder(path, {"robot": "sim"})
    start = time.time()
    records = [_record(i, start + 0.1 * i, with_maps=True) for i in range(30)]  # 3 s of frames, maps on all
    for record in records:
        recorder.record_frame(record)
    recorder.close()
    columns = read_columns(path)
    for plane in ("ap", "lat"):
        assert columns[f"/{plane}/image"]["frame"] == list(range(30))
        # Attention maps at most about once a second (0.8 s apart at least), the cross maps at 32 px.
        frames = columns[f"/{plane}/attention/cross"]["frame"]
        assert 3 <= len(frames) <= 4 and frames[0] == 0, frames
        assert columns[f"/{plane}/attention/encoder"]["frame"] == frames
    tensor = columns["/ap/attention/cross"]["Tensor:data"][0][0]
    assert tensor["shape"] == [5, 32, 32] and tensor["names"] == ["token", "y", "x"]
    # The frames are JPEGs that decode to the recorded images (lossy, close).
    blob = columns["/ap/image"]["EncodedImage:blob"][7]
    decoded = cv2.imdecode(np.frombuffer(bytes(blob[0] if isinstance(blob[0], list) else blob), np.uint8),
                           cv2.IMREAD_GRAYSCALE)
    original = records[7].result.frame.images["ap"]
    assert decoded.shape == original.shape
    assert np.abs(decoded.astype(int) - original).mean() < 12
    # The spline keeps both ends of the dense curve.
    strip = np.asarray(columns["/ap/spline"]["LineStrips2D:strips"][0][0], float)
    curve = records[0].result.predictions["ap"].curve_px
    assert np.allclose(strip[0], curve[0]) and np.allclose(strip[-1], curve[-1])
    assert len(strip) == len(thin_curve(curve)) < len(curve)


def test_thin_curve_keeps_the_last_point():
    for n in (2, 3, 4, 5, 10, 11):
        curve = np.arange(2 * n, dtype=np.float32).reshape(n, 2)  # (n, 2)
        thinned = thin_curve(curve)
        assert np.array_equal(thinned[0], curve[0]) and np.array_equal(thinned[-1], curve[-1])
        assert len(thinned) <= max(3, n // 2 + 1)
