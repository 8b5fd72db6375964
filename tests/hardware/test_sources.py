"""Frame sources: video file, image folder (bi-planar names), capture device; ends and failures are reported."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from console.messages import to_frame_msg
from hardware.frames import FrameSourceEnded
from hardware.sources import (
    CaptureSource,
    ImageFolderSource,
    VideoFileSource,
    check_source,
    open_source,
    parse_source,
    to_gray,
)


def write_video(path, frames=5, size=(64, 48)):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 100.0, size)
    assert writer.isOpened()
    for i in range(frames):
        image = np.full((size[1], size[0], 3), 20 * i, np.uint8)
        writer.write(image)
    writer.release()


def test_video_file_plays_then_ends(tmp_path):
    path = tmp_path / "run.avi"
    write_video(path, frames=5)
    with VideoFileSource(path, fps=200) as source:
        frames = [source.read() for _ in range(5)]
        with pytest.raises(FrameSourceEnded, match="5 frames"):
            source.read()
    assert [f.frame_id for f in frames] == [1, 2, 3, 4, 5]
    image = frames[2].images["ap"]
    assert image.shape == (48, 64) and image.dtype == np.uint8
    assert abs(int(image.mean()) - 40) <= 3  # grayscale of the written frame


def test_image_folder_groups_planes_by_index(tmp_path):
    episode = tmp_path / "images" / "00001"
    episode.mkdir(parents=True)
    for step in range(3):
        cv2.imwrite(str(episode / f"ap_{step:04d}.png"), np.full((32, 32), 10 + step, np.uint8))
        cv2.imwrite(str(episode / f"lat_{step:04d}.png"), np.full((32, 32), 100 + step, np.uint8))
    cv2.imwrite(str(episode / "ap_0003.png"), np.zeros((32, 32), np.uint8))  # lat missing: skipped
    source = ImageFolderSource(tmp_path, fps=1000)
    assert source.planes == ("ap", "lat")
    frames = [source.read() for _ in range(3)]
    with pytest.raises(FrameSourceEnded):
        source.read()
    assert [int(f.images["ap"][0, 0]) for f in frames] == [10, 11, 12]
    assert [int(f.images["lat"][0, 0]) for f in frames] == [100, 101, 102]


def test_image_folder_of_plain_names_is_one_plane(tmp_path):
    for name in ("b.png", "a.jpg", "c.bmp"):
        cv2.imwrite(str(tmp_path / name), np.full((16, 16, 3), 50, np.uint8))
    source = ImageFolderSource(tmp_path, fps=1000)
    assert source.planes == ("ap",)
    assert [f.images["ap"].shape for f in (source.read(), source.read(), source.read())] == [(16, 16)] * 3


def test_unreadable_image_is_an_oserror_naming_the_file(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"not a png")
    source = ImageFolderSource(tmp_path, fps=1000)
    with pytest.raises(OSError, match="broken.png"):
        source.read()


def test_parse_source_errors_are_clear(tmp_path):
    assert parse_source("sim") == ("sim", "")
    assert parse_source("capture:2") == ("capture", 2)
    assert parse_source("capture:/dev/video7") == ("capture", "/dev/video7")
    assert parse_source(str(tmp_path)) == ("folder", str(tmp_path))
    assert parse_source("capture:0,1") == ("capture2", (0, 1))
    with pytest.raises(ValueError, match="needs a device"):
        parse_source("capture:")
    with pytest.raises(ValueError, match="two devices"):
        parse_source("capture:0,1,2")
    with pytest.raises(FileNotFoundError, match="missing.mp4"):
        parse_source(str(tmp_path / "missing.mp4"))
    with pytest.raises(FileNotFoundError, match="no such file"):
        parse_source(str(tmp_path / "nothing"))
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a video"):
        parse_source(str(tmp_path / "notes.txt"))
    with pytest.raises(ValueError, match="no images"):
        ImageFolderSource(tmp_path)


def test_missing_capture_device_is_reported():
    with pytest.raises(OSError, match="capture device"):
        CaptureSource("/dev/video-does-not-exist")
    with pytest.raises(OSError, match="capture device"):
        open_source("capture:/dev/video-does-not-exist")


def test_check_source_names_an_absent_capture_device():
    # No /dev/video99 on any test machine (the CI box has no capture device at all).
    with pytest.raises(OSError, match=r"capture:99: capture device 99: /dev/video99 does not exist"):
        check_source("capture:99")
    with pytest.raises(OSError, match="capture device '/dev/video-does-not-exist'"):
        check_source("capture:0,/dev/video-does-not-exist" if Path("/dev/video0").exists()
                     else "capture:/dev/video-does-not-exist")
    assert check_source("sim") == ("sim", "")


def test_console_refuses_to_start_on_an_absent_capture_device(tmp_path, capsys):
    from console.cli import main

    assert main(["console", "--source", "capture:99", "--runs-dir", str(tmp_path), "--no-record",
                 "--http-port", "0"]) == 2
    err = capsys.readouterr().err
    assert "capture device 99" in err and "/dev/video99 does not exist" in err
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


def test_to_gray_handles_depths_and_channels():
    assert to_gray(np.full((4, 4, 4), 255, np.uint8), "x").shape == (4, 4)
    assert int(to_gray(np.full((4, 4), 65535, np.uint16), "x")[0, 0]) == 255
    assert int(to_gray(np.full((4, 4), 1.0, np.float32), "x")[0, 0]) == 255
    with pytest.raises(ValueError, match="frame 3"):
        to_gray(np.zeros((2, 2, 2, 2)), "frame 3")


def test_frame_message_keeps_images(tmp_path):
    path = tmp_path / "v.avi"
    write_video(path, frames=1)
    with VideoFileSource(path, fps=200) as source:
        msg = to_frame_msg(source.read(), target="bca")
    assert msg.target == "bca" and msg.images["ap"].dtype == np.uint8 and msg.step_index is None
