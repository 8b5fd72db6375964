"""All frames of a dataset in memory once: uint8 images at the model's size, spline tokens, GT polylines.

Reading thousands of PNGs and fitting a spline to each takes minutes on two cores, so the result is cached
next to the data as `DIR/.splineformer_cache_{S}px_{L}tok.pt` and reused while `annotations.xml` is
unchanged (same size and modification time). Frames whose polyline cannot be fitted are skipped and counted.

Images without a polyline (CVAT: no guidewire in the frame) are kept in the on-disk cache with `has_wire`
False, all-padding tokens and no points; `load_frame_cache` hands them out only with `include_empty=True`
(training a model with a wire head), so every other reader sees the frames it always saw. A cache written
before `has_wire` existed holds no such frames: it serves readers without `include_empty` and is rebuilt
for the others.
"""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from model.shape.bspline import SplineFitError, curve_to_tokens, fit_polyline, pad_tokens
from model.shape.dataset import ANNOTATION_FILE, load_frame, load_samples, video_key

CACHE_VERSION = 2


@dataclass
class FrameCache:
    """Frames of one or more dataset folders; row i of every field is frame i."""

    images: torch.Tensor  # (N, S, S) uint8
    tokens: torch.Tensor  # (N, L, 3) float32 in [0, 1], zero padded
    eos: torch.Tensor  # (N, L) float32, 1 at the last real token
    mask: torch.Tensor  # (N, L) bool, True = real token
    points: list[np.ndarray]  # N polylines (K_i, 2) float32, tip first, in ORIGINAL frame pixels
    frame_size_px: np.ndarray  # (N, 2) int original (width, height)
    names: list[str]  # image path relative to its folder
    videos: list[str]  # video key (task without the view) for splitting
    tasks: list[str]  # full task names
    skipped: int = 0  # frames whose polyline could not be fitted
    has_wire: torch.Tensor | None = None  # (N,) bool, False = no guidewire in the frame; None = all True

    def __post_init__(self) -> None:
        if self.has_wire is None:
            self.has_wire = torch.ones(len(self.names), dtype=torch.bool)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size_px(self) -> int:
        return int(self.images.shape[-1])

    def subset(self, index: np.ndarray | list[int]) -> FrameCache:
        index = np.asarray(index, dtype=np.int64)
        tindex = torch.from_numpy(index)
        return FrameCache(
            images=self.images[tindex], tokens=self.tokens[tindex], eos=self.eos[tindex], mask=self.mask[tindex],
            points=[self.points[i] for i in index], frame_size_px=self.frame_size_px[index],
            names=[self.names[i] for i in index], videos=[self.videos[i] for i in index],
            tasks=[self.tasks[i] for i in index], skipped=0, has_wire=self.has_wire[tindex],
        )

    def model_points(self, i: int) -> np.ndarray:
        """GT polyline of frame i in the model's S x S pixel frame."""
        scale = self.image_size_px / self.frame_size_px[i].astype(np.float64)
        return self.points[i] * scale

    def normalised_images(self, index: torch.Tensor | slice) -> torch.Tensor:
        """(B, 1, S, S) float32 in [-1, 1] (the reference's (x - 0.5) / 0.5)."""
        return self.images[index].float().div_(127.5).sub_(1.0)[:, None]


def _load_one(job: tuple[str, str, int, int, np.ndarray, int, int, float | None]):
    path, name, width, height, points, size, max_tokens, spacing_px = job
    image = load_frame(Path(path))
    if image.shape != (height, width):
        raise ValueError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, annotation says {width}x{height}")
    if image.shape != (size, size):
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    if not len(points):  # no wire in this frame: nothing to fit
        return (image, np.zeros((0, 3), np.float32)), None
    scaled = points * np.array([size / width, size / height])
    try:
        fit = fit_polyline(
            scaled, max_control_points=max_tokens, image_size_px=(size, size), control_spacing_px=spacing_px, frame=name
        )
    except SplineFitError as error:
        return None, str(error)
    return (image, curve_to_tokens(fit.curve, (size, size))), None


def _build_folder(folder: Path, size: int, max_tokens: int, workers: int, spacing_px: float | None,
                  tip: str = "first") -> dict:
    samples = load_samples([folder], include_empty=True, tip=tip)
    jobs = [
        (str(root / a.name), a.name, a.width, a.height, np.asarray(a.points_px, np.float64), size, max_tokens, spacing_px)
        for a, root in samples
    ]
    if workers > 1 and len(jobs) > 64:
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            results = pool.map(_load_one, jobs, chunksize=32)
    else:
        results = [_load_one(job) for job in jobs]
    images, tokens, points, sizes, names, tasks = [], [], [], [], [], []
    skipped = 0
    for (annotation, _), (result, _error) in zip(samples, results, strict=True):
        if result is None:
            skipped += 1
            continue
        images.append(result[0])
        tokens.append(result[1])
        points.append(np.asarray(annotation.points_px, np.float32))
        sizes.append((annotation.width, annotation.height))
        names.append(annotation.name)
        tasks.append(annotation.task or annotation.name.split("/")[0])
    if not images:
        raise ValueError(f"{folder}: no usable frames ({skipped} skipped)")
    padded, eos, mask = pad_tokens(tokens, max_tokens)
    has_wire = mask.any(axis=1)
    eos[~has_wire] = 0.0  # pad_tokens marks the last row of an empty sequence
    videos = [video_key(a) for (a, _), (r, _) in zip(samples, results, strict=True) if r is not None]
    return {
        "version": CACHE_VERSION,
        "images": torch.from_numpy(np.stack(images)),
        "tokens": torch.from_numpy(padded),
        "eos": torch.from_numpy(eos),
        "mask": torch.from_numpy(mask),
        "points": points,
        "frame_size_px": np.asarray(sizes, np.int64),
        "names": names,
        "videos": [f"{folder.name}/{v}" for v in videos],
        "tasks": tasks,
        "skipped": skipped,
        "has_wire": torch.from_numpy(has_wire),
    }


