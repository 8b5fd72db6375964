"""A folder of one video per plane (ap.mp4, lat.mp4) is a bi-planar source read in step; `loop:` replays a
video or a folder in a loop with frame numbers that keep counting."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hardware.frames import FrameSourceEnded
from hardware.sources import open_source, parse_source


def _video(path, frames: int, level: int, size: int = 64) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (size, size), False)
    for i in range(frames):
        writer.write(np.full((size, size), level + 4 * i, np.uint8))
    writer.release()


def test_folder_of_plane_videos_gives_both_planes_in_step_then_ends(tmp_path):
    _video(tmp_path / "ap.mp4", 3, 40)
    _video(tmp_path / "lat.mp4", 3, 160)
    assert parse_source(str(tmp_path)) == ("videos", str(tmp_path))
    with open_source(str(tmp_path)) as source:
        assert source.planes == ("ap", "lat")
        frames = [source.read() for _ in range(3)]
        with pytest.raises(FrameSourceEnded):
            source.read()
    assert [f.frame_id for f in frames] == [1, 2, 3]
    for frame in frames:
        assert set(frame.images) == {"ap", "lat"} and frame.images["ap"].shape == (64, 64)
        assert frame.images["ap"].mean() < 100 < frame.images["lat"].mean()  # each plane from its own video


def test_loop_replays_a_video_with_frame_numbers_that_keep_counting(tmp_path):
    _video(tmp_path / "clip.mp4", 2, 40)
    spec = f"loop:{tmp_path / 'clip.mp4'}"
    assert parse_source(spec) == ("loop", ("video", str(tmp_path / "clip.mp4")))
    with open_source(spec) as source:
        ids = [source.read().frame_id for _ in range(5)]
    assert ids == [1, 2, 3, 4, 5]


def test_loop_refuses_a_capture_device():
    with pytest.raises(ValueError, match="only a video or a folder"):
        parse_source("loop:capture:0")
