"""The live planes in the page's large area, over viser's scene viewport: where they sit and how they get there.

The planes (AP | LAT side by side, or the one plane) are one JPEG in a viser image element that a style rule
lays over the scene viewport (everything left of the control panel), scaled to fit it (`object-fit: contain`).
Not the scene's background image: in Chromium without a GPU (software WebGL) that path drew 11 page frames/s
at 1.5 cores for 20 images/s, the image element 50 page frames/s at 0.9 cores (measured on the 2-core machine).
The JPEG is encoded no larger than the planes show on the largest canvas among the browsers that share it
(viser reports each canvas's size with every camera message) and, for a small source, no larger than
`max(source, display_size_px)` per plane: the browser scales it up.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from console.sessions import ClientSession

DEFAULT_CANVAS_PX = (1000, 900)  # (W, H) until a browser reports its canvas: a 1400x900 window less the panel
PLANE_GAP_PX = 6  # between the planes, in canvas pixels
MARGIN_GREY = 20  # around and between the planes (as the gap in console.overlay.combine_planes)


@dataclass(frozen=True)
class Layout:
    """Where the planes go in the encoded image."""

    image_px: tuple[int, int]  # (W, H) of the encoded image: the planes side by side
    plane_h_px: int  # every plane's height in the encoded image
    plane_x_px: tuple[int, ...]  # each plane's left edge in the encoded image
    plane_w_on_canvas_px: tuple[float, ...]  # each plane's width as shown on the canvas


def live_image_css(panel_width_px: int) -> str:
    """The style rule that lays the live image (viser's only blob: image on the page) over the scene viewport."""
    rules = {"position": "fixed", "left": "0", "top": "0", "width": f"calc(100vw - {int(panel_width_px)}px)",
             "height": "100vh", "max-width": "none", "object-fit": "contain", "z-index": "0",
             "background": f"rgb({MARGIN_GREY}, {MARGIN_GREY}, {MARGIN_GREY})",
             "pointer-events": "none"}  # over viser's inline styles; clicks go to the scene canvas (console.marks)
    return '<style>img[src^="blob:"] { ' + " ".join(f"{k}: {v} !important;" for k, v in rules.items()) + " }</style>"


def canvas_px(session: ClientSession) -> tuple[int, int]:
    """(W, H) of this browser's scene canvas (drawing-buffer pixels), as its last camera message said."""
    with contextlib.suppress(Exception):
        camera = session.client.camera
        w, h = int(camera.image_width), int(camera.image_height)
        if w > 0 and h > 0:
            return w, h
    return DEFAULT_CANVAS_PX


def layout_for(plane_shapes: list[tuple[int, int]], canvas: tuple[int, int], display_size_px: int) -> Layout:
    """The planes ((H, W) each, in order) side by side, as large as they fit on a canvas (W, H), encoded at
    that size or at max(source height, display_size_px), whichever is smaller."""
    cw, ch = canvas
    aspects = [w / float(h) for h, w in plane_shapes]  # W/H per plane
    gaps = PLANE_GAP_PX * (len(aspects) - 1)
    fit_h = max(1.0, min(float(ch), (cw - gaps) / max(sum(aspects), 1e-6)))  # plane height on the canvas
    source_h = max(h for h, _ in plane_shapes)
    scale = min(1.0, max(source_h, display_size_px) / fit_h)  # never more pixels than the canvas shows
    plane_h = max(1, round(fit_h * scale))
    widths = [max(1, round(a * plane_h)) for a in aspects]
    gap = round(PLANE_GAP_PX * scale)
    xs = [sum(widths[:i]) + gap * i for i in range(len(widths))]
    return Layout((xs[-1] + widths[-1], plane_h), plane_h, tuple(xs), tuple(a * fit_h for a in aspects))


def send_to_viewport(session: ClientSession, jpeg: bytes) -> int:
    """Show `jpeg` in this browser's live image (sent as is: encoded once for all who share it).

    viser keeps only the newest update of an element not yet sent, so a slow browser skips frames instead
    of queueing them. Returns the bytes handed over."""
    session.widgets.live_image._data = jpeg  # noqa: SLF001 - viser's own image prop (GuiImageProps._data)
    return len(jpeg)
