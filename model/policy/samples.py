"""Training samples from episode records: state vectors and expert labels, one row per trained step.

`build_policy_arrays` runs the spline policy's state builder over every episode in order (the same code path
as in the loop); `build_image_arrays` does the same for the image-only baseline, with downscaled frames cached
per folder in `DIR/cache/frames_<size>.npz`. `split_by_seed` keeps whole anatomies on one side of the
training / validation split.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hardware.robot import MAX_ADVANCE_MM_PER_STEP
from model.policy.config import PolicyConfig
from model.policy.episodes import EpisodeRecord, read_grey, used_steps
from model.policy.frame_states import FrameStates
from model.policy.image_bc import ImageBCStateBuilder
from model.policy.state import PolicyStateBuilder


@dataclass
class PolicyArrays:
    """The spline policy's training samples, one row per trained step."""

    compact: np.ndarray  # (N, C) float32
    pooled: np.ndarray  # (N, P) float32
    actions: np.ndarray  # (N, 2) float32 expert labels
    episode: np.ndarray  # (N,) int index into records
    seeds: np.ndarray  # (N,) anatomy seed of each step (-1 unknown)


RETREAT_LABEL = -0.5  # a label translating back at least this fast (action units) is a pull-back
FOLLOWED_MOVE = -0.25  # an executed move translating back at least this fast followed one


def ignored_pull_back(label_advance, moved_mm):
    """Whether a label said pull back (advance <= RETREAT_LABEL) and the move executed after it (mm on the
    insertion encoder) did not follow it; scalars or arrays."""
    return (np.asarray(label_advance) <= RETREAT_LABEL) & (np.asarray(moved_mm) / MAX_ADVANCE_MM_PER_STEP > FOLLOWED_MOVE)


def unfollowed_retreat_steps(record: EpisodeRecord, after_steps: int) -> set[int]:
    """Steps whose label is a pull-back that the driver has not followed for `after_steps` steps in a row.

    In DAgger the expert labels states it is not driving, and it keeps its own memory: once it decides to pull
    back and re-approach it says "pull back" until the tip is where it wanted, while the policy pushes on or
    turns in place. Those labels depend on a history the policy cannot see; learned as they are, they teach
    it to pull back at random (it then cycled up and down the arch). Leaving them out leaves the network
    steering, and the pull-back after a long stall to model/policy/stall_recovery.py. Moves are read off the encoders."""
    if after_steps < 1 or len(record.steps) <= after_steps:
        return set()
    inserted = np.array([s.inserted_mm for s in record.steps])
    advance = np.array([s.action[0] for s in record.steps])
    retreat = advance <= RETREAT_LABEL
    ignored = ignored_pull_back(advance[:-1], np.diff(inserted))  # (N-1,) step t said pull back, the driver did not
    run, out = 0, set()
    for t in range(1, len(record.steps)):
        run = run + 1 if ignored[t - 1] else 0
        if retreat[t] and run >= after_steps:
            out.add(t)
    return out


def build_policy_arrays(records: list[EpisodeRecord], states: dict[Path, FrameStates],
                        config: PolicyConfig, stride: int = 1,
                        leave_out: list[set[int]] | None = None) -> PolicyArrays:
    """Runs PolicyStateBuilder over every episode in order (the same code path as in the loop); with
    stride > 1 only every stride-th step is a training sample (the history still sees every step).
    `leave_out[e]`: steps of episode e that are no training sample either (e.g. `unfollowed_retreat_steps`)."""
    if stride > 1 and config.tip_history:
        raise ValueError("training on a frame subsample (stride > 1) needs PolicyConfig.tip_history=False")
    compact, pooled, actions, episode, seeds = [], [], [], [], []
    builder = PolicyStateBuilder(config)
    for e, record in enumerate(records):
        if config.route_features and record.route_px is None:
            raise ValueError(f"{record.folder}: episode {record.episode} has no planned route (meta.route_px or "
                             "a simulator seed), which this policy's route features need")
        route = record.route_px or {}
        builder.reset()
        fs = states[record.folder]
        used = set(used_steps(record, stride)) - (leave_out[e] if leave_out else set())
        for k, step in enumerate(record.steps):
            if k not in used:
                builder.observe_robot(step.inserted_mm, step.rotation_deg)
                continue
            views = [fs.view_state(step.frame_names[v], record.target_px[v], route.get(v)) for v in config.views]
            if not config.pooled_dim:
                views = [replace(v, pooled=None) for v in views]
            c, p = builder.build(views, record.target, step.inserted_mm, step.rotation_deg)
            compact.append(c)
            pooled.append(p)
            actions.append(step.action)
            episode.append(e)
            seeds.append(-1 if record.seed is None else int(record.seed))
    return PolicyArrays(np.stack(compact), np.stack(pooled), np.stack(actions).astype(np.float32),
                        np.asarray(episode), np.asarray(seeds))


