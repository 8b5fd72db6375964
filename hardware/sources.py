"""Frame sources (hardware.frames.FrameSource): video file, image folder, capture device.

The simulator is not here: its frames come from the environment that the control process steps.

Source specs (the console's `--source`):
    sim                     the embedded simulator (default)
    PATH.mp4 / .avi / ...   a video file, replayed at its own frame rate
    DIR                     a folder of images, replayed in name order at `fps`; files named
                            `<plane>_<n>.<ext>` (e.g. the simulator's `ap_0031.png`, `lat_0031.png`)
                            are grouped by n into bi-planar frames
    DIR with ap.mp4, lat.mp4  a bi-planar video: one video per plane, in step (hardware.plane_videos)
    loop:SPEC               a video or folder source replayed in a loop (frame numbers keep counting)
    capture:N               an OpenCV capture device by index (e.g. a frame grabber)
    capture:/dev/videoN     an OpenCV capture device by path
    capture:N,M             two devices: a bi-planar system (AP from the first, LAT from the second)

Every frame is grayscale uint8 (colour input is converted). `read()` raises FrameSourceEnded at the end
and OSError when the device fails; the console reports both and keeps running.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

from hardware.frames import Frame, FrameSource, FrameSourceEnded

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v")
_PLANE_NAME = re.compile(r"^(?P<plane>ap|lat|[a-z]+)_(?P<index>\d+)$", re.IGNORECASE)


def to_gray(image: np.ndarray, where: str) -> np.ndarray:
    """Any uint8/uint16/float image, gray or BGR(A) -> (H, W) uint8."""
    import cv2

    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY if a.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if a.ndim != 2:
        raise ValueError(f"{where}: expected a 2-D or colour image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a / 257.0).astype(np.uint8)
    elif a.dtype != np.uint8:
        a = np.clip(a.astype(np.float64) * (255.0 if float(np.nanmax(a)) <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


class _Paced:
    """Releases frames no faster than `fps` (a replay plays in real time)."""

    def __init__(self, fps: float) -> None:
        self.period_s = 1.0 / fps if fps > 0 else 0.0
        self.next_s: float | None = None

    def wait(self) -> None:
        now = time.monotonic()
        if self.next_s is not None and self.next_s > now:
            time.sleep(self.next_s - now)
        self.next_s = max(now, self.next_s or now) + self.period_s


class VideoFileSource(FrameSource):
    """A video file (one plane, "ap"), replayed at its own frame rate (or `fps`)."""

    def __init__(self, path: str | Path, fps: float | None = None, loop: bool = False) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: video file not found")
        self.capture = cv2.VideoCapture(str(self.path))
        if not self.capture.isOpened():
            raise ValueError(f"{self.path}: OpenCV cannot open this video")
        native = float(self.capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = float(fps or (native if 1.0 <= native <= 240.0 else 15.0))
        self.loop = loop
        self._pace = _Paced(self.fps)
        self._index = 0
        self._start = time.monotonic()

    def read(self) -> Frame:
        import cv2

        ok, image = self.capture.read()
        if not ok and self.loop and self._index > 0:
            self.capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self.capture.read()
        if not ok:
            raise FrameSourceEnded(f"{self.path}: end of video after {self._index} frames")
        self._pace.wait()
        self._index += 1
        return Frame(self._index, time.monotonic(), {"ap": to_gray(image, f"{self.path} frame {self._index}")})

    def close(self) -> None:
        self.capture.release()


class ImageFolderSource(FrameSource):
    """A folder of images (searched recursively, name order) replayed at `fps`.

    Files named `<plane>_<n>` in the same folder are one bi-planar frame (all planes must be present).
    """

    def __init__(self, folder: str | Path, fps: float = 10.0, loop: bool = False) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: image folder not found")
        files = sorted(p for p in self.folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not files:
            raise ValueError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        groups: dict[tuple[str, int], dict[str, Path]] = {}
        for path in files:
            match = _PLANE_NAME.match(path.stem)
            if match is None:
                groups = {}
                break
            key = (str(path.parent), int(match["index"]))
            groups.setdefault(key, {})[match["plane"].lower()] = path
        if groups:
            planes = sorted({p for g in groups.values() for p in g}, key=lambda p: (p != "ap", p))
            self.planes = tuple(planes)
            self.frames = [g for _, g in sorted(groups.items()) if set(g) == set(planes)]
        else:
            self.planes = ("ap",)
            self.frames = [{"ap": p} for p in files]
        if not self.frames:
            raise ValueError(f"{self.folder}: no frame has every plane {list(self.planes)}")
        self.loop = loop
        self._pace = _Paced(fps)
        self._index = 0

    def read(self) -> Frame:
        import cv2

        if self._index >= len(self.frames):
            if not self.loop:
                raise FrameSourceEnded(f"{self.folder}: all {len(self.frames)} frames shown")
            self._index = 0
        group = self.frames[self._index]
        images = {}
        for plane, path in group.items():
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise OSError(f"{path}: cannot read this image")
            images[plane] = to_gray(image, str(path))
        self._pace.wait()
        self._index += 1
        return Frame(self._index, time.monotonic(), images)


class CaptureSource(FrameSource):
    """A live capture device (OpenCV index or device path), e.g. a frame grabber on the X-ray video out."""

    def __init__(self, device: int | str, max_failures: int = 10) -> None:
        import cv2

        self.device = device
        self.capture = cv2.VideoCapture(device)
        if not self.capture.isOpened():
            raise OSError(f"capture device {device!r}: cannot open (is it connected? permissions?)")
        self.max_failures = max_failures
        self._index = 0

    def read(self) -> Frame:
        for _ in range(self.max_failures):
            ok, image = self.capture.read()
            if ok:
                self._index += 1
                return Frame(self._index, time.monotonic(), {"ap": to_gray(image, f"capture {self.device}")})
            time.sleep(0.02)
        raise OSError(f"capture device {self.device!r}: {self.max_failures} reads failed in a row")

    def close(self) -> None:
        self.capture.release()


class BiplaneCaptureSource(FrameSource):
    """Two capture devices read as one bi-planar frame (AP, LAT)."""

    planes = ("ap", "lat")

    def __init__(self, ap: CaptureSource, lat: CaptureSource) -> None:
        self.sources = {"ap": ap, "lat": lat}
        self._index = 0

    def read(self) -> Frame:
        images = {plane: source.read().images["ap"] for plane, source in self.sources.items()}
        self._index += 1
        return Frame(self._index, time.monotonic(), images)

    def close(self) -> None:
        for source in self.sources.values():
            source.close()


def _device(text: str, spec: str) -> int | str:
    text = text.strip()
    if not text:
        raise ValueError(f"--source {spec}: needs a device index or path, e.g. capture:0")
    return int(text) if text.isdigit() else text


def parse_source(spec: str) -> tuple[str, object]:
    """('sim', '') | ('video', path) | ('videos', path) | ('folder', path) | ('capture', index or path) |
    ('capture2', (a, b)); a `loop:` spec gives ('loop', (kind, value)) of the spec after it."""
    spec = str(spec).strip()
    if spec.startswith("loop:"):
        kind, value = parse_source(spec[len("loop:"):])
        if kind not in ("video", "videos", "folder"):
            raise ValueError(f"--source {spec}: only a video or a folder can be replayed in a loop")
        return "loop", (kind, value)
    if spec in ("", "sim"):
        return "sim", ""
    if spec.startswith("capture:"):
        rest = spec[len("capture:"):]
        if "," in rest:
            parts = rest.split(",")
            if len(parts) != 2:
                raise ValueError(f"--source {spec}: a bi-planar capture names two devices, e.g. capture:0,1")
            return "capture2", (_device(parts[0], spec), _device(parts[1], spec))
        return "capture", _device(rest, spec)
    path = Path(spec)
    if path.is_dir():
        from hardware.plane_videos import plane_videos

        return ("videos" if plane_videos(path, VIDEO_SUFFIXES) else "folder"), str(path)
    if path.suffix.lower() in VIDEO_SUFFIXES:
        if not path.is_file():
            raise FileNotFoundError(f"--source {spec}: video file not found")
        return "video", str(path)
    if not path.exists():
        raise FileNotFoundError(f"--source {spec}: no such file or folder (use sim, a video, a folder or capture:N)")
    raise ValueError(f"--source {spec}: not a video ({', '.join(VIDEO_SUFFIXES)}) nor an image folder")


def capture_device_error(device: int | str) -> str | None:
    """Why capture `device` cannot be used (None: it opened). On Linux a missing /dev/video node is named
    without touching OpenCV; otherwise the device is opened once and released."""
    import sys

    node = Path(f"/dev/video{device}") if isinstance(device, int) else Path(device)
    if (sys.platform.startswith("linux") or not isinstance(device, int)) and not node.exists():
        return f"capture device {device!r}: {node} does not exist (no such device)"
    import cv2

    capture = cv2.VideoCapture(device)
    try:
        if not capture.isOpened():
            return f"capture device {device!r}: cannot open {node} (is it connected? permissions?)"
    finally:
        capture.release()
    return None


def check_source(spec: str) -> tuple[str, object]:
    """parse_source, and for a capture source also that every device opens (OSError naming the device):
    the console checks its source this way at start, before anything runs."""
    kind, value = parse_source(spec)
    devices = (value,) if kind == "capture" else value if kind == "capture2" else ()
    for device in devices:
        why = capture_device_error(device)
        if why:
            raise OSError(f"--source {spec}: {why}")
    return kind, value


def open_source(spec: str) -> FrameSource:
    kind, value = parse_source(spec)
    loop = kind == "loop"
    if loop:
        kind, value = value
    if kind == "video":
        return VideoFileSource(value, loop=loop)
    if kind == "videos":
        from hardware.plane_videos import PlaneVideosSource, plane_videos

        return PlaneVideosSource(plane_videos(Path(value), VIDEO_SUFFIXES), loop=loop)
    if kind == "folder":
        return ImageFolderSource(value, loop=loop)
    if kind == "capture":
        return CaptureSource(value)
    if kind == "capture2":
        ap = CaptureSource(value[0])
        try:
            return BiplaneCaptureSource(ap, CaptureSource(value[1]))
        except OSError:
            ap.close()
            raise
    raise ValueError("the simulator source lives in the control process, not in hardware.sources")
