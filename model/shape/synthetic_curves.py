"""Tiny synthetic guidewire datasets (smooth random curves on noisy backgrounds) for tests and smoke runs.

Not the simulator: no anatomy, no physics. A curve starts at a random tip inside the frame and runs with a
slowly turning heading until it leaves the frame; it is drawn dark and anti-aliased on a smooth noisy
background. Written as DIR/annotations.xml (CVAT 1.1) + DIR/images/*.png, like `splineformer simulate`;
optionally with frames that show no wire (CVAT images without a polyline).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.formats.cvat import Annotation, write_cvat


def random_polyline(rng: np.random.Generator, size_px: int, step_px: float = 2.0) -> np.ndarray:
    """(K, 2) tip-first polyline from a point inside the frame to the frame border."""
    margin = 0.2 * size_px
    point = rng.uniform(margin, size_px - margin, size=2)
    heading = rng.uniform(0, 2 * np.pi)
    turn = 0.0
    points = [point.copy()]
    for _ in range(20 * size_px):
        turn = 0.9 * turn + rng.normal(0, 0.01)
        heading += turn
        point = point + step_px * np.array([np.cos(heading), np.sin(heading)])
        if np.any(point < 0) or np.any(point > size_px):
            points.append(np.clip(point, 0, size_px))
            break
        points.append(point.copy())
    return np.asarray(points)


def render_frame(rng: np.random.Generator, points_px: np.ndarray, size_px: int) -> np.ndarray:
    """(S, S) uint8 frame: smooth background + dark anti-aliased wire (darker tip) + noise."""
    background = cv2.GaussianBlur(rng.normal(0, 1, (size_px, size_px)).astype(np.float32), (0, 0), size_px / 10)
    background = 170 + 25 * background / (np.abs(background).max() + 1e-6)
    shift = 4
    wire = np.zeros((size_px, size_px), np.uint8)
    pts = np.round(points_px * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(wire, [pts], False, 255, thickness=int(rng.integers(1, 3)), lineType=cv2.LINE_AA, shift=shift)
    tip = np.round(points_px[:6] * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    tip_mask = np.zeros_like(wire)
    cv2.polylines(tip_mask, [tip], False, 255, thickness=3, lineType=cv2.LINE_AA, shift=shift)
    darkness = rng.uniform(40, 110)
    image = background - darkness * wire / 255.0 - 0.5 * darkness * tip_mask / 255.0
    image = image + rng.normal(0, rng.uniform(2, 8), image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def render_empty_frame(rng: np.random.Generator, size_px: int) -> np.ndarray:
    """(S, S) uint8 frame like render_frame's without a wire: smooth background + noise."""
    background = cv2.GaussianBlur(rng.normal(0, 1, (size_px, size_px)).astype(np.float32), (0, 0), size_px / 10)
    image = 170 + 25 * background / (np.abs(background).max() + 1e-6)
    image = image + rng.normal(0, rng.uniform(2, 8), image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_dataset(
    folder: Path | str, frames: int, size_px: int = 64, seed: int = 0, videos: int = 4, no_wire: int = 0
) -> Path:
    """Write `frames` synthetic frames (spread over `videos` tasks, two views each) and their CVAT XML, then
    `no_wire` frames without a wire (images without a polyline), spread over the same tasks."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    annotations = []
    for index in range(frames):
        points = random_polyline(rng, size_px)
        while np.linalg.norm(np.diff(points, axis=0), axis=1).sum() < 0.25 * size_px:
            points = random_polyline(rng, size_px)
        name = f"images/{index:05d}.png"
        cv2.imwrite(str(folder / name), render_frame(rng, points, size_px))
        video = index % videos
        view = "ap" if (index // videos) % 2 == 0 else "lat"
        task = f"{video % 2}-bca-j-{video}-{view}"
        annotations.append(Annotation(name=name, width=size_px, height=size_px, points_px=points, task=task))
    for index in range(frames, frames + no_wire):
        name = f"images/{index:05d}.png"
        cv2.imwrite(str(folder / name), render_empty_frame(rng, size_px))
        video = index % videos
        view = "ap" if (index // videos) % 2 == 0 else "lat"
        task = f"{video % 2}-bca-j-{video}-{view}"
        annotations.append(Annotation(name=name, width=size_px, height=size_px, points_px=np.zeros((0, 2)), task=task))
    write_cvat(folder / "annotations.xml", annotations)
    return folder
