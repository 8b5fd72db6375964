"""Training-time augmentation for SplineFormer and the U-Net (model/shape/train.py applies it per batch).

Modes (`augment_mode`): "photometric" (gain, offset, noise), "real" (also gamma, blur and the 8 rotations by
multiples of 90 degrees and flips, applied to the frame, its tokens and its polyline alike), "none"; "auto" is
"real" for a model with a wire head and "photometric" otherwise. Also the drifted teacher-forcing inputs
(`noisy_tokens`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

AUGMENT_MODES = ("auto", "none", "photometric", "real")


def augment_mode(augment: bool | str, model_config) -> str:
    """"none", "photometric" or "real" for TrainConfig.augment and the network's config ("auto": "real" with a
    wire head, else "photometric")."""
    if augment is True:
        return "photometric"
    if augment is False:
        return "none"
    if augment == "auto":
        return "real" if getattr(model_config, "wire_head", False) else "photometric"
    return augment


def augment_images(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random contrast gain, offset and noise on (B, 1, S, S) images in [-1, 1]."""
    batch = images.shape[0]
    gain = torch.empty(batch, 1, 1, 1).uniform_(0.75, 1.25, generator=generator)
    offset = torch.empty(batch, 1, 1, 1).uniform_(-0.15, 0.15, generator=generator)
    noise = torch.randn(images.shape, generator=generator) * torch.empty(batch, 1, 1, 1).uniform_(0, 0.05, generator=generator)
    return (images * gain + offset + noise).clamp_(-1.5, 1.5)


def dihedral_codes(batch: int, generator: torch.Generator) -> torch.Tensor:
    """(B,) int64 in 0..7: one of the 4 rotations by multiples of 90 degrees, each with or without a flip."""
    return torch.randint(0, 8, (batch,), generator=generator)


def dihedral_image(images: torch.Tensor, code: int) -> torch.Tensor:
    """(..., S, S) images under transform `code`: bit 2 transposes (x <-> y), then bit 0 flips x, bit 1 flips y.

    Pixel (col i, row j) covers [i, i+1) x [j, j+1) in an S x S frame, so in normalised coordinates the
    transforms are exact: x -> y (transpose), x -> 1 - x (flip), the same maps `dihedral_points` applies."""
    if code & 4:
        images = images.transpose(-1, -2)
    if code & 1:
        images = images.flip(-1)
    if code & 2:
        images = images.flip(-2)
    return images


def dihedral_points(xy, code: int):
    """(..., 2) normalised (x, y) points (torch or numpy) under transform `code` (see dihedral_image)."""
    if code & 4:
        xy = xy[..., [1, 0]]
    else:
        xy = xy * 1  # a copy
    if code & 1:
        xy[..., 0] = 1 - xy[..., 0]
    if code & 2:
        xy[..., 1] = 1 - xy[..., 1]
    return xy


