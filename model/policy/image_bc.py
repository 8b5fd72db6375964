"""The paper's image-only behaviour-cloning baseline: a small CNN on the raw fluoroscopy frames.

Both views are downscaled to `image_px` square, read by one shared convolutional trunk, pooled, and
concatenated with the same non-image inputs the spline policy gets (chosen target, target site in each view,
the robot's encoders and the last few executed moves), so the comparison isolates "raw pixels" against
"the SplineFormer spline state". Output: the same action head as the spline policy (model/policy/action_head.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
from model.checkpoint import IMAGE_BC_POLICY, load_checkpoint, save_checkpoint
from model.policy.action_head import decode, output_size
from model.policy.action_head import loss as head_loss
from model.policy.config import INSERTED_SCALE_MM, VIEWS


@dataclass(frozen=True)
class ImageBCConfig:
    """Input size and CNN width of the image-only baseline. Stored in every checkpoint."""

    views: tuple[str, ...] = VIEWS  # planes read every step, in this order
    targets: tuple[str, ...] = ("bca", "lcca", "lsa")  # one-hot order of the chosen target
    image_px: int = 96  # frames are resized to image_px x image_px (area interpolation)
    channels: tuple[int, ...] = (16, 32, 64, 64)  # conv widths; each stage halves the resolution
    history: int = 4  # previous executed moves appended to the side inputs
    hidden: int = 256  # width of the MLP after the CNN
    dropout: float = 0.1
    head: str = "bins"  # see model/policy/action_head.py
    translation_bins: int = 5
    rotation_bins: int = 9

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", tuple(self.views))
        object.__setattr__(self, "targets", tuple(self.targets))
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not self.views or not self.targets or not self.channels:
            raise ValueError("ImageBCConfig.views, targets and channels must not be empty")
        if self.image_px < 2 ** len(self.channels):
            raise ValueError(f"ImageBCConfig.image_px {self.image_px} is too small for {len(self.channels)} stages")
        if self.history < 0 or self.hidden < 1 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("ImageBCConfig: history >= 0, hidden >= 1, dropout in [0, 1)")

    @property
    def side_dim(self) -> int:
        return len(self.targets) + 2 * len(self.views) + 3 + 2 * self.history  # one-hot, target xy, encoders, moves

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(payload: dict) -> ImageBCConfig:
        unknown = set(payload) - {f.name for f in fields(ImageBCConfig)}
        if unknown:
            raise ValueError(f"image-bc config has unknown fields {sorted(unknown)}")
        return ImageBCConfig(**payload)


def preprocess_frame(image: np.ndarray, size_px: int) -> np.ndarray:
    """(H, W) uint8 -> (size, size) float32 in [-1, 1]."""
    import cv2

    image = np.asarray(image)
    if image.ndim == 3:
        image = image[..., 0]
    if image.ndim != 2:
        raise ValueError(f"expected a (H, W) grey frame, got shape {image.shape}")
    small = image if image.shape == (size_px, size_px) else cv2.resize(image, (size_px, size_px),
                                                                         interpolation=cv2.INTER_AREA)
    return (small.astype(np.float32) / 255.0 - 0.5) / 0.5


@dataclass
class ImageBCStateBuilder:
    """Per-episode side inputs (target, target pixels, encoders, move history) and frames of one step."""

    config: ImageBCConfig
    _moves: deque = field(init=False)
    _last_robot: tuple[float, float] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._moves = deque([np.zeros(2, np.float32)] * self.config.history, maxlen=max(self.config.history, 1))
        self._last_robot = None

    def build(
        self,
        images: dict[str, np.ndarray],
        target_px: dict[str, np.ndarray],
        target: str,
        inserted_mm: float,
        rotation_deg: float,
        image_size_px: dict[str, tuple[int, int]] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns (frames (V, S, S) float32, side (side_dim,) float32).

        `image_size_px` (view -> (W, H)) is the full frame size that `target_px` refers to; by default the
        size of `images` (pass it when the images are already downscaled)."""
        cfg = self.config
        if target not in cfg.targets:
            raise ValueError(f"unknown target {target!r}; this policy knows {list(cfg.targets)}")
        missing = [v for v in cfg.views if v not in images]
        if missing:
            raise ValueError(f"observation lacks views {missing}")
        frames = np.stack([preprocess_frame(images[v], cfg.image_px) for v in cfg.views])
        if cfg.history and self._last_robot is not None:
            move = [(inserted_mm - self._last_robot[0]) / MAX_ADVANCE_MM_PER_STEP,
                    (rotation_deg - self._last_robot[1]) / MAX_ROTATE_DEG_PER_STEP]
            self._moves.append(np.clip(np.asarray(move, np.float32), -3.0, 3.0))
        self._last_robot = (float(inserted_mm), float(rotation_deg))
        one_hot = np.zeros(len(cfg.targets), np.float32)
        one_hot[cfg.targets.index(target)] = 1.0
        targets_xy = []
        for v in cfg.views:
            w, h = image_size_px[v] if image_size_px else np.asarray(images[v]).shape[1::-1]
            t = np.asarray(target_px[v], np.float64).reshape(2)
            targets_xy.append((t - np.array([w / 2.0, h / 2.0])) / max(w, h) * 2.0)
        rot = math.radians(rotation_deg)
        parts = [one_hot, np.concatenate(targets_xy).astype(np.float32),
                 np.array([math.sin(rot), math.cos(rot), inserted_mm / INSERTED_SCALE_MM], np.float32)]
        if cfg.history:
            parts.extend(list(self._moves))
        side = np.concatenate(parts).astype(np.float32)
        assert side.shape == (cfg.side_dim,), (side.shape, cfg.side_dim)
        return frames.astype(np.float32), side


