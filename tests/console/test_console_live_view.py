"""The live view's drawing and transport (console.live_feed, console.gui.frame_view, console.gui.main_view):
frames sized to the canvas that shows them, one JPEG per overlay option group, overlays marked with their age.

Browsers are stand-ins that keep what viser would send them (a real viser and Chromium: test_console_live_browser).
"""

from __future__ import annotations

import threading
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np

from console.config import ConsoleConfig
from console.gui.frame_view import OVERLAY_DIM_AFTER_S, compose, frame_info_html
from console.gui.main_view import layout_for
from console.live_feed import LiveFeed
from console.live_frames import SCREEN_MAX_PX, screen_copy, screen_px
from console.marks import MarksBook
from console.messages import FrameMsg, InferenceResult, LiveFrame, PlanePrediction
from console.overlay import OverlayOptions, fast_downscale
from console.sessions import ClientSession
from console.timings import FrameTimings


def _frame(frame_id: int, acquired_s: float, size_px: int = 256) -> FrameMsg:
    image = np.full((size_px, size_px), 120, np.uint8)
    return FrameMsg(frame_id, acquired_s, {"ap": image, "lat": image.copy()})


def _result(frame: FrameMsg) -> InferenceResult:
    s = frame.images["ap"].shape[0]
    curve = np.stack([np.full(16, s / 2), np.linspace(s * 0.1, s * 0.9, 16)], axis=1).astype(np.float32)  # (16, 2)
    prediction = PlanePrediction(curve, curve[::4], curve[0], 0.9, True, None, None, 1.0)
    return InferenceResult(frame, {"ap": prediction, "lat": prediction}, None, 1.0, 0.0, frame.acquired_s, 0)


def _decode(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)  # (H, W, 3) BGR


class _Image:
    """A viser image element's stand-in: keeps every JPEG set on it."""

    def __init__(self, sent: list) -> None:
        self.sent = sent

    @property
    def _data(self) -> bytes:
        return self.sent[-1]

    @_data.setter
    def _data(self, jpeg: bytes) -> None:
        self.sent.append(jpeg)


class _Browser:
    """What a viser client would send: the live images and the frame line, kept."""

    def __init__(self, client_id: int, canvas: tuple[int, int], options: OverlayOptions) -> None:
        self.sent: list[bytes] = []
        camera = SimpleNamespace(image_width=canvas[0], image_height=canvas[1])
        client = SimpleNamespace(client_id=client_id, camera=camera, flush=lambda: None)
        self.session = ClientSession(client=client, authenticated=True, overlay=options)
        self.session.widgets = SimpleNamespace(shown_frame_info=None, frame_info=SimpleNamespace(content=""),
                                               live_image=_Image(self.sent))


def _feed(browsers: list[_Browser]) -> LiveFeed:
    app = SimpleNamespace(config=ConsoleConfig(), target="bca", timings=FrameTimings(),
                          channels=SimpleNamespace(screen_px=SimpleNamespace(value=SCREEN_MAX_PX)),
                          browsers=SimpleNamespace(watching=lambda: [b.session for b in browsers]),
                          marks=MarksBook(), _stopping=threading.Event())
    return LiveFeed(app)


def test_the_encoded_frame_follows_the_canvas_size():
    planes = [(1024, 1024), (1024, 1024)]
    big = layout_for(planes, (1000, 900), 384)
    small = layout_for(planes, (500, 400), 384)
    assert big.image_px == (1000, 497)  # a 1024 frame: sent at the size the canvas shows it, not at 1024
    assert small.image_px == (500, 247)
    jpeg = compose(LiveFrame(_frame(1, 0.0, 1024)), None, OverlayOptions(), small, 85)
    assert _decode(jpeg).shape == (247, 500, 3)
    one = layout_for([(1024, 1024)], (1000, 600), 384)
    assert one.image_px == (600, 600)  # one plane: as tall as the canvas
    # A 256 frame is not blown up past max(source, display size) per plane; the browser scales it.
    sim = layout_for([(256, 256), (256, 256)], (1000, 900), 384)
    assert sim.plane_h_px == 384 and sim.image_px[0] < 1000
    assert min(sim.plane_w_on_canvas_px) >= 480  # but it is shown at the full size on the canvas


def test_a_large_live_frame_travels_downscaled_with_its_overlay_in_place():
    frame = _frame(1, 0.0, 1024)
    live = screen_copy(frame)
    assert live.frame.images["ap"].shape == (SCREEN_MAX_PX, SCREEN_MAX_PX)
    layout = layout_for([(1024, 1024), (1024, 1024)], (1000, 900), 384)
    full, small = (_decode(compose(x, _result(frame), OverlayOptions(), layout, 95)) for x in (LiveFrame(frame), live))
    green = [np.argwhere(_is_green(image)) for image in (full, small)]
    assert len(green[0]) > 100 and abs(np.median(green[0][:, 1]) - np.median(green[1][:, 1])) <= 1.0


def test_every_display_jpeg_names_its_frame_and_its_overlays_frame():
    """The comment the page-side counter reads (benchmarks/page_frames.py); the picture still decodes."""
    layout = layout_for([(256, 256), (256, 256)], (1000, 900), 384)
    older, live = _frame(3, 0.0), _frame(5, 0.1)
    with_overlay = compose(LiveFrame(live), _result(older), OverlayOptions(), layout, 85)
    without = compose(LiveFrame(live), None, OverlayOptions(), layout, 85)
    assert b"splineformer frame=5 overlay=3" in with_overlay[:128]
    assert b"splineformer frame=5 overlay=-1" in without[:128]
    assert _decode(with_overlay).shape == (layout.image_px[1], layout.image_px[0], 3)


