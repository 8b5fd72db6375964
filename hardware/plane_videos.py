"""A bi-planar video source: a folder holding one video per plane, `ap.mp4` and `lat.mp4` (any of
hardware.sources.VIDEO_SUFFIXES), read frame by frame in step and replayed at the AP video's frame rate."""

from __future__ import annotations

import re
import time
from pathlib import Path

from hardware.frames import Frame, FrameSource, FrameSourceEnded

_PLANE_VIDEO = re.compile(r"^(ap|lat)$", re.IGNORECASE)


def plane_videos(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """Plane -> video file of a folder laid out as this source expects ({} when it is not)."""
    found = {p.stem.lower(): p for p in sorted(folder.iterdir())
             if p.is_file() and p.suffix.lower() in suffixes and _PLANE_VIDEO.match(p.stem)}
    return found if "ap" in found else {}


class PlaneVideosSource(FrameSource):
    """One video per plane, read in step (the AP video paces the replay; the others follow unpaced)."""

    def __init__(self, videos: dict[str, Path], loop: bool = False) -> None:
        from hardware.sources import VideoFileSource

        self.planes = tuple(sorted(videos, key=lambda p: (p != "ap", p)))
        self.sources = {}
        try:
            for plane in self.planes:
                self.sources[plane] = VideoFileSource(videos[plane], loop=loop)
        except (OSError, ValueError):
            self.close()
            raise
        for plane in self.planes[1:]:
            self.sources[plane]._pace.period_s = 0.0  # the AP video sets the pace
        self._index = 0

    def read(self) -> Frame:
        images = {}
        for plane, source in self.sources.items():
            try:
                images[plane] = source.read().images["ap"]
            except FrameSourceEnded as end:
                raise FrameSourceEnded(f"plane {plane}: {end}") from end
        self._index += 1
        return Frame(self._index, time.monotonic(), images)

    def close(self) -> None:
        for source in self.sources.values():
            source.close()