def augment_geometry(
    images: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor, polylines: list[np.ndarray], codes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """Per-sample rotation by a multiple of 90 degrees and/or flip (codes (B,), see dihedral_image) of images
    (B, 1, S, S), tokens (B, L, 3) (knots unchanged, the tip stays the first token; padding stays zero) and
    normalised polylines (K_i, 2). Only transforms that map the pixel grid onto itself: targets stay exact."""
    images, tokens = images.clone(), tokens.clone()
    polylines = list(polylines)
    for code in sorted(set(codes.tolist())):
        rows = torch.nonzero(codes == code)[:, 0]
        images[rows] = dihedral_image(images[rows], code)
        tokens[rows, :, 1:] = dihedral_points(tokens[rows, :, 1:], code) * mask[rows][..., None].to(tokens.dtype)
        for row in rows.tolist():
            polylines[row] = dihedral_points(np.asarray(polylines[row], np.float64), code)
    return images, tokens, polylines


def gaussian_blur(images: torch.Tensor, sigma_px: torch.Tensor) -> torch.Tensor:
    """(B, 1, S, S) images blurred by a Gaussian of sigma_px (B,) each (0: unchanged)."""
    batch = images.shape[0]
    radius = max(1, int(math.ceil(3 * float(sigma_px.max()))))
    offsets = torch.arange(-radius, radius + 1, dtype=images.dtype)
    kernel = torch.exp(-0.5 * (offsets[None] / sigma_px[:, None].clamp(min=1e-3).to(images.dtype)) ** 2)
    kernel = kernel / kernel.sum(dim=1, keepdim=True)  # (B, k); sigma 0 -> a delta
    x = images.reshape(1, batch, *images.shape[-2:])
    x = torch.nn.functional.pad(x, (radius, radius, radius, radius), mode="replicate")
    x = torch.nn.functional.conv2d(x, kernel[:, None, None, :], groups=batch)
    x = torch.nn.functional.conv2d(x, kernel[:, None, :, None], groups=batch)
    return x.reshape(images.shape)


def augment_real(
    images: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor, polylines: list[np.ndarray], generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """The "real" augmentation: a random rotation by a multiple of 90 degrees and/or flip (frame, tokens and
    polyline alike), then gamma (exp(U(-0.4, 0.4))), a Gaussian blur on half the frames (sigma U(0.3, 1.0) px)
    and augment_images' gain, offset and noise. Images (B, 1, S, S) in [-1, 1]."""
    batch = images.shape[0]
    images, tokens, polylines = augment_geometry(images, tokens, mask, polylines, dihedral_codes(batch, generator))
    gamma = torch.exp(torch.empty(batch, 1, 1, 1).uniform_(-0.4, 0.4, generator=generator))
    images = ((images.clamp(-1, 1) + 1) / 2).pow(gamma) * 2 - 1
    blurred = torch.rand(batch, generator=generator) < 0.5
    sigma = torch.empty(batch).uniform_(0.3, 1.0, generator=generator) * blurred
    if bool(blurred.any()):
        images = gaussian_blur(images, sigma)
    return augment_images(images, generator), tokens, polylines


def noisy_tokens(tokens: torch.Tensor, mask: torch.Tensor, noise_px: float, size_px: int, generator) -> torch.Tensor:
    """Teacher-forcing inputs (B, L, 3) with a random walk of about `noise_px` added to the points.

    Greedy decoding feeds the network its own, slightly wrong, tokens and every control point is an offset
    from the previous one, so errors pile up along the wire; seeing drifted inputs against true targets
    teaches the decoder to steer back onto the wire. A quarter of the samples stay clean.
    """
    batch, length, _ = tokens.shape
    sigma = noise_px / size_px
    steps = torch.randn(batch, length, 2, generator=generator) * (0.5 * sigma)
    jitter = torch.randn(batch, length, 2, generator=generator) * sigma
    keep = (torch.rand(batch, 1, 1, generator=generator) < 0.75).float()
    offset = (steps.cumsum(dim=1) + jitter) * keep * mask[..., None].float().cpu()
    return tokens + torch.cat([torch.zeros(batch, length, 1), offset], dim=-1).to(tokens.device, tokens.dtype)


def zoom_crops(
    images: torch.Tensor, tips: torch.Tensor, has_wire: torch.Tensor, polylines: list[np.ndarray],
    generator: torch.Generator, probability: float = 0.4, max_zoom: float = 2.5,
) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """A random zoom on a share of the frames: a square crop 1/z of the frame (z uniform in [1, max_zoom]) holding
    the tip, scaled back up to the full size, so the wire looks up to max_zoom times wider, as in a small frame
    that the predictor enlarges (a 263 px capture holds a 2 px wire at about 4 px of the 512 px model frame).

    images (B, 1, S, S) in [-1, 1]; tips (B, 2) and polylines (K, 2) in normalised image coordinates, moved
    with the crop (polyline points outside the crop stay outside [0, 1]); has_wire (B,) bool."""
    batch, _, size, _ = images.shape
    out, tips, polylines = images.clone(), tips.clone(), list(polylines)
    chosen = torch.rand(batch, generator=generator) < probability
    for b in torch.nonzero(chosen)[:, 0].tolist():
        zoom = 1.0 + float(torch.rand(1, generator=generator)) * (max_zoom - 1.0)
        crop = max(8, int(round(size / zoom)))
        span = (size - crop) / size  # room for the crop's corner, normalised
        corner = torch.rand(2, generator=generator).numpy() * span
        if bool(has_wire[b]):  # keep the tip inside, a tenth of the crop away from its border
            lo = np.clip(tips[b].numpy() - 0.9 * crop / size, 0.0, span)
            hi = np.clip(tips[b].numpy() - 0.1 * crop / size, 0.0, span)
            corner = lo + (hi - lo) * torch.rand(2, generator=generator).numpy()
        x0, y0 = (int(round(v * size)) for v in corner)
        window = images[b : b + 1, :, y0 : y0 + crop, x0 : x0 + crop]
        out[b] = F.interpolate(window, size=(size, size), mode="bilinear", align_corners=False)[0]
        scale = size / crop
        origin = np.array([x0, y0], np.float64) / size
        tips[b] = torch.from_numpy(((tips[b].numpy() - origin) * scale).astype(np.float32))
        polylines[b] = (np.asarray(polylines[b], np.float64) - origin) * scale
    return out, tips, polylines
