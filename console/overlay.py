"""Draw the prediction over a fluoroscopy frame with OpenCV and encode it once for the browser.

Colours (BGR, OpenCV's order throughout, so nothing is converted before the JPEG encoder): spline green,
control points yellow, tip red, target cyan cross-hair. An optional attention heatmap (encoder or one
decoder token's cross-attention) is blended underneath. All planes go side by side into one JPEG, encoded
once per overlay setting and sent as the same bytes to every browser with that setting.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from console.messages import PlanePrediction

GREEN = (60, 220, 60)
YELLOW = (0, 220, 255)
RED = (40, 40, 255)
CYAN = (255, 230, 0)
GREY = (160, 160, 160)
ROUTE = (140, 120, 0)  # dim cyan: the planned route under the target marker
DIM_ALPHA = 0.35  # an overlay older than console.live_feed.OVERLAY_DIM_AFTER_S is drawn at this opacity


@dataclass(frozen=True)
class OverlayOptions:
    show_spline: bool = True
    show_attention: bool = False
    attention_map: str = "encoder"  # "encoder" or "token N" (N = 0-based decoder token)
    attention_opacity: float = 0.45  # 0..1
    display_size_px: int = 384  # frames are scaled to this height for the browser


def fast_downscale(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """`image` shrunk to (W, H): exact halvings (INTER_AREA: each pixel the mean of 2x2) while it is at least
    twice the target, then bilinear for the rest (a factor under 2, where bilinear does not alias).
    OpenCV's INTER_AREA at a factor like 4/3 takes 8.7 ms on a 1024 frame, bilinear 1.1 ms, a halving 0.2 ms."""
    width, height = size_wh
    while image.shape[1] >= 2 * width and image.shape[0] >= 2 * height:
        image = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if (image.shape[1], image.shape[0]) == (width, height):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)


def attention_for(prediction: PlanePrediction, choice: str) -> np.ndarray | None:
    """The (h, w) uint8 map named by `choice`, or None when the model gave none."""
    if choice == "encoder":
        return prediction.encoder_attention
    if choice.startswith("token "):
        maps = prediction.cross_attention
        index = int(choice.split()[1])
        if maps is None or len(maps) == 0:
            return None
        return maps[min(index, len(maps) - 1)]
    raise ValueError(f"unknown attention map {choice!r} (encoder or 'token N')")


@dataclass(frozen=True)
class EncodedFrame:
    """All planes side by side, JPEG-encoded for the browser."""

    jpeg: bytes
    shape: tuple[int, int, int]  # (H, W, 3) of the encoded image


def combine_planes(frames: dict) -> np.ndarray:
    """Planes side by side (AP first), separated by a thin dark gap: (S, sum W + gaps, 3) uint8."""
    images = list(frames.values())
    if len(images) == 1:
        return images[0]
    gap = np.full((images[0].shape[0], 6, 3), 20, np.uint8)
    parts = []
    for i, image in enumerate(images):
        if i:
            parts.append(gap)
        parts.append(image)
    return np.concatenate(parts, axis=1)


def encode_frame(frames_bgr: dict, jpeg_quality: int) -> EncodedFrame:
    """plane -> (S, W, 3) uint8 BGR (render_plane's output) -> one JPEG of all planes side by side."""
    image = combine_planes(frames_bgr)
    ok, data = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
    if not ok:
        raise RuntimeError("JPEG encoding of the display frame failed")
    return EncodedFrame(data.tobytes(), tuple(image.shape))


