"""One picture of the live planes for the viewport: the newest live frame with the newest result's overlay,
and the line the page shows with it.

The overlay is drawn on its own frame when the live frame is that frame; on a newer live frame it is marked
with its age ("overlay 120 ms old") and, past OVERLAY_DIM_AFTER_S, drawn faintly. No result yet: no overlay.
"""

from __future__ import annotations

import html
from typing import TYPE_CHECKING

import cv2
import numpy as np

from console.gui.main_view import MARGIN_GREY, Layout
from console.messages import InferenceResult, LiveFrame
from console.overlay import OverlayOptions, render_plane

if TYPE_CHECKING:
    from common.roadmap import Roadmap

OVERLAY_DIM_AFTER_S = 0.25  # an overlay older than its live frame by more than this is dimmed


def plane_order(images: dict) -> tuple[str, ...]:
    """The frame's planes, AP first."""
    return tuple(sorted(images, key=lambda p: (p != "ap", p)))


def overlay_age_s(live: LiveFrame, result: InferenceResult | None) -> float | None:
    """How much older the result's frame is than the live frame (0: its own frame); None without a result."""
    if result is None:
        return None
    return max(0.0, live.frame.acquired_s - result.frame.acquired_s)


def compose(live: LiveFrame, result: InferenceResult | None, options: OverlayOptions, layout: Layout,
            jpeg_quality: int, roadmap: Roadmap | None = None) -> bytes:
    """The planes side by side as the layout places them, with the result's overlay and the console's marks
    (`roadmap`; None: the frame's own), as one JPEG."""
    frame = live.frame
    age_s = overlay_age_s(live, result)
    dim = age_s is not None and age_s > OVERLAY_DIM_AFTER_S
    note = f"overlay {age_s * 1e3:.0f} ms old" if age_s else ""
    w, h = layout.image_px
    canvas = np.full((h, w, 3), MARGIN_GREY, np.uint8)  # (H, W, 3) BGR
    for plane, x in zip(plane_order(frame.images), layout.plane_x_px, strict=False):
        target, route, waypoints = _marks(frame, plane, roadmap, live.image_scale)
        drawn = render_plane(frame.images[plane], result.predictions.get(plane) if result else None,
                             target, options, plane.upper(), route_px=route, waypoints_px=waypoints,
                             size_px=layout.plane_h_px, px_scale=live.image_scale, dim=dim, note=note)
        part = drawn[:h, : max(0, w - x)]
        canvas[:part.shape[0], x:x + part.shape[1]] = part
    ok, data = cv2.imencode(".jpg", canvas, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
    if not ok:
        raise RuntimeError("JPEG encoding of the display frame failed")
    return with_frame_comment(data.tobytes(), frame.frame_id, result.frame.frame_id if result else None)


def with_frame_comment(jpeg: bytes, frame_id: int, overlay_frame_id: int | None) -> bytes:
    """`jpeg` with a comment segment naming the frame and the overlay's frame (`FRAME_COMMENT`), after the
    start marker and the JFIF header, so whatever shows the picture can tell which frame it is
    (benchmarks/page_frames.py)."""
    text = FRAME_COMMENT.format(frame=int(frame_id), overlay=-1 if overlay_frame_id is None else int(overlay_frame_id))
    body = text.encode("ascii")
    at = 4 + int.from_bytes(jpeg[4:6], "big") if jpeg[2:4] == b"\xff\xe0" else 2  # after SOI (+ APP0)
    return jpeg[:at] + b"\xff\xfe" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[at:]


FRAME_COMMENT = "splineformer frame={frame} overlay={overlay}"  # overlay -1: none


def _marks(frame, plane: str, roadmap: Roadmap | None, image_scale: float):
    """(target (2,), route (R, 2), waypoints (K, 2) or None) in the plane's source pixels."""
    if roadmap is None:
        return frame.target_px.get(plane), frame.route_px.get(plane), None
    marks = roadmap.views.get(plane)
    if marks is None:
        return None, None, None
    h, w = frame.images[plane].shape[:2]
    marks = marks.scaled_to((round(w / image_scale), round(h / image_scale)))
    route = np.asarray(marks.route_px, float).reshape(-1, 2)
    target = None if marks.target_px is None else np.asarray(marks.target_px, float)
    return target, route, None if roadmap.origin == "simulator" else route


def frame_info_html(live: LiveFrame, result: InferenceResult | None, target: str, marks_origin: str = "") -> str:
    """The line beside the viewport. Its text starts `frame N ·` (benchmarks/console.py and the browser
    tests find each live frame by it); data-* attributes carry the numbers for the tests."""
    frame = live.frame
    age_s = overlay_age_s(live, result)
    parts = [f"frame {frame.frame_id}"]
    if frame.sim_time_s is not None:
        parts.append(f"sim {frame.sim_time_s:.1f} s")
    parts.append(f"target <b>{html.escape(target.upper())}</b>")
    if marks_origin == "simulator":
        parts.append("marks: the simulator's roadmap")
    if frame.distance_to_target_mm is not None:
        parts.append(f"tip → target {frame.distance_to_target_mm:.1f} mm")
    if result is None:
        parts.append("no overlay yet")
    else:
        parts.append("overlay on this frame" if not age_s else f"overlay {age_s * 1e3:.0f} ms old")
        parts.extend(f"{p.upper()} {'ok' if pred.valid else 'INVALID'} {pred.eos_confidence:.2f}"
                     for p, pred in result.predictions.items())
        if result.error:
            parts.append(f"<b>{html.escape(result.error)}</b>")
    overlay_frame = "" if result is None else str(result.frame.frame_id)
    age_ms = "" if age_s is None else f"{age_s * 1e3:.0f}"
    return (f'<div id="sf-frame" data-frame="{frame.frame_id}" data-overlay-frame="{overlay_frame}" '
            f'data-overlay-age-ms="{age_ms}" style="font-size:0.85em; padding: 0 0.75em">{" · ".join(parts)}</div>')