def build_network(config: ImageBCConfig):
    import torch
    from torch import nn

    class ImageBCNet(nn.Module):
        def __init__(self, cfg: ImageBCConfig) -> None:
            super().__init__()
            self.config = cfg
            stages: list = []
            c_in = 1
            for c in cfg.channels:
                stages += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
                c_in = c
            self.trunk = nn.Sequential(*stages)  # shared by every view
            self.register_buffer("side_mean", torch.zeros(cfg.side_dim))
            self.register_buffer("side_std", torch.ones(cfg.side_dim))
            width = c_in * 2 * len(cfg.views) + cfg.side_dim  # avg + max pooling per view
            self.mlp = nn.Sequential(
                nn.Linear(width, cfg.hidden), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.hidden, output_size(cfg.head, cfg.translation_bins, cfg.rotation_bins)),
            )

        def forward(self, frames, side):  # frames (B, V, S, S), side (B, side_dim) -> raw head output (B, O)
            b, v, s, _ = frames.shape
            feats = self.trunk(frames.reshape(b * v, 1, s, s))  # (B*V, C, s', s')
            pooled = torch.cat([feats.mean(dim=(2, 3)), feats.amax(dim=(2, 3))], dim=1).reshape(b, -1)
            x = torch.cat([pooled, (side - self.side_mean) / self.side_std], dim=1)
            return self.mlp(x)

        def actions(self, frames, side):  # -> (B, 2) in [-1, 1]
            cfg = self.config
            return decode(self.forward(frames, side), cfg.head, cfg.translation_bins, cfg.rotation_bins)

        def loss(self, raw, targets, rotation_weight: float = 1.0):
            cfg = self.config
            return head_loss(raw, targets, cfg.head, cfg.translation_bins, cfg.rotation_bins, rotation_weight)

        def set_normalisation(self, side: np.ndarray) -> None:
            self.side_mean.copy_(torch.as_tensor(side.mean(0), dtype=torch.float32))
            self.side_std.copy_(torch.as_tensor(side.std(0) + 1e-3, dtype=torch.float32))

    return ImageBCNet(config)


@dataclass
class ImageBCPolicy:
    config: ImageBCConfig
    network: object
    meta: dict

    def save(self, path: Path) -> Path:
        """Writes `path` (.safetensors) and its JSON (model/checkpoint.py); returns the weights path."""
        return save_checkpoint(path, self.network, self.meta)

    @staticmethod
    def load(path: Path) -> ImageBCPolicy:
        network, document = load_checkpoint(path, kind=IMAGE_BC_POLICY)
        return ImageBCPolicy(network.config, network, document["meta"])

    def act(self, frames: np.ndarray, side: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            f = torch.as_tensor(frames, dtype=torch.float32)[None]
            s = torch.as_tensor(side, dtype=torch.float32)[None]
            return self.network.actions(f, s)[0].numpy().astype(np.float64)