def test_fast_downscale_keeps_a_thin_wire_where_area_averaging_puts_it():
    """Halvings then bilinear (console.overlay.fast_downscale) against OpenCV's area average, on a noisy frame
    with a 1-px dark wire: the same brightness and the wire in the same column, at 768 (one bilinear step)
    and at 490 (a halving first)."""
    rng = np.random.default_rng(0)
    image = rng.integers(100, 160, (1024, 1024)).astype(np.uint8)
    image[:, 600] = 10  # the wire, one column
    for side in (768, 490):
        fast = fast_downscale(image, (side, side))
        area = cv2.resize(image, (side, side), interpolation=cv2.INTER_AREA)
        assert fast.shape == area.shape == (side, side)
        assert abs(float(fast.mean()) - float(area.mean())) < 0.5
        assert int(np.argmin(fast.mean(axis=0))) == int(np.argmin(area.mean(axis=0)))
        assert fast.mean(axis=0).min() < image.mean() - 15  # still visibly darker than its surroundings


def _is_green(image: np.ndarray) -> np.ndarray:
    b, g, r = (image[..., i].astype(int) for i in range(3))
    return (g > 150) & (g - r > 80) & (g - b > 80)


def test_two_browsers_with_the_same_overlay_share_one_encode():
    same = [_Browser(1, (1000, 900), OverlayOptions()), _Browser(2, (1000, 900), OverlayOptions()),
            _Browser(4, (600, 400), OverlayOptions())]  # a smaller canvas: the group's largest size serves it
    other = _Browser(3, (700, 500), OverlayOptions(show_spline=False))
    feed = _feed([*same, other])
    frame = _frame(1, 10.0, 1024)  # larger than either canvas shows it
    feed.result_arrived(_result(frame), 10.1)  # its frame is newer than none: shown at once
    assert feed.stats.last_encodes == 2  # one per overlay option group, not per browser
    assert same[0].sent[-1] is same[1].sent[-1] is same[2].sent[-1]  # the very same bytes
    assert other.sent[-1] != same[0].sent[-1]
    assert _decode(other.sent[-1]).shape[1] < _decode(same[0].sent[-1]).shape[1]  # its canvas is smaller
    rates = feed.stats.bytes_per_s()
    assert set(rates) == {1, 2, 3, 4} and all(v > 0 for v in rates.values())
    assert feed.stats.bytes_sent[1] >= len(same[0].sent[-1])


def test_live_frames_travel_at_the_largest_size_a_browser_shows_them():
    """The feed publishes the plane size the largest canvas shows (console.live_frames.screen_copy reads it in
    the worker): a 1024 pair in a 1400x900 window travels at 497 px, is drawn without resizing again, and grows
    when a larger canvas joins."""
    browsers = [_Browser(1, (1000, 900), OverlayOptions()), _Browser(2, (500, 400), OverlayOptions(show_spline=False))]
    feed = _feed(browsers)
    frame = _frame(1, 10.0, 1024)
    feed.show(screen_copy(frame, screen_px(feed.app.channels.screen_px)))
    assert feed.app.channels.screen_px.value == 497  # the larger canvas's plane height, not the smaller one's
    live = screen_copy(replace(frame, frame_id=2, acquired_s=10.1), screen_px(feed.app.channels.screen_px))
    assert live.frame.images["ap"].shape == (497, 497)
    feed.show(live)
    assert _decode(browsers[0].sent[-1]).shape[:2] == (497, 1000)
    browsers.append(_Browser(3, (1800, 1000), OverlayOptions()))
    feed.show(screen_copy(replace(frame, frame_id=3, acquired_s=10.2), screen_px(feed.app.channels.screen_px)))
    assert feed.app.channels.screen_px.value > 800
    assert screen_copy(frame, screen_px(feed.app.channels.screen_px)).frame.images["ap"].shape[0] > 800


def test_the_overlay_on_a_newer_frame_shows_its_age_and_dims_past_the_limit():
    browser = _Browser(1, (1000, 900), OverlayOptions())
    feed = _feed([browser])
    old = _frame(1, 10.0)
    feed.show(LiveFrame(old))
    assert "no overlay yet" in browser.session.widgets.frame_info.content  # no result yet: no overlay
    assert not _is_green(_decode(browser.sent[-1])).any()
    feed.result_arrived(_result(old), 10.05)  # its own frame is on screen: drawn on it at once
    own = _decode(browser.sent[-1])
    assert 'data-overlay-age-ms="0"' in browser.session.widgets.frame_info.content
    fresh = replace(_frame(2, 10.0 + OVERLAY_DIM_AFTER_S / 2), images=old.images)
    feed.show(LiveFrame(fresh))
    line = browser.session.widgets.frame_info.content
    assert line.startswith('<div id="sf-frame" data-frame="2"') and "overlay 125 ms old" in line
    assert _is_green(_decode(browser.sent[-1])).sum() > 0.8 * _is_green(own).sum()  # drawn, not dimmed yet
    stale = replace(fresh, frame_id=3, acquired_s=10.0 + 2 * OVERLAY_DIM_AFTER_S)
    feed.show(LiveFrame(stale))
    assert "overlay 500 ms old" in browser.session.widgets.frame_info.content
    assert _is_green(_decode(browser.sent[-1])).sum() < 0.2 * _is_green(own).sum()  # dimmed
    feed.show(LiveFrame(old))  # an older frame arriving late is not shown over a newer one
    assert 'data-frame="3"' in browser.session.widgets.frame_info.content
    assert feed.stats.frames_shown == 3 and feed.stats.overlays_shown == 1


def test_the_frame_line_names_the_frame_first():
    line = frame_info_html(LiveFrame(_frame(7, 1.0)), None, "lcca")
    text = line.split(">", 1)[1]
    assert text.startswith("frame 7 · ") and "<b>LCCA</b>" in text
