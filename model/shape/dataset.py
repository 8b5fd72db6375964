"""Torch dataset of (frame, spline tokens) pairs from CVAT annotations, and a split that keeps videos whole."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from common.formats.cvat import Annotation, read_cvat
from model.shape.bspline import MAX_CONTROL_POINTS, curve_to_tokens, fit_polyline, pad_tokens

Sample = tuple[Annotation, Path]  # an annotation and the folder its image name is relative to

ANNOTATION_FILE = "annotations.xml"


def load_samples(
    dirs: list[str | Path], *, label: str = "guidewire", tip: str = "first", include_empty: bool = False
) -> list[Sample]:
    """Every annotated frame of each dataset folder (DIR/annotations.xml plus the images it names); with
    `include_empty` also the images without a polyline (no wire: `points_px` of shape (0, 2))."""
    samples: list[Sample] = []
    for folder in map(Path, dirs):
        xml = folder / ANNOTATION_FILE if folder.is_dir() else folder
        samples += [(a, xml.parent) for a in read_cvat(xml, label=label, tip=tip, include_empty=include_empty)]
    return samples


def video_key(annotation: Annotation) -> str:
    """The video a frame belongs to: the task name without its camera/view suffix (both planes stay together)."""
    task = annotation.task or annotation.name.split("/")[0]
    return re.sub(r"-(1|2|ap|lat)$", "", task)


def split_by_video(samples: list[Sample], test_fraction: float = 0.2, seed: int = 0) -> tuple[list[Sample], list[Sample]]:
    """Stratified split by video: frames of one video never straddle train and test.

    Strata are the task name's condition prefix (e.g. "0-bca-straight"), so each condition is split on its own.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    rng = np.random.default_rng(seed)
    videos_by_stratum: dict[str, list[str]] = {}
    for annotation, _ in samples:
        key = video_key(annotation)
        stratum = key.rsplit("-", 1)[0] if "-" in key else ""
        videos = videos_by_stratum.setdefault(stratum, [])
        if key not in videos:
            videos.append(key)
    test_videos: set[str] = set()
    for stratum in sorted(videos_by_stratum):
        videos = sorted(videos_by_stratum[stratum])
        rng.shuffle(videos)
        count = int(round(test_fraction * len(videos)))
        test_videos.update(videos[:count])
    train = [s for s in samples if video_key(s[0]) not in test_videos]
    test = [s for s in samples if video_key(s[0]) in test_videos]
    return train, test


def load_frame(path: Path) -> np.ndarray:
    """Grayscale uint8 (H, W); a missing or unreadable image raises an error naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"image cannot be decoded: {path}")
    return image


class SplineDataset(Dataset):
    """Items: image (1, S, S) float32 in [-1, 1], tokens (L, 3), eos (L,), mask (L,) bool, points_px (K, 2),
    has_wire () bool. A frame without a wire (samples from `load_samples(..., include_empty=True)`) has
    all-padding tokens (mask and eos all zero) and no points."""

    def __init__(self, samples: list[Sample], *, image_size_px: int = 256, max_tokens: int = MAX_CONTROL_POINTS):
        self.samples = samples
        self.image_size_px = image_size_px
        self.max_tokens = max_tokens
        self._tokens: list[np.ndarray] = []
        self._points: list[np.ndarray] = []
        size = (image_size_px, image_size_px)
        for annotation, _ in samples:
            scale = np.array([image_size_px / annotation.width, image_size_px / annotation.height])
            points = annotation.points_px * scale
            if not len(points):
                self._tokens.append(np.zeros((0, 3), np.float32))
                self._points.append(np.zeros((0, 2), np.float32))
                continue
            fit = fit_polyline(points, max_control_points=max_tokens, image_size_px=size, frame=annotation.name)
            self._tokens.append(curve_to_tokens(fit.curve, size))
            self._points.append(points.astype(np.float32))

    def __len__(self) -> int:
        return len(self.samples)

    def load_image(self, index: int) -> np.ndarray:
        """(S, S) uint8 frame resized to the model's input size."""
        annotation, root = self.samples[index]
        image = load_frame(root / annotation.name)
        if image.shape != (annotation.height, annotation.width):
            raise ValueError(
                f"{root / annotation.name}: image is {image.shape[1]}x{image.shape[0]}, "
                f"annotation says {annotation.width}x{annotation.height}"
            )
        if image.shape != (self.image_size_px, self.image_size_px):
            image = cv2.resize(image, (self.image_size_px, self.image_size_px), interpolation=cv2.INTER_AREA)
        return image

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        image = torch.from_numpy(self.load_image(index)).float().div(255.0).sub(0.5).div(0.5)[None]  # (1, S, S)
        tokens, eos, mask = pad_tokens([self._tokens[index]], self.max_tokens)
        has_wire = len(self._tokens[index]) > 0
        eos *= has_wire  # pad_tokens marks the last row of an empty sequence
        return {
            "image": image,
            "tokens": torch.from_numpy(tokens[0]),  # (L, 3)
            "eos": torch.from_numpy(eos[0]),  # (L,)
            "mask": torch.from_numpy(mask[0]),  # (L,)
            "points_px": torch.from_numpy(self._points[index]),  # (K, 2), variable K: use collate_samples
            "has_wire": torch.tensor(has_wire),
        }


def collate_samples(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor | list[torch.Tensor]]:
    """Stack fixed-size fields; keep the variable-length ground-truth polylines as a list."""
    batch: dict[str, torch.Tensor | list[torch.Tensor]] = {
        key: torch.stack([item[key] for item in items]) for key in ("image", "tokens", "eos", "mask", "has_wire")
    }
    batch["points_px"] = [item["points_px"] for item in items]
    return batch