def render_plane(
    image: np.ndarray,  # (H, W) uint8
    prediction: PlanePrediction | None,
    target_px: np.ndarray | None,  # (2,)
    options: OverlayOptions,
    label: str = "",
    route_px: np.ndarray | None = None,  # (R, 2) planned route to the target
    *,
    waypoints_px: np.ndarray | None = None,  # (K, 2) the operator's clicked waypoints (numbered dots)
    size_px: int | None = None,  # the output's height (None: options.display_size_px)
    px_scale: float = 1.0,  # the image's pixels per pixel of the coordinates (a downscaled live frame: < 1)
    dim: bool = False,  # the prediction is older than the frame by more than the dimming limit: drawn faintly
    note: str = "",  # a second line under the label (the overlay's age)
) -> np.ndarray:
    """(S, S*W/H, 3) uint8 BGR for the browser, S = size_px. The target and route are the frame's own marks;
    the prediction (attention, spline, control points, tip) may come from an older frame (`dim`, `note`)."""
    h, w = image.shape[:2]
    out_h = int(size_px or options.display_size_px)
    scale = out_h / float(h)
    size = (max(1, int(round(w * scale))), out_h)
    shrink = size[0] < w and out_h < h
    scaled = fast_downscale(image, size) if shrink else cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    bgr = cv2.cvtColor(scaled, cv2.COLOR_GRAY2BGR)
    fade = DIM_ALPHA if dim else 1.0
    if prediction is not None and options.show_attention:
        heat = attention_for(prediction, options.attention_map)
        if heat is not None:
            heat = cv2.resize(heat, size, interpolation=cv2.INTER_LINEAR)
            colour = cv2.applyColorMap(heat, cv2.COLORMAP_JET)
            alpha = float(np.clip(options.attention_opacity, 0.0, 1.0)) * fade
            bgr = cv2.addWeighted(colour, alpha, bgr, 1.0 - alpha, 0.0)
    shift = 4  # sub-pixel drawing: coordinates in 1/16 px
    k = scale * px_scale * (1 << shift)
    if route_px is not None and len(route_px) >= 2 and np.all(np.isfinite(route_px)):
        pts = np.round(np.asarray(route_px, float) * k).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(bgr, [pts], False, ROUTE, 1, cv2.LINE_AA, shift)
    if waypoints_px is not None and len(waypoints_px) and np.all(np.isfinite(waypoints_px)):
        for i, point in enumerate(np.asarray(waypoints_px, float).reshape(-1, 2)):
            c = tuple(int(v) for v in np.round(point * k))
            cv2.circle(bgr, c, int(4 * (1 << shift)), CYAN, -1, cv2.LINE_AA, shift)
            cv2.putText(bgr, str(i + 1), (c[0] // (1 << shift) + 6, c[1] // (1 << shift) - 4),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, CYAN, 1, cv2.LINE_AA)
    if target_px is not None and np.all(np.isfinite(target_px)):
        c = tuple(int(v) for v in np.round(np.asarray(target_px, float) * k))
        r = int(8 * (1 << shift))
        cv2.circle(bgr, c, r, CYAN, 1, cv2.LINE_AA, shift)
        cv2.line(bgr, (c[0] - 2 * r, c[1]), (c[0] - r // 2, c[1]), CYAN, 1, cv2.LINE_AA, shift)
        cv2.line(bgr, (c[0] + r // 2, c[1]), (c[0] + 2 * r, c[1]), CYAN, 1, cv2.LINE_AA, shift)
        cv2.line(bgr, (c[0], c[1] - 2 * r), (c[0], c[1] - r // 2), CYAN, 1, cv2.LINE_AA, shift)
        cv2.line(bgr, (c[0], c[1] + r // 2), (c[0], c[1] + 2 * r), CYAN, 1, cv2.LINE_AA, shift)
    if prediction is not None and options.show_spline:
        marks = bgr.copy() if dim else bgr
        _draw_prediction(marks, prediction, k, shift)
        if dim:
            bgr = cv2.addWeighted(marks, fade, bgr, 1.0 - fade, 0.0)
    if label:
        cv2.putText(bgr, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    if note:
        cv2.putText(bgr, note, (8, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.5, GREY if dim else YELLOW, 1, cv2.LINE_AA)
    return bgr


def _draw_prediction(bgr: np.ndarray, prediction: PlanePrediction, k: float, shift: int) -> None:
    """Spline, control points and tip onto `bgr` (S, W, 3), coordinates times `k` (1/2**shift px)."""
    colour = GREEN if prediction.valid else GREY
    curve = prediction.curve_px
    if len(curve) >= 2 and np.all(np.isfinite(curve)):
        pts = np.round(curve * k).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(bgr, [pts], False, colour, 2, cv2.LINE_AA, shift)
    for p in prediction.control_points_px:
        if np.all(np.isfinite(p)):
            cv2.circle(bgr, tuple(int(v) for v in np.round(p * k)), 3 << shift, YELLOW, 1, cv2.LINE_AA, shift)
    if np.all(np.isfinite(prediction.tip_px)):
        cv2.circle(bgr, tuple(int(v) for v in np.round(prediction.tip_px * k)), 5 << shift, RED, -1,
                   cv2.LINE_AA, shift)
