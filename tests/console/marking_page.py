"""The console's page in Chromium for the marking tests: the session behind it and clicks on plane pixels."""

from __future__ import annotations

import contextlib

from chromium_page import chromium_page
from console_standins import wait_for

from console.marks import Shown

LIVE_IMAGE_BOX_JS = ("() => { const r = document.querySelector('img[src^=\"blob:\"]').getBoundingClientRect();"
                     " return [r.width, r.height]; }")


def screen_pos_of(plane: str, xy_px, canvas_px, shown: Shown) -> tuple[float, float]:
    """Where on the canvas (0..1) a plane's source pixel is shown: the inverse of console.marks.click_on_plane."""
    cw, ch = canvas_px
    iw, ih = shown.layout.image_px
    scale = min(cw / iw, ch / ih)
    i = shown.planes.index(plane)
    k = shown.layout.plane_h_px / shown.frame_sizes_px[i][1]
    x = (shown.layout.plane_x_px[i] + xy_px[0] * k) * scale + (cw - iw * scale) / 2
    y = xy_px[1] * k * scale + (ch - ih * scale) / 2
    return x / cw, y / ch


@contextlib.contextmanager
def controlling_page(app):
    """(page, its ClientSession) of a new Chromium on the console, once it shows a frame and holds control."""
    before = set(app.browsers.sessions)
    with chromium_page(f"http://127.0.0.1:{app.port}") as page:
        page.locator("#sf-frame").first.wait_for(timeout=60000)
        wait_for(lambda: set(app.browsers.sessions) - before, 30, "the page's session")
        session = app.browsers.sessions[max(set(app.browsers.sessions) - before)]
        wait_for(lambda: session.shown is not None and app.browsers.may_control(session), 30, "control")
        yield page, session


def click_plane(page, session, plane: str, xy_px) -> None:
    """A real mouse click on the live image where `plane`'s source pixel `xy_px` is shown."""
    box = page.evaluate(LIVE_IMAGE_BOX_JS)
    sx, sy = screen_pos_of(plane, xy_px, box, session.shown)
    page.mouse.click(sx * box[0], sy * box[1])
