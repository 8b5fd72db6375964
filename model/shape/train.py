"""Training loop for SplineFormer (and the U-Net baseline): in-memory frames, AdamW, warmup + cosine,
validation metrics each epoch, best/last checkpoints, resume, periodic saves, CUDA autocast, DDP.

RUN_DIR holds `last.safetensors` + `last.json` (weights + config), `best.safetensors` + `best.json`,
`last_state.pt` (optimizer, schedule position, RNG: what resume needs) and `log.jsonl` (one line per
validation). A save happens at the end of every epoch and every `save_every_min` minutes inside one, so an
interrupted run loses at most that much; `--resume` continues from the exact batch.

DDP: launched by `torchrun` (WORLD_SIZE > 1), each rank takes every WORLD_SIZE-th frame of the epoch's
permutation; only rank 0 validates, logs and saves.

A model with a wire head (the "real" preset) also trains on the frames without a guidewire (CVAT images
without a polyline: presence and wire-map terms only, model/shape/loss.py) and is validated on the frames
with one, plus the presence accuracy and the wire maps' Dice over all validation frames. Augmentation
(`augment`): "photometric" (gain, offset, noise: today's `True`), "real" (also gamma, blur and the 8
rotations by multiples of 90 degrees and flips, applied to the frame, its tokens and its polyline alike),
"none"; "auto" is "real" for a model with a wire head and "photometric" otherwise.

`parts="wire"` trains the tip CNN alone (tip heatmap and wire map of a wire-head model; the transformer is
neither run nor changed; the "real" augmentation also zooms into 40 % of the frames, augment.zoom_crops), about
half the time a step: what the real preset needs, whose curve comes from the wire map
(model/shape/wire_trace.py). It is validated on the wire maps' Dice and the CNN's tip.

`--init CKPT --set tip_channels=N` with N wider than the checkpoint's tip CNN starts from that checkpoint widened
(model/shape/widen.py: the same outputs to start with); other `--set` fields are ignored with `--init`, whose
network is the checkpoint's own.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from model.checkpoint import load_checkpoint, save_checkpoint
from model.shape.augment import (
    AUGMENT_MODES,
    augment_images,
    augment_mode,
    augment_real,
    noisy_tokens,
    zoom_crops,
)
from model.shape.evaluate import evaluate_model
from model.shape.frame_cache import FrameCache, load_frame_cache, split_videos
from model.shape.loss import LossWeights, spline_loss, tip_and_wire_loss, wire_target_maps
from model.shape.network import CONFIGS, SplineFormer
from model.shape.unet import UNet, UNetConfig, segmentation_loss, target_masks
from model.shape.widen import widen_tip


@dataclass(frozen=True)
class TrainConfig:
    data_dirs: tuple[str, ...]  # dataset folders (annotations.xml + images)
    out_dir: str  # run folder
    model: str = "splineformer"  # "splineformer" or "unet"
    preset: str = "small"  # SplineFormer size: "small", "paper" or "real" (model/shape/network.py CONFIGS)
    epochs: int = 8  # passes over the training frames
    batch_size: int = 32  # frames per step (per rank under DDP)
    lr: float = 5e-4  # AdamW peak learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    warmup_steps: int = 300  # linear warmup, then cosine to 5% of lr
    grad_clip: float = 1.0  # gradient norm clip
    seed: int = 0  # permutation, init and split seed
    val_fraction: float = 0.05  # share of videos held out for validation
    val_frames: int = 256  # at most this many validation frames per epoch
    save_every_min: float = 3.0  # checkpoint interval inside an epoch
    num_threads: int = 2  # torch CPU threads
    augment: bool | str = "auto"  # AUGMENT_MODES or True (= "photometric") / False (= "none"); see the module doc
    token_noise_px: float = 0.0  # random-walk noise on the teacher-forced input tokens (px at the model's size)
    control_spacing_px: float | None = None  # spline targets: one control point per this much arc length
    overrides: dict = field(default_factory=dict)  # SplineFormerConfig / UNetConfig fields to change
    tip: str = "first"  # which polyline end is the tip in the CVAT files: "first", "last" or "auto"
    parts: str = "all"  # "all": the whole network; "wire": the tip CNN alone (wire-head models; see the module doc)
    loss: dict = field(default_factory=dict)  # LossWeights fields to change, e.g. {"lambda_wire": 5}

    def __post_init__(self) -> None:
        if not self.data_dirs:
            raise ValueError("need at least one --data folder")
        if self.model not in ("splineformer", "unet"):
            raise ValueError(f"model must be 'splineformer' or 'unet', got {self.model!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("epochs and batch_size must be >= 1 and lr > 0")
        if self.token_noise_px < 0:
            raise ValueError(f"token_noise_px must be >= 0, got {self.token_noise_px}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.tip not in ("first", "last", "auto"):
            raise ValueError(f"tip must be 'first', 'last' or 'auto', got {self.tip!r}")
        if self.parts not in ("all", "wire"):
            raise ValueError(f"parts must be 'all' or 'wire', got {self.parts!r}")
        if self.parts == "wire" and self.model != "splineformer":
            raise ValueError("parts 'wire' trains a SplineFormer's tip CNN; the U-Net has no such part")
        LossWeights(**self.loss)  # unknown or bad fields fail here, not at the first step
        if self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0, got {self.grad_clip}")
        if not isinstance(self.augment, bool) and self.augment not in AUGMENT_MODES:
            raise ValueError(f"augment must be one of {AUGMENT_MODES} (or true/false), got {self.augment!r}")


def build_model(config: TrainConfig) -> nn.Module:
    if config.model == "unet":
        return UNet(UNetConfig(**config.overrides))
    if config.preset not in CONFIGS:
        raise ValueError(f"unknown config {config.preset!r}; choose from {sorted(CONFIGS)}")
    base = CONFIGS[config.preset]()
    return SplineFormer(type(base).from_dict({**base.to_dict(), **config.overrides}))


# ---------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Dist:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world <= 1:
        return Dist(0, 1, torch.device("cuda" if cuda else "cpu"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if cuda else "gloo")
    return Dist(dist.get_rank(), world, torch.device(f"cuda:{local}" if cuda else "cpu"))


# ---------------------------------------------------------------- batches


def batch_loss(
    model: nn.Module, cache: FrameCache, index: np.ndarray, device, generator, augment: bool | str, kind: str,
    token_noise_px: float = 0.0, weights: LossWeights | None = None, parts: str = "all",
):
    """Loss and its parts for the frames `index`; `augment`: "none", "photometric", "real" (or True / False).
    With parts="wire", `model` is the tip CNN as a TipStage (or its DDP wrapper)."""
    weights = weights or LossWeights()
    mode = augment_mode(augment, model_config(model))
    tindex = torch.from_numpy(index)
    images = cache.normalised_images(tindex)
    tokens, eos, mask = (t[tindex] for t in (cache.tokens, cache.eos, cache.mask))
    polylines = [cache.points[i] / cache.frame_size_px[i].astype(np.float64) for i in index]  # normalised
    if mode == "real":
        images, tokens, polylines = augment_real(images, tokens, mask, polylines, generator)
    elif mode == "photometric":
        images = augment_images(images, generator)
    images = images.to(device, non_blocking=True)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()
    size = cache.image_size_px
    if kind == "unet":
        points = [p * size for p in polylines] if mode == "real" else [cache.model_points(i) for i in index]
        target = target_masks(points, size, model_config(model).mask_thickness_px)
        with amp:
            logits = model(images)
        loss = segmentation_loss(logits.float(), target.to(device))
        return loss, {"loss": float(loss.detach())}
    tokens, eos, mask = (t.to(device, non_blocking=True) for t in (tokens, eos, mask))
    if parts == "wire":
        if mode == "real":  # the spline terms would need whole curves inside the crop; the tip CNN does not
            tips = tokens[:, 0, 1:].cpu()
            images, tips, polylines = zoom_crops(images.cpu(), tips, cache.has_wire[tindex], polylines, generator)
            images = images.to(device, non_blocking=True)
            tokens = tokens.clone()
            tokens[:, 0, 1:] = tips.to(device)
        with amp:
            first, heatmap, wire = model(images)
        target = wire_target_maps(polylines, wire.shape[-1], weights.wire_width_cells).to(device, non_blocking=True)
        return tip_and_wire_loss(first, heatmap, wire, tokens, cache.has_wire[tindex].to(device), target, weights)
    inputs = tokens
    if token_noise_px > 0:
        inputs = noisy_tokens(tokens, mask, token_noise_px, size, generator)
    with amp:
        outputs = model(images, inputs)
    if "wire_logits" not in outputs:
        return spline_loss(outputs, tokens, eos, mask, weights)
    cells = outputs["wire_logits"].shape[-1]
    target = wire_target_maps(polylines, cells, weights.wire_width_cells).to(device, non_blocking=True)
    return spline_loss(outputs, tokens, eos, mask, weights, has_wire=cache.has_wire[tindex].to(device),
                       wire_target=target)


class TipStage(nn.Module):
    """The tip CNN of a SplineFormer as the module trained with parts="wire": images -> TipPredictor.predict."""

    def __init__(self, tip: nn.Module, config) -> None:
        super().__init__()
        self.tip = tip
        self.config = config  # the whole network's: augment_mode and model_config read it

    def forward(self, images: torch.Tensor):
        return self.tip.predict(images)



def model_config(model: nn.Module):
    return getattr(model, "module", model).config


def learning_rate(step: int, total: int, config: TrainConfig) -> float:
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, total - config.warmup_steps))
    return config.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))


# ---------------------------------------------------------------- validation


def validate(model: nn.Module, cache: FrameCache, device) -> dict:
    """Shape metrics on the validation frames with a wire; with a wire head also `presence_accuracy`,
    `wire_dice` and `no_wire_frames` over all of them."""
    net = getattr(model, "module", model)
    wire = np.flatnonzero(cache.has_wire.numpy())
    if not len(wire):
        raise ValueError("no validation frame holds a wire: raise --val-fraction or add annotated frames")
    summary = evaluate_model(net, cache if len(wire) == len(cache) else cache.subset(wire), device=device)
    if getattr(net.config, "wire_head", False):
        summary.update(wire_head_metrics(net, cache, device))
    net.train()
    return summary


@torch.no_grad()
def wire_head_metrics(net: nn.Module, cache: FrameCache, device, batch_size: int = 64) -> dict:
    """Presence accuracy (logit > 0 against has_wire) and the mean Dice of the wire maps (sigmoid > 0.5
    against the rasterised polyline > 0.5; a frame where both are empty counts 1) over every frame."""
    net.eval()
    correct, dice = 0, []
    for start in range(0, len(cache), batch_size):
        stop = min(start + batch_size, len(cache))
        images = cache.normalised_images(slice(start, stop)).to(device)
        memory, _ = net.encode(images)
        presence = net.presence_logits(memory).cpu() > 0
        correct += int((presence == cache.has_wire[start:stop]).sum())
        _, _, logits = net.tip.predict(images)
        dice += wire_dice(logits, cache, start, stop)
    return {"presence_accuracy": correct / max(1, len(cache)), "wire_dice": float(np.mean(dice)) if dice else 0.0,
            "no_wire_frames": int((~cache.has_wire).sum())}


def wire_dice(logits: torch.Tensor, cache: FrameCache, start: int, stop: int) -> list[float]:
    """Dice of each wire map (logits (B, h, w) > 0) against the rasterised polyline of frames start..stop of the
    cache (> 0.5); a frame where both are empty counts 1."""
    predicted = logits.cpu() > 0
    polylines = [cache.points[i] / cache.frame_size_px[i].astype(np.float64) for i in range(start, stop)]
    truth = wire_target_maps(polylines, logits.shape[-1], LossWeights().wire_width_cells) > 0.5
    overlap = (predicted & truth).sum(dim=(1, 2)).float()
    total = (predicted.sum(dim=(1, 2)) + truth.sum(dim=(1, 2))).float()
    return torch.where(total > 0, 2 * overlap / total.clamp(min=1), torch.ones_like(total)).tolist()


@torch.no_grad()
def validate_wire_stage(net: nn.Module, cache: FrameCache, device, batch_size: int = 32) -> dict:
    """The tip CNN alone: wire-map Dice over every frame (as wire_head_metrics) and the soft-argmax tip's
    error (px at the model's size) on the frames with a wire."""
    net.eval()
    size = cache.image_size_px
    errors, dice = [], []
    for start in range(0, len(cache), batch_size):
        stop = min(start + batch_size, len(cache))
        images = cache.normalised_images(slice(start, stop)).to(device)
        first, _, logits = net.tip.predict(images)
        wire = cache.has_wire[start:stop].numpy()
        tips = cache.tokens[start:stop, 0, 1:].numpy()
        errors += list(np.linalg.norm((first[:, 1:].cpu().numpy() - tips)[wire], axis=1) * size)
        dice += wire_dice(logits, cache, start, stop)
    net.train()
    return {"frames": int(cache.has_wire.sum()), "wire_dice": float(np.mean(dice)) if dice else 0.0,
            "cnn_tip_error_px": {"median": float(np.median(errors)) if errors else float("nan"),
                                 "mean": float(np.mean(errors)) if errors else float("nan")}}


def score(summary: dict) -> float:
    """Lower is better: median tip error + median curve distance (px); for the tip CNN alone, 1 - wire Dice."""
    if "cnn_tip_error_px" in summary:
        return 1.0 - summary["wire_dice"]
    return summary["tip_error_px"]["median"] + summary["curve_distance_px"]["median"]


# ---------------------------------------------------------------- the loop


def train(config: TrainConfig, resume: bool = False, progress: bool = True, init: str | None = None,
          stop_after_epochs: int | None = None) -> dict:
    """Run (or continue) training; returns the last validation summary. `stop_after_epochs`: end after that
    many epochs of the schedule (a later --resume goes on with the same schedule)."""
    from tqdm import tqdm

    env = setup_distributed()
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "last_state.pt"
    if resume and not state_path.is_file():
        raise FileNotFoundError(f"cannot resume: {state_path} not found")

    if resume or init:  # the network is rebuilt from the checkpoint's own JSON config
        model, _ = load_checkpoint(out / "last.safetensors" if resume else init)
        if config.model != ("unet" if type(model).__name__ == "UNet" else "splineformer"):
            raise ValueError(f"checkpoint {init or out / 'last.safetensors'} does not hold a {config.model} model")
        wider = config.overrides.get("tip_channels")
        if init and not resume and config.model == "splineformer" and wider is not None \
                and int(wider) != model.config.tip_channels:
            model = widen_tip(model, int(wider))  # the same outputs to start with (model/shape/widen.py)
    else:
        model = build_model(config)
    mcfg = model.config
    wire_head = bool(getattr(mcfg, "wire_head", False))
    cache = load_frame_cache(
        list(config.data_dirs), mcfg.image_size_px, getattr(mcfg, "max_tokens", 23),
        control_spacing_px=config.control_spacing_px, include_empty=wire_head, tip=config.tip,
    )
    augment = augment_mode(config.augment, mcfg)
    train_idx, val_idx = split_videos(cache, config.val_fraction, config.seed)
    rng = np.random.default_rng(config.seed)
    if len(val_idx) > config.val_frames:
        val_idx = np.sort(rng.choice(val_idx, config.val_frames, replace=False))
    val_cache = cache.subset(val_idx)
    if env.main:
        empty = f", {int((~cache.has_wire).sum())} of them without a wire" if wire_head else ""
        print(f"frames: {len(train_idx)} train, {len(val_idx)} validation{empty}, {cache.skipped} skipped (fit failed); "
              f"augmentation {augment}", flush=True)

    model.to(env.device).train()
    if config.parts == "wire" and not wire_head:
        raise ValueError("parts 'wire' needs a model with a wire head (the real preset)")
    trained = TipStage(model.tip, mcfg) if config.parts == "wire" else model
    if env.world > 1:
        if env.device.type == "cuda":
            trained = nn.SyncBatchNorm.convert_sync_batchnorm(trained)
        trained = nn.parallel.DistributedDataParallel(
            trained, device_ids=[env.device.index] if env.device.type == "cuda" else None
        )
        if config.parts == "all":
            model = trained
    weights = LossWeights(**config.loss)
    optimizer = torch.optim.AdamW(trained.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    per_rank = len(train_idx) // env.world
    steps_per_epoch = max(1, per_rank // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    state = {"epoch": 0, "batch": 0, "step": 0, "best": float("inf"), "elapsed_s": 0.0, "summary": None}
    if resume:
        saved = torch.load(state_path, weights_only=False, map_location="cpu")
        optimizer.load_state_dict(saved["optimizer"])
        state.update({k: saved[k] for k in state})
        if env.main:
            print(f"resumed at epoch {state['epoch'] + 1}, batch {state['batch']}, step {state['step']}", flush=True)
    generator = torch.Generator().manual_seed(config.seed + 7919 * state["step"])
    if resume:  # a resumed run still started from whatever its first launch was given
        init = json.loads((out / "last.json").read_text()).get("meta", {}).get("init")
    meta = {"train_config": {**asdict(config), "data_dirs": list(config.data_dirs)}, "frames_train": int(len(train_idx)),
            "init": init}

    def save(tag: str, summary: dict | None) -> None:
        info = {**meta, "epoch": state["epoch"], "step": state["step"], "training_time_s": round(state["elapsed_s"], 1),
                "validation": summary}
        save_checkpoint(out / f"{tag}.safetensors", model, info)
        if tag == "last":
            tmp = state_path.with_name(state_path.name + ".tmp")
            torch.save({**state, "optimizer": optimizer.state_dict()}, tmp)
            tmp.replace(state_path)

    last_save = time.monotonic()
    started = time.monotonic() - state["elapsed_s"]
    while state["epoch"] < min(config.epochs, stop_after_epochs or config.epochs):
        epoch = state["epoch"]
        perm = np.random.default_rng(config.seed * 1000 + epoch).permutation(train_idx)[env.rank :: env.world]
        bar = tqdm(range(state["batch"], steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}",
                   disable=not (progress and env.main), mininterval=1.0 if os.isatty(2) else 30.0)
        for batch in bar:
            index = perm[batch * config.batch_size : (batch + 1) * config.batch_size]
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(state["step"], total_steps, config)
            loss, parts = batch_loss(
                trained, cache, index, env.device, generator, augment, config.model, config.token_noise_px,
                weights, config.parts,
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(trained.parameters(), config.grad_clip)
            optimizer.step()
            state["step"] += 1
            state["batch"] = batch + 1
            state["elapsed_s"] = time.monotonic() - started
            bar.set_postfix({k: f"{v:.4g}" for k, v in parts.items() if k in ("loss", "tip_l1", "curve_mse")})
            if env.main and time.monotonic() - last_save > 60 * config.save_every_min:
                save("last", state["summary"])
                last_save = time.monotonic()
        bar.close()
        state["epoch"] = epoch + 1
        state["batch"] = 0
        if env.main:
            if config.parts == "wire":
                summary = validate_wire_stage(getattr(model, "module", model), val_cache, env.device)
            else:
                summary = validate(model, val_cache, env.device)
            state["summary"] = summary
            line = {"epoch": epoch + 1, "step": state["step"], "elapsed_s": round(state["elapsed_s"], 1),
                    "loss": parts["loss"], "validation": summary}
            with open(out / "log.jsonl", "a") as log:
                log.write(json.dumps(line) + "\n")
            if config.parts == "wire":
                print(f"epoch {epoch + 1}: wire Dice {summary['wire_dice']:.3f}, CNN tip median "
                      f"{summary['cnn_tip_error_px']['median']:.2f} px", flush=True)
            else:
                print(
                    f"epoch {epoch + 1}: tip median {summary['tip_error_px']['median']:.2f} px, "
                    f"curve median {summary['curve_distance_px']['median']:.2f} px, "
                    f"hausdorff median {summary['hausdorff_px']['median']:.2f} px"
                    + (f", presence accuracy {summary['presence_accuracy']:.3f}, wire Dice {summary['wire_dice']:.3f}"
                       if "presence_accuracy" in summary else ""),
                    flush=True,
                )
            if score(summary) < state["best"]:
                state["best"] = score(summary)
                save("best", summary)
            save("last", summary)
            last_save = time.monotonic()
        if env.world > 1:
            dist.barrier()
    if env.world > 1:
        dist.destroy_process_group()
    return state["summary"] or {}
