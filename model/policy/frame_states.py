"""Per-frame view states of demonstration folders (`FrameStates`), cached per shape model.

The spline policy is trained on the shape model's *own predictions* for every demonstration frame, so that
training and test inputs match; those predictions are computed once per (dataset folder, shape checkpoint)
and cached in `DIR/cache/states_<checkpoint id>.npz`. `state="gt"` uses the simulator's ground-truth wire
instead (pipeline development only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.formats.cvat import read_cvat
from common.polyline import resample_even
from model.policy.episodes import EpisodeRecord, read_grey, used_steps
from model.policy.features import ViewState

CURVE_CACHE_POINTS = 64  # predicted curves are stored resampled to this many points, tip first


def resample_curve(curve_px: np.ndarray, count: int = CURVE_CACHE_POINTS) -> np.ndarray:
    """(S, 2) curve, tip first -> (count, 2) float32 spread evenly by arc length (the cache's fixed size)."""
    return resample_even(np.asarray(curve_px, np.float64).reshape(-1, 2), count).astype(np.float32)


@dataclass
class FrameStates:
    """Per-frame view states of one dataset folder: name -> index into arrays."""

    index: dict[str, int]
    curves: np.ndarray  # (N, CURVE_CACHE_POINTS, 2) float32 px, tip first
    sizes: np.ndarray  # (N, 2) int (W, H)
    eos: np.ndarray  # (N,)
    valid: np.ndarray  # (N,) bool
    pooled: np.ndarray | None  # (N, d) or None

    def view_state(self, name: str, target_px: np.ndarray, route_px: np.ndarray | None = None) -> ViewState:
        i = self.index.get(name)
        if i is None:
            raise KeyError(f"no cached state for frame {name!r}")
        return ViewState(self.curves[i], (int(self.sizes[i, 0]), int(self.sizes[i, 1])), target_px,
                         float(self.eos[i]), bool(self.valid[i]), None if self.pooled is None else self.pooled[i],
                         route_px)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        names = np.array(sorted(self.index, key=self.index.get))
        extra = {} if self.pooled is None else {"pooled": self.pooled}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, names=names, curves=self.curves, sizes=self.sizes, eos=self.eos, valid=self.valid, **extra)
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> FrameStates:
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["names"]]
            return FrameStates({n: i for i, n in enumerate(names)}, data["curves"], data["sizes"], data["eos"],
                               data["valid"].astype(bool), data["pooled"] if "pooled" in data.files else None)


def frame_names(records: list[EpisodeRecord], folder: Path, views: tuple[str, ...], stride: int = 1) -> list[str]:
    """Every frame of `folder` that a trained step shows, each once, in episode order."""
    names = []
    seen = set()
    for r in records:
        if r.folder != folder:
            continue
        for k in used_steps(r, stride):
            s = r.steps[k]
            for v in views:
                n = s.frame_names[v]
                if n not in seen:
                    seen.add(n)
                    names.append(n)
    return names


def ground_truth_states(folder: Path, names: list[str]) -> FrameStates:
    """Stand-in state for pipeline development: the simulator's exact projected wire (annotations.xml)."""
    annotations = {a.name: a for a in read_cvat(Path(folder) / "annotations.xml", tip="first")}
    curves, sizes, valid, index = [], [], [], {}
    for name in names:
        a = annotations.get(name)
        index[name] = len(curves)
        if a is None:  # the wire was out of view: an invalid state (the builder keeps the last valid one)
            w, h = read_grey(Path(folder) / name).shape[1::-1]
            curves.append(np.tile(np.array([w / 2.0, h / 2.0], np.float32), (CURVE_CACHE_POINTS, 1)))
            sizes.append((w, h))
            valid.append(False)
            continue
        curves.append(resample_curve(a.points_px))
        sizes.append((a.width, a.height))
        valid.append(True)
    n = len(curves)
    return FrameStates(index, np.asarray(curves, np.float32).reshape(n, CURVE_CACHE_POINTS, 2),
                       np.asarray(sizes, np.int32).reshape(n, 2), np.ones(n, np.float32), np.asarray(valid, bool),
                       None)


def predicted_states(folder: Path, names: list[str], predictor, *, batch_size: int = 32,
                     progress: bool = True) -> FrameStates:
    """Runs the shape model on every named frame of `folder` once."""
    from tqdm import tqdm

    curves, sizes, eos, valid, pooled = [], [], [], [], []
    bar = tqdm(total=len(names), desc=f"shape predictions {Path(folder).name}", unit="frame", disable=not progress)
    for start in range(0, len(names), batch_size):
        chunk = names[start:start + batch_size]
        images = [read_grey(Path(folder) / n) for n in chunk]
        for image, p in zip(images, predictor.predict_batch(images, attention=False), strict=True):
            curve = np.asarray(p.curve_px, np.float64).reshape(-1, 2)
            tip = np.asarray(p.tip_px, np.float64).reshape(2)
            if curve.shape[0] == 0 or not np.all(np.isfinite(curve)):
                curve = tip[None]
            curves.append(resample_curve(curve))
            sizes.append((image.shape[1], image.shape[0]))
            eos.append(float(p.eos_confidence))
            valid.append(bool(p.valid))
            pooled.append(np.asarray(p.pooled_features, np.float32).reshape(-1))
        bar.update(len(chunk))
    bar.close()
    n = len(curves)
    return FrameStates({nm: i for i, nm in enumerate(names)}, np.asarray(curves, np.float32).reshape(n, -1, 2),
                       np.asarray(sizes, np.int32).reshape(n, 2), np.asarray(eos, np.float32),
                       np.asarray(valid, bool), np.stack(pooled) if pooled else None)


def cached_states(records: list[EpisodeRecord], views: tuple[str, ...], *, state: str, predictor=None,
                  checkpoint_id: str = "", progress: bool = True, stride: int = 1) -> dict[Path, FrameStates]:
    """FrameStates per folder; predictions are cached in DIR/cache/states_<checkpoint>.npz and extended."""
    out = {}
    for folder in sorted({r.folder for r in records}):
        names = frame_names(records, folder, views, stride)
        if state == "gt":
            out[folder] = ground_truth_states(folder, names)
            continue
        cache_path = folder / "cache" / f"states_{checkpoint_id}.npz"
        cached = FrameStates.load(cache_path) if cache_path.exists() else None
        todo = names if cached is None else [n for n in names if n not in cached.index]
        if todo and predictor is None:
            raise ValueError(f"{folder}: {len(todo)} frames have no cached prediction and no shape model was given")
        if todo:
            fresh = predicted_states(folder, todo, predictor, progress=progress)
            cached = fresh if cached is None else merge_states(cached, fresh)
            cached.save(cache_path)
        out[folder] = cached
    return out


def merge_states(a: FrameStates, b: FrameStates) -> FrameStates:
    offset = len(a.index)
    index = dict(a.index)
    index.update({n: i + offset for n, i in b.index.items()})
    pooled = None if a.pooled is None or b.pooled is None else np.concatenate([a.pooled, b.pooled])
    return FrameStates(index, np.concatenate([a.curves, b.curves]), np.concatenate([a.sizes, b.sizes]),
                       np.concatenate([a.eos, b.eos]), np.concatenate([a.valid, b.valid]), pooled)