def _stamp(xml: Path) -> tuple[int, int]:
    stat = xml.stat()
    return stat.st_size, stat.st_mtime_ns


def load_frame_cache(
    dirs: list[str | Path],
    image_size_px: int,
    max_tokens: int,
    *,
    workers: int = 2,
    use_disk_cache: bool = True,
    control_spacing_px: float | None = None,
    include_empty: bool = False,
    tip: str = "first",
) -> FrameCache:
    """Frames of every folder (DIR/annotations.xml + images), from the on-disk cache when it is current.

    `control_spacing_px` is the spline targets' control-point spacing (model.shape.bspline.fit_polyline); None
    fits by tolerance alone. `include_empty` also returns the frames without a wire (`has_wire` False). A
    folder may also be given as its CVAT file (images named relative to the file's folder); `tip` says which
    end of each polyline is the tip (common.formats.cvat.read_cvat).
    """
    parts = []
    for folder in map(Path, dirs):
        xml = folder if folder.suffix.lower() == ".xml" else folder / ANNOTATION_FILE
        if not xml.is_file():
            raise FileNotFoundError(f"dataset {folder}: no {xml.name}" if xml == folder
                                    else f"dataset folder {folder} has no {ANNOTATION_FILE}")
        spacing = "" if control_spacing_px is None else f"_{control_spacing_px:g}sp"
        tag = "" if xml.name == ANNOTATION_FILE else f"_{xml.stem}"
        tag += "" if tip == "first" else f"_tip{tip}"
        cache_file = xml.parent / f".splineformer_cache{tag}_{image_size_px}px_{max_tokens}tok{spacing}.pt"
        data = None
        if use_disk_cache and cache_file.is_file():
            try:
                data = torch.load(cache_file, weights_only=False)
            except Exception:  # noqa: BLE001 - a broken cache is rebuilt
                data = None
            if data is not None and (data.get("version") != CACHE_VERSION or data.get("stamp") != _stamp(xml)):
                data = None
            if data is not None and include_empty and "has_wire" not in data:
                data = None  # written before frames without a wire were kept
        if data is None:
            data = _build_folder(folder, image_size_px, max_tokens, workers, control_spacing_px, tip)
            data["stamp"] = _stamp(xml)
            if use_disk_cache:
                tmp = cache_file.with_name(cache_file.name + ".tmp")
                torch.save(data, tmp)
                tmp.replace(cache_file)
        if not include_empty:
            data = _wire_frames_only(data)
            if not data["names"]:
                raise ValueError(f"{folder}: no frame with a wire ({data['skipped']} skipped)")
        parts.append(data)
    return FrameCache(
        images=torch.cat([p["images"] for p in parts]),
        tokens=torch.cat([p["tokens"] for p in parts]),
        eos=torch.cat([p["eos"] for p in parts]),
        mask=torch.cat([p["mask"] for p in parts]),
        points=[q for p in parts for q in p["points"]],
        frame_size_px=np.concatenate([p["frame_size_px"] for p in parts]),
        names=[q for p in parts for q in p["names"]],
        videos=[q for p in parts for q in p["videos"]],
        tasks=[q for p in parts for q in p["tasks"]],
        skipped=sum(p["skipped"] for p in parts),
        has_wire=torch.cat([p["has_wire"] for p in parts]),
    )


def _wire_frames_only(data: dict) -> dict:
    """One folder's cached fields without the frames that hold no wire."""
    has_wire = data.get("has_wire")
    if has_wire is None:  # an older cache: every frame has a wire
        return {**data, "has_wire": torch.ones(len(data["names"]), dtype=torch.bool)}
    if bool(has_wire.all()):
        return data
    keep = np.flatnonzero(has_wire.numpy())
    tkeep = torch.from_numpy(keep)
    out = dict(data)
    for key in ("images", "tokens", "eos", "mask", "has_wire"):
        out[key] = data[key][tkeep]
    out["frame_size_px"] = data["frame_size_px"][keep]
    for key in ("points", "names", "videos", "tasks"):
        out[key] = [data[key][i] for i in keep]
    return out


def split_videos(cache: FrameCache, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, held out) with whole videos held out (about `fraction` of the videos)."""
    videos = sorted(set(cache.videos))
    rng = np.random.default_rng(seed)
    rng.shuffle(videos)
    count = max(1, int(round(fraction * len(videos)))) if len(videos) > 1 else 0
    held = set(videos[:count])
    index = np.arange(len(cache))
    is_held = np.array([v in held for v in cache.videos], dtype=bool)
    if count == 0:  # a single video: hold out a slice of its frames instead
        is_held = index >= int(len(cache) * (1 - fraction))
    return index[~is_held], index[is_held]
