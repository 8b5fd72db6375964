"""Shape metrics of a SplineFormer (or the U-Net baseline) on a dataset held in a FrameCache.

Predictions are made at the model's input size and scaled back to each frame's own pixels before they are
compared with the annotated polyline (model/shape/metrics.py), so pixel numbers are in the dataset's frames.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from model.shape.bspline import tokens_to_curve
from model.shape.frame_cache import FrameCache
from model.shape.metrics import SIM_FIELD_OF_VIEW_MM, compare_curves, pixel_spacing_mm, summarize
from model.shape.predictor import ShapePredictor
from model.shape.refine import RefineConfig, refine_tokens
from model.shape.unet import UNet, mask_to_polyline

CURVE_SAMPLES = 200


def tokens_to_polyline(tokens: np.ndarray, size_px: tuple[int, int], num: int = CURVE_SAMPLES) -> np.ndarray:
    """Token rows (n, 3) in [0, 1] -> dense tip-first polyline (num, 2) in pixels of a (W, H) frame."""
    return tokens_to_curve(np.asarray(tokens, np.float64), size_px).sample(num)


@torch.no_grad()
def predict_polylines(
    model: nn.Module,
    cache: FrameCache,
    *,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    refine: RefineConfig | None = None,
) -> tuple[list[np.ndarray], list[int]]:
    """Polylines (tip first, model pixels) and fragment counts for every frame of the cache.

    `refine` snaps SplineFormer splines onto the wire as the predictor does (model/shape/refine.py); None keeps
    the network's own output (the training loop's validation).
    """
    model.eval()
    size = cache.image_size_px
    traced = None  # a wire-map model's curve is traced as the predictor does
    if not isinstance(model, UNet) and getattr(model.config, "curve_source", "decoder") == "wire_map":
        traced = ShapePredictor(model, device=str(device), refine=refine, image_check=False)
    polylines: list[np.ndarray] = []
    fragments: list[int] = []
    for start in range(0, len(cache), batch_size):
        images = cache.normalised_images(slice(start, start + batch_size)).to(device)
        if isinstance(model, UNet):
            prob = torch.sigmoid(model(images)).float().cpu().numpy()
            for p in prob:
                result = mask_to_polyline(p, model.config.threshold, model.config.min_fragment_px)
                line = result.polyline_px if len(result.polyline_px) else np.array([[size / 2, size / 2]])
                polylines.append(line)
                fragments.append(result.fragments)
        elif traced is not None:
            frames = [frame.numpy() for frame in cache.images[start : start + batch_size]]
            for prediction in traced.predict_batch(frames, attention=False):
                polylines.append(prediction.curve_px)
                fragments.append(1)
        else:
            generation = model.generate(images)
            tokens = generation.tokens.float().cpu().numpy()
            lengths = generation.lengths.cpu().numpy()
            for offset, (row, n) in enumerate(zip(tokens, lengths, strict=True)):
                own = row[:n]
                if refine is not None:
                    own = refine_tokens(cache.images[start + offset].numpy(), own, refine)
                polylines.append(tokens_to_polyline(own, (size, size)))
                fragments.append(1)  # one spline is one continuous curve by construction
    return polylines, fragments


def evaluate_model(
    model: nn.Module,
    cache: FrameCache,
    *,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    field_of_view_mm: float = SIM_FIELD_OF_VIEW_MM,
    refine: RefineConfig | None = None,
) -> dict:
    """The summary dict of model/metrics.summarize over every frame of the cache."""
    polylines, fragments = predict_polylines(model, cache, batch_size=batch_size, device=device, refine=refine)
    size = cache.image_size_px
    comparisons = []
    for i, line in enumerate(polylines):
        scale = cache.frame_size_px[i].astype(np.float64) / size  # model px -> frame px
        comparisons.append(compare_curves(line * scale, cache.points[i]))
    sides = cache.frame_size_px.max(axis=1)
    if len(set(sides.tolist())) != 1:
        raise ValueError(f"frames of different sizes ({sorted(set(sides.tolist()))}): evaluate one size at a time")
    return summarize(comparisons, fragments, pixel_spacing_mm(int(sides[0]), field_of_view_mm))
