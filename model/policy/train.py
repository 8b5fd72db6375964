"""Behaviour cloning from demonstration folders (common/formats/demos.py format) for the spline policy and the
image-only baseline.

The spline policy is trained on the shape model's *own predictions* for every demonstration frame, so that
training and test inputs match; those predictions are computed once per (dataset folder, shape checkpoint)
and cached in `DIR/cache/`. Episodes are split into training and validation by anatomy seed.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.formats.demos import read_episodes
from model.policy.spline import PolicyConfig, PolicyStateBuilder, SplinePolicy, ViewState, build_network

CURVE_CACHE_POINTS = 64  # predicted curves are stored resampled to this many points, tip first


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
    from hardware.sim.anatomy.phantom import generate_phantom
    from hardware.sim.fluoro.renderer import view_geometries

    tree = generate_phantom(int(seed))
    return tree, view_geometries(tree, views, int(size_px))


def simulator_target_px(seed: int, target: str, views: tuple[str, ...], size_px: int) -> dict[str, np.ndarray]:
    """The target site of a simulator anatomy in each view (as NavigationEnv computes it), for demonstration
    folders written without meta.target_px (`splineformer simulate`)."""
    from hardware.sim.anatomy.lumen import cumulative_length
    from hardware.sim.env import EnvConfig

    tree, geometries = _simulator_anatomy(int(seed), tuple(views), int(size_px))
    centreline = tree[target].centerline_mm
    cum = cumulative_length(centreline)
    s = min(EnvConfig().success_depth_mm, cum[-1])
    point = np.array([np.interp(s, cum, centreline[:, k]) for k in range(3)])
    return {v: geometries[v].project(point[None])[0] for v in views}


def simulator_route_px(seed: int, target: str, views: tuple[str, ...], size_px: int) -> dict[str, np.ndarray]:
    """The planned route of a simulator anatomy in each view (as NavigationEnv gives it)."""
    from hardware.sim.anatomy.route import planned_route_mm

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
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


def file_digest(path: Path, length: int = 12) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length]


def resample_curve(curve_px: np.ndarray, count: int = CURVE_CACHE_POINTS) -> np.ndarray:
    from model.policy.spline import resample_even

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


def used_steps(record: EpisodeRecord, stride: int) -> list[int]:
    """Indices of the steps trained on: every `stride`-th (all with stride 1)."""
    return list(range(0, len(record.steps), max(1, int(stride))))


def frame_names(records: list[EpisodeRecord], folder: Path, views: tuple[str, ...], stride: int = 1) -> list[str]:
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
    from common.formats.cvat import read_cvat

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


@dataclass
class PolicyArrays:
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
    from hardware.robot import MAX_ADVANCE_MM_PER_STEP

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


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings for either policy kind."""

    epochs: int = 30
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    seed: int = 0
    rotation_weight: float = 1.0  # loss weight of the rotation component (translation has 1)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.learning_rate <= 0:
            raise ValueError("epochs, batch_size and learning_rate must be positive")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


def _action_mse(actions, target) -> float:
    return float(((actions - target) ** 2).mean())


