"""Behaviour cloning: the training loops of the spline policy and of the image-only baseline.

Both fit on the samples of model/policy/samples.py, split into training and validation by anatomy seed, and
keep the checkpoint of the best validation loss (`out_dir/policy.*`, model/checkpoint.py).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.policy.config import PolicyConfig
from model.policy.image_bc import ImageBCPolicy
from model.policy.image_bc import build_network as build_cnn
from model.policy.network import build_network
from model.policy.samples import PolicyArrays, split_by_seed
from model.policy.spline_policy import SplinePolicy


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
        net.eval()
        best = _end_epoch(policy, history, log, epoch=epoch, epochs=train.epochs, train_loss=total / max(count, 1),
                          val_loss=val_loss, has_val=bool(idx_val.size), best=best, out_dir=out_dir)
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


def _end_epoch(policy, history: list, log, *, epoch: int, epochs: int, train_loss: float, val_loss: float,
               has_val: bool, best: float, out_dir: Path) -> float:
    """Log epoch `epoch` (from 0) and save the policy when its score (the validation loss, else the training
    loss) is the best so far; returns the best score."""
    history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val_loss})
    log(f"epoch {epoch + 1}/{epochs} train {train_loss:.4f} val {val_loss:.4f}")
    score = val_loss if has_val else train_loss
    if not score < best:  # a NaN score is never the best
        return best
    policy.meta.update({"epoch": epoch + 1, "val_loss": val_loss if has_val else None, "train_loss": train_loss})
    policy.save(Path(out_dir) / "policy")
    return score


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


def train_image_bc(frames: np.ndarray, side: np.ndarray, actions: np.ndarray, seeds: np.ndarray, config,
                   train: TrainConfig, *, out_dir: Path, meta: dict | None = None, progress: bool = True,
                   log=print):
    """Fits the CNN baseline; writes out_dir/policy.{safetensors,json} at the best validation loss."""
    import torch
    from tqdm import tqdm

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
        best = _end_epoch(policy, history, log, epoch=epoch, epochs=train.epochs, train_loss=total / max(count, 1),
                          val_loss=val_loss, has_val=bool(idx_val.size), best=best, out_dir=out_dir)
    seconds = round(time.monotonic() - start, 1)
    (Path(out_dir) / "history.json").write_text(json.dumps(history, indent=1))
    best_policy = ImageBCPolicy.load(Path(out_dir) / "policy")
    best_policy.meta["train_seconds"] = seconds
    best_policy.save(Path(out_dir) / "policy")
    return best_policy, {"history": history, "train_steps": int(idx_train.size), "val_steps": int(idx_val.size)}