def concat_arrays(a: PolicyArrays, b: PolicyArrays) -> PolicyArrays:
    """Samples of both (e.g. predicted-state and ground-truth-state samples of the same episodes)."""
    return PolicyArrays(np.concatenate([a.compact, b.compact]), np.concatenate([a.pooled, b.pooled]),
                        np.concatenate([a.actions, b.actions]), np.concatenate([a.episode, b.episode]),
                        np.concatenate([a.seeds, b.seeds]))


def split_by_seed(seeds: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (train, val) masks: whole anatomies go to one side."""
    unique = np.unique(seeds)
    rng = np.random.default_rng(seed)
    n_val = max(1, int(round(len(unique) * val_fraction))) if len(unique) > 1 and val_fraction > 0 else 0
    val_seeds = set(rng.permutation(unique)[:n_val].tolist())
    val = np.array([s in val_seeds for s in seeds])
    return ~val, val


def build_image_arrays(records: list[EpisodeRecord], config, *, progress: bool = True):
    """(frames (N, V, S, S) uint8, side (N, D) float32, actions (N, 2), seeds (N,)); frames cached per folder."""
    from tqdm import tqdm

    builder = ImageBCStateBuilder(config)
    frames, side, actions, seeds = [], [], [], []
    cache: dict[Path, dict[str, np.ndarray]] = {}
    total = sum(len(r.steps) for r in records)
    bar = tqdm(total=total, desc="image-bc frames", unit="step", disable=not progress)
    for record in records:
        builder.reset()
        small = cache.setdefault(record.folder, _load_small_frames(record.folder, config.image_px))
        for step in record.steps:
            images = {}
            for v in config.views:
                name = step.frame_names[v]
                if name not in small:
                    small[name] = _small(read_grey(record.folder / name), config.image_px)
                images[v] = small[name]
            sizes = {v: _frame_size(record.folder, step.frame_names[v]) for v in config.views}
            f, s = builder.build(images, record.target_px, record.target, step.inserted_mm, step.rotation_deg,
                                 image_size_px=sizes)
            frames.append(np.clip((f * 0.5 + 0.5) * 255.0 + 0.5, 0, 255).astype(np.uint8))
            side.append(s)
            actions.append(step.action)
            seeds.append(-1 if record.seed is None else int(record.seed))
            bar.update(1)
    bar.close()
    for folder, small in cache.items():
        _save_small_frames(folder, config.image_px, small)
    return np.stack(frames), np.stack(side), np.stack(actions).astype(np.float32), np.asarray(seeds)


_FRAME_SIZES: dict[Path, tuple[int, int]] = {}


def _frame_size(folder: Path, name: str) -> tuple[int, int]:
    """(W, H) of the frames of a folder (all frames of a dataset share one size)."""
    if folder not in _FRAME_SIZES:
        h, w = read_grey(folder / name).shape[:2]
        _FRAME_SIZES[folder] = (w, h)
    return _FRAME_SIZES[folder]


def _small(image: np.ndarray, size_px: int) -> np.ndarray:
    import cv2

    return cv2.resize(image, (size_px, size_px), interpolation=cv2.INTER_AREA)


def _load_small_frames(folder: Path, size_px: int) -> dict[str, np.ndarray]:
    path = folder / "cache" / f"frames_{size_px}.npz"
    if not path.exists():
        return {}
    with np.load(path, allow_pickle=False) as data:
        return {str(n): f for n, f in zip(data["names"], data["frames"], strict=True)}


def _save_small_frames(folder: Path, size_px: int, small: dict[str, np.ndarray]) -> None:
    path = folder / "cache" / f"frames_{size_px}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    names = sorted(small)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, names=np.array(names), frames=np.stack([small[n] for n in names]))
    tmp.replace(path)