def train_spline_policy(arrays: PolicyArrays, config: PolicyConfig, train: TrainConfig, *, out_dir: Path,
                        meta: dict | None = None, progress: bool = True, log=print) -> tuple[SplinePolicy, dict]:
    """Fits the policy; writes out_dir/policy.{safetensors,json} (best validation loss) and history.json."""
    import torch
    from tqdm import tqdm

    torch.manual_seed(train.seed)
    train_mask, val_mask = split_by_seed(arrays.seeds, train.val_fraction, train.seed)
    net = build_network(config)
    net.set_normalisation(arrays.compact[train_mask], arrays.pooled[train_mask] if config.pooled_dim else None)
    opt = torch.optim.AdamW(net.parameters(), lr=train.learning_rate, weight_decay=train.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs)
    tc = torch.as_tensor(arrays.compact)
    tp = torch.as_tensor(arrays.pooled)
    ta = torch.as_tensor(arrays.actions)
    idx_train = np.flatnonzero(train_mask)
    idx_val = np.flatnonzero(val_mask)
    rng = np.random.default_rng(train.seed)
    history = []
    best = float("inf")
    policy = SplinePolicy(config, net, dict(meta or {}))
    start = time.monotonic()
    for epoch in tqdm(range(train.epochs), desc="train-policy", unit="epoch", disable=not progress):
        net.train()
        total, count = 0.0, 0
        for b in np.array_split(rng.permutation(idx_train), max(1, len(idx_train) // train.batch_size)):
            raw = net(tc[b], tp[b] if config.pooled_dim else None)
            total += _optimizer_step(net, opt, net.loss(raw, ta[b], train.rotation_weight)) * len(b)
            count += len(b)
        sched.step()
        val_loss = _evaluate(net, tc, tp, ta, idx_val, config.pooled_dim > 0, train.rotation_weight)
        history.append({"epoch": epoch + 1, "train_loss": total / max(count, 1), "val_loss": val_loss})
        log(f"epoch {epoch + 1}/{train.epochs} train {total / max(count, 1):.4f} val {val_loss:.4f}")
        score = val_loss if idx_val.size else total / max(count, 1)
        if score < best:
            best = score
            policy.meta.update({"epoch": epoch + 1, "val_loss": val_loss if idx_val.size else None,
                                "train_loss": total / max(count, 1)})
            net.eval()
            policy.save(Path(out_dir) / "policy")
    policy.meta["train_seconds"] = round(time.monotonic() - start, 1)
    (Path(out_dir) / "history.json").write_text(json.dumps(history, indent=1))
    best_policy = SplinePolicy.load(Path(out_dir) / "policy")
    best_policy.meta["train_seconds"] = policy.meta["train_seconds"]
    best_policy.save(Path(out_dir) / "policy")
    return best_policy, {"history": history, "train_steps": int(idx_train.size), "val_steps": int(idx_val.size)}



def _optimizer_step(net, opt, loss) -> float:
    """One AdamW step with gradient clipping at 1; returns the batch loss."""
    import torch

    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
    opt.step()
    return float(loss.detach())

def _evaluate(net, tc, tp, ta, idx, use_pooled: bool, rotation_weight: float) -> float:
    """Validation: mean squared error of the decoded actions against the expert's (comparable across heads)."""
    import torch

    if idx.size == 0:
        return float("nan")
    net.eval()
    with torch.no_grad():
        total = 0.0
        for b in np.array_split(idx, max(1, idx.size // 2048)):
            total += _action_mse(net.actions(tc[b], tp[b] if use_pooled else None), ta[b]) * len(b)
    return total / idx.size


# ------------------------------------------------------------------------------------------ image baseline


def build_image_arrays(records: list[EpisodeRecord], config, *, progress: bool = True):
    """(frames (N, V, S, S) uint8, side (N, D) float32, actions (N, 2), seeds (N,)); frames cached per folder."""
    from tqdm import tqdm

    from model.policy.image_bc import ImageBCStateBuilder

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


def train_image_bc(frames: np.ndarray, side: np.ndarray, actions: np.ndarray, seeds: np.ndarray, config,
                   train: TrainConfig, *, out_dir: Path, meta: dict | None = None, progress: bool = True,
                   log=print):
    """Fits the CNN baseline; writes out_dir/policy.{safetensors,json} at the best validation loss."""
    import torch
    from tqdm import tqdm

    from model.policy.image_bc import ImageBCPolicy
    from model.policy.image_bc import build_network as build_cnn

    torch.manual_seed(train.seed)
    train_mask, val_mask = split_by_seed(seeds, train.val_fraction, train.seed)
    net = build_cnn(config)
    net.set_normalisation(side[train_mask])
    opt = torch.optim.AdamW(net.parameters(), lr=train.learning_rate, weight_decay=train.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs)
    idx_train, idx_val = np.flatnonzero(train_mask), np.flatnonzero(val_mask)
    rng = np.random.default_rng(train.seed)

    def batch(b):
        f = torch.as_tensor(frames[b]).float().div_(127.5).sub_(1.0)
        return f, torch.as_tensor(side[b]), torch.as_tensor(actions[b])

    history, best = [], float("inf")
    policy = ImageBCPolicy(config, net, dict(meta or {}))
    start = time.monotonic()
    for epoch in tqdm(range(train.epochs), desc="train-policy image-bc", unit="epoch", disable=not progress):
        net.train()
        total, count = 0.0, 0
        for b in np.array_split(rng.permutation(idx_train), max(1, len(idx_train) // train.batch_size)):
            f, s, a = batch(b)
            if rng.random() < 0.5:  # brightness/contrast jitter: the frames are noisy anyway
                f = f * float(rng.uniform(0.9, 1.1)) + float(rng.uniform(-0.1, 0.1))
            total += _optimizer_step(net, opt, net.loss(net(f, s), a, train.rotation_weight)) * len(b)
            count += len(b)
        sched.step()
        net.eval()
        val_loss = float("nan")
        if idx_val.size:
            with torch.no_grad():
                acc = 0.0
                for b in np.array_split(idx_val, max(1, idx_val.size // 512)):
                    f, s, a = batch(b)
                    acc += _action_mse(net.actions(f, s), a) * len(b)
                val_loss = acc / idx_val.size
        history.append({"epoch": epoch + 1, "train_loss": total / max(count, 1), "val_loss": val_loss})
        log(f"epoch {epoch + 1}/{train.epochs} train {total / max(count, 1):.4f} val {val_loss:.4f}")
        score = val_loss if idx_val.size else total / max(count, 1)
        if score < best:
            best = score
            policy.meta.update({"epoch": epoch + 1, "val_loss": val_loss if idx_val.size else None,
                                "train_loss": total / max(count, 1)})
            policy.save(Path(out_dir) / "policy")
    seconds = round(time.monotonic() - start, 1)
    (Path(out_dir) / "history.json").write_text(json.dumps(history, indent=1))
    best_policy = ImageBCPolicy.load(Path(out_dir) / "policy")
    best_policy.meta["train_seconds"] = seconds
    best_policy.save(Path(out_dir) / "policy")
    return best_policy, {"history": history, "train_steps": int(idx_train.size), "val_steps": int(idx_val.size)}
