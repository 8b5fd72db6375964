"""The frames with their overlays, pushed to every watching browser.

One render and one JPEG per distinct overlay setting: browsers that show the same overlay get the same bytes.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import numpy as np

from console.messages import InferenceResult
from console.overlay import EncodedFrame, OverlayOptions, encode_frame, render_plane

if TYPE_CHECKING:
    from console.sessions import ClientSession


def frame_info(result: InferenceResult, target: str) -> str:
    """The line under the frames (benchmarks/console.py finds each frame by its leading `frame N ·`)."""
    frame = result.frame
    parts = [f"frame {frame.frame_id}"]
    if frame.sim_time_s is not None:
        parts.append(f"sim {frame.sim_time_s:.1f} s")
    parts.append(f"target **{target.upper()}**")
    if frame.distance_to_target_mm is not None:
        parts.append(f"tip → target {frame.distance_to_target_mm:.1f} mm")
    confidence = " · ".join(f"{p.upper()} {'ok' if pred.valid else 'INVALID'} {pred.eos_confidence:.2f}"
                            for p, pred in result.predictions.items())
    if confidence:
        parts.append(f"prediction {confidence}")
    if result.error:
        parts.append(f"**{result.error}**")
    return " · ".join(parts)


def show_result(sessions: list[ClientSession], result: InferenceResult, planes: tuple[str, ...], target: str,
                jpeg_quality: int) -> None:
    """Draw the result's planes (in `planes` order, side by side) with each browser's overlay and show them."""
    info = frame_info(result, target)
    encoded: dict[OverlayOptions, EncodedFrame] = {}
    for session in sessions:
        options = session.overlay
        if options not in encoded:
            encoded[options] = encode_frame({
                plane: render_plane(result.frame.images[plane], result.predictions.get(plane),
                                    result.frame.target_px.get(plane), options, plane.upper(),
                                    route_px=result.frame.route_px.get(plane))
                for plane in planes
            }, jpeg_quality)
        show_frames(session, encoded[options], info, jpeg_quality)


def show_frames(session: ClientSession, frame: EncodedFrame, info: str, jpeg_quality: int) -> None:
    """Push this frame (all planes in one JPEG) to the browser at once.

    The JPEG bytes go straight into the image element (viser's `_data` property, the encoded image it would
    otherwise make itself from an array), so a frame is encoded once however many browsers watch; the
    element is created on first use and again when the frame size changes.
    """
    gui = session.client.gui
    w = session.widgets
    with session.lock:
        handle = w.frame_image
        if handle is None or w.frame_shape != frame.shape:
            if handle is not None:
                handle.remove()
            with w.frames_tab:
                handle = gui.add_image(np.zeros(frame.shape, np.uint8), format="jpeg", jpeg_quality=jpeg_quality)
            w.frame_image = handle
            w.frame_shape = frame.shape
        handle._data = frame.jpeg  # noqa: SLF001 - viser's own image prop (GuiImageProps._data), sent as is
        if info and w.shown_frame_info != info:
            w.shown_frame_info = info
            w.frame_info.content = info
    with contextlib.suppress(Exception):
        session.client.flush()  # send now instead of at the end of viser's 1/60 s message window
