"""Demonstration folders (common/formats/demos.py format) read as episode records for behaviour cloning.

Each episode keeps its framed steps (frame names, expert label, robot encoders), the target site in each view
and the planned route. Folders written without them (`splineformer simulate`) get both recomputed from the
simulator anatomy seed.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.formats.demos import read_episodes
from hardware.sim.anatomy.lumen import cumulative_length
from hardware.sim.anatomy.phantom import generate_phantom
from hardware.sim.anatomy.route import planned_route_mm
from hardware.sim.env import EnvConfig


@dataclass(frozen=True)
class StepRecord:
    frame_names: dict[str, str]  # view -> image name relative to the dataset folder
    action: np.ndarray  # (2,) expert label in [-1, 1]
    inserted_mm: float
    rotation_deg: float


@dataclass(frozen=True)
class EpisodeRecord:
    folder: Path
    episode: int
    target: str
    seed: int | None
    target_px: dict[str, np.ndarray]  # view -> (2,) target site, pixels
    steps: list[StepRecord]
    source: str  # "expert", "dart", "dagger", ...
    route_px: dict[str, np.ndarray] | None = None  # view -> (R, 2) planned route, pixels (None: unknown)


@functools.lru_cache(maxsize=32)
def _simulator_anatomy(seed: int, views: tuple[str, ...], size_px: int):
    """(vessel tree, view geometries) of a simulator anatomy, generated once per seed."""
    from hardware.sim.fluoro.renderer import view_geometries  # the renderer pulls in cv2 and scipy

    tree = generate_phantom(int(seed))
    return tree, view_geometries(tree, views, int(size_px))


def simulator_target_px(seed: int, target: str, views: tuple[str, ...], size_px: int) -> dict[str, np.ndarray]:
    """The target site of a simulator anatomy in each view (as NavigationEnv computes it), for demonstration
    folders written without meta.target_px (`splineformer simulate`)."""
    tree, geometries = _simulator_anatomy(int(seed), tuple(views), int(size_px))
    centreline = tree[target].centerline_mm
    cum = cumulative_length(centreline)
    s = min(EnvConfig().success_depth_mm, cum[-1])
    point = np.array([np.interp(s, cum, centreline[:, k]) for k in range(3)])
    return {v: geometries[v].project(point[None])[0] for v in views}


def simulator_route_px(seed: int, target: str, views: tuple[str, ...], size_px: int) -> dict[str, np.ndarray]:
    """The planned route of a simulator anatomy in each view (as NavigationEnv gives it)."""
    tree, geometries = _simulator_anatomy(int(seed), tuple(views), int(size_px))
    route = planned_route_mm(tree, target)
    return {v: geometries[v].project(route) for v in views}


def episode_route_px(folder: Path, demo, views: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The planned route per view from the episode's meta, else from the simulator anatomy seed, else None."""
    meta = demo.meta or {}
    where = f"{folder}/demonstrations/episode_{demo.episode:05d}.json"
    route = meta.get("route_px")
    if isinstance(route, dict):
        out = {}
        for view in views:
            value = np.asarray(route.get(view, []), dtype=np.float64)
            if value.ndim != 2 or value.shape[1] != 2 or len(value) < 2 or not np.all(np.isfinite(value)):
                raise ValueError(f"{where}: meta.route_px[{view!r}] is not a finite (R >= 2, 2) polyline")
            out[view] = value
        return out
    if demo.seed is not None and "size_px" in meta:
        return simulator_route_px(int(demo.seed), demo.target, views, int(meta["size_px"]))
    return None


def episode_target_px(folder: Path, demo, views: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The target site in each view, from the episode's meta (written by the policy collector and the console),
    else recomputed from the simulator anatomy seed."""
    meta = demo.meta or {}
    target_px = meta.get("target_px")
    where = f"{folder}/demonstrations/episode_{demo.episode:05d}.json"
    if not isinstance(target_px, dict) and demo.seed is not None and "size_px" in meta:
        return simulator_target_px(int(demo.seed), demo.target, views, int(meta["size_px"]))
    if not isinstance(target_px, dict):
        raise ValueError(f"{where}: meta.target_px (target site per view, pixels) is missing")
    out = {}
    for view in views:
        if view not in target_px:
            raise ValueError(f"{where}: meta.target_px has no view {view!r}")
        value = np.asarray(target_px[view], dtype=np.float64).reshape(-1)
        if value.shape != (2,) or not np.all(np.isfinite(value)):
            raise ValueError(f"{where}: meta.target_px[{view!r}] is not a finite (x, y) pair")
        out[view] = value
    return out


def load_episode_records(dirs: list[Path], views: tuple[str, ...], *, min_steps: int = 2,
                         wires: tuple[str, ...] = ("angled",)) -> list[EpisodeRecord]:
    """Every episode of every folder with at least `min_steps` framed steps and a wire in `wires`.

    Steps without frames (datasets rendered with --every > 1) are left out."""
    records = []
    for folder in dirs:
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"demonstration folder not found: {folder}")
        for demo in read_episodes(folder):
            framed = [s for s in demo.steps if s.frame_ids]
            if len(framed) < min_steps or demo.wire not in wires:
                continue
            target_px = episode_target_px(folder, demo, views)
            steps = []
            for i, s in enumerate(framed):
                missing = [v for v in views if v not in s.frame_ids]
                if missing:
                    raise ValueError(f"{folder}: episode {demo.episode} step {i} has no frame for views {missing}")
                steps.append(StepRecord({v: s.frame_ids[v] for v in views}, np.asarray(s.action, np.float32),
                                        float(s.inserted_mm), float(s.rotation_deg)))
            source = str(demo.meta.get("source", demo.steps[0].source if demo.steps else "expert"))
            records.append(EpisodeRecord(folder, demo.episode, demo.target, demo.seed, target_px, steps, source,
                                         episode_route_px(folder, demo, views)))
    if not records:
        raise ValueError(f"no usable episodes in {[str(d) for d in dirs]}")
    return records


def read_grey(path: Path) -> np.ndarray:
    """(H, W) uint8 frame of a demonstration folder."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


def used_steps(record: EpisodeRecord, stride: int) -> list[int]:
    """Indices of the steps trained on: every `stride`-th (all with stride 1)."""
    return list(range(0, len(record.steps), max(1, int(stride))))
