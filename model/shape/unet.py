"""U-Net segmentation baseline (runs at half resolution, logits upsampled): frame -> wire mask -> skeleton -> longest path -> tip-first polyline.

Trained on the same frames as SplineFormer, with the ground-truth polyline drawn `mask_thickness_px` wide as
the target. A segmentation can break into pieces: `fragments` counts the connected components of the
thresholded mask (8-connected, at least `min_fragment_px` pixels). The polyline is the longest skeleton path
of the component holding the longest path; its tip is the end farther from the frame border (the wire
leaves the field of view at its far end).
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class UNetConfig:
    image_size_px: int = 256  # square input side
    base_channels: int = 8  # channels at full resolution, doubled per level
    levels: int = 4  # resolution levels (image_size_px must divide by 2**(levels-1))
    mask_thickness_px: int = 3  # width of the drawn target line
    threshold: float = 0.5  # probability above which a pixel is wire
    min_fragment_px: int = 4  # smaller components are noise, not fragments
    input_stride: int = 2  # the network runs at image_size_px / input_stride; logits are upsampled back

    def __post_init__(self) -> None:
        if self.levels < 2 or self.base_channels < 1:
            raise ValueError("need levels >= 2 and base_channels >= 1")
        if self.input_stride < 1 or self.image_size_px % (self.input_stride * 2 ** (self.levels - 1)):
            raise ValueError(f"image_size_px {self.image_size_px} must divide by input_stride * 2**(levels-1)")
        if not 0 < self.threshold < 1:
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> UNetConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown UNetConfig field(s): {', '.join(unknown)}")
        return cls(**data)


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or UNetConfig()
        widths = [config.base_channels * 2**i for i in range(config.levels)]
        self.down = nn.ModuleList([_block(1 if i == 0 else widths[i - 1], w) for i, w in enumerate(widths)])
        self.up = nn.ModuleList([_block(widths[i] + widths[i + 1], widths[i]) for i in range(config.levels - 1)])
        self.head = nn.Conv2d(widths[0], 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, S) in [-1, 1] -> wire logits (B, S, S)."""
        skips = []
        stride = self.config.input_stride
        x = F.avg_pool2d(image, stride) if stride > 1 else image
        for index, block in enumerate(self.down):
            if index:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for index in reversed(range(len(self.up))):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = self.up[index](torch.cat([skips[index], x], dim=1))
        logits = self.head(x)
        if stride > 1:
            logits = F.interpolate(logits, scale_factor=stride, mode="bilinear", align_corners=False)
        return logits[:, 0]


def target_masks(polylines_px: list[np.ndarray], size_px: int, thickness_px: int) -> torch.Tensor:
    """(B, S, S) float32 {0, 1} masks with each polyline drawn `thickness_px` wide."""
    from model.shape.bspline import rasterize_curve  # bspline pulls in cv2 and scipy

    masks = [rasterize_curve(p, (size_px, size_px), thickness_px) for p in polylines_px]
    return torch.from_numpy(np.stack(masks)).float().div_(255.0)


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE + soft Dice (the wire covers ~1% of the frame, Dice keeps it from collapsing to background)."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    prob = torch.sigmoid(logits)
    inter = (prob * target).sum(dim=(1, 2))
    dice = 1 - (2 * inter + 1) / (prob.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1)
    return bce + dice.mean()


# ---------------------------------------------------------------- mask -> polyline

_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _bfs_farthest(start: tuple[int, int], pixels: set) -> tuple[tuple[int, int], dict]:
    parent = {start: None}
    queue = deque([start])
    last = start
    while queue:
        last = queue.popleft()
        r, c = last
        for dr, dc in _NEIGHBOURS:
            nxt = (r + dr, c + dc)
            if nxt in pixels and nxt not in parent:
                parent[nxt] = last
                queue.append(nxt)
    return last, parent


def longest_path(skeleton: np.ndarray) -> np.ndarray:
    """(K, 2) (x, y) pixel centres of the longest path (in hops) through a skeleton (H, W) bool; (0, 2) if empty."""
    from scipy import ndimage

    labels, count = ndimage.label(skeleton, structure=np.ones((3, 3)))
    best = np.zeros((0, 2))
    for label in range(1, count + 1):
        rows, cols = np.nonzero(labels == label)
        pixels = set(zip(rows.tolist(), cols.tolist(), strict=True))
        if len(pixels) <= len(best):
            continue
        end_a, _ = _bfs_farthest(next(iter(pixels)), pixels)  # double sweep: exact on trees
        end_b, parent = _bfs_farthest(end_a, pixels)
        path = []
        node = end_b
        while node is not None:
            path.append(node)
            node = parent[node]
        if len(path) > len(best):
            best = np.array([(c, r) for r, c in path], dtype=np.float64)
    return best


@dataclass(frozen=True)
class MaskPolyline:
    polyline_px: np.ndarray  # (K, 2) tip first, pixel (x, y); (0, 2) when nothing was segmented
    fragments: int  # connected components of the thresholded mask


def mask_to_polyline(prob: np.ndarray, threshold: float = 0.5, min_fragment_px: int = 4) -> MaskPolyline:
    """Probability map (H, W) -> skeleton longest path, tip = the end farther from the frame border."""
    from scipy import ndimage
    from skimage.morphology import skeletonize

    mask = np.asarray(prob) > threshold
    labels, count = ndimage.label(mask, structure=np.ones((3, 3)))
    if count:
        sizes = ndimage.sum(mask, labels, index=np.arange(1, count + 1))
        keep = np.isin(labels, 1 + np.nonzero(sizes >= min_fragment_px)[0])
        fragments = int((sizes >= min_fragment_px).sum())
    else:
        keep, fragments = mask, 0
    path = longest_path(skeletonize(keep))
    if len(path) >= 2:
        height, width = mask.shape

        def border(p: np.ndarray) -> float:
            return float(min(p[0], p[1], width - 1 - p[0], height - 1 - p[1]))

        if border(path[0]) < border(path[-1]):
            path = path[::-1].copy()
    # Skeleton pixels are (col, row) indices; annotations use the CVAT convention (pixel centre at index + 0.5).
    return MaskPolyline(polyline_px=path + 0.5 if len(path) else path, fragments=fragments)
