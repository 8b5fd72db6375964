"""The console's live-frames thread: every frame the source produces, shown to every browser as it arrives,
with the newest result's overlay, apart from the model's path (console.result_feed).

Frames come on their own bounded latest-only queue (channels.display_frames, from the control process for
the simulator or from the inference worker's source reader); a frame the GUI had no time for is skipped.
Per shown frame one JPEG per group of browsers with the same overlay options (console.gui.main_view), sized
to the largest canvas of the group. A result is drawn at once on its own frame
when that is the frame on screen, or when the live frames have paused; else the next live frame carries it.
Autonomy never looks at these frames: it acts on the model's frame and result only.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import TYPE_CHECKING

from console.gui.frame_view import compose, frame_info_html, plane_order
from console.gui.main_view import Layout, canvas_px, layout_for, send_to_viewport
from console.live_stats import LiveStats
from console.marks import Shown
from console.messages import InferenceResult, LiveFrame

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession

LIVE_PAUSED_S = 0.1  # no live frame for this long: a new result is drawn at once on the frame on screen


class LiveFeed:
    """Holds the newest live frame and result; draws and sends them (one thread at a time)."""

    def __init__(self, app: ConsoleApp) -> None:
        self.app = app
        self.stats = LiveStats()
        self.live: LiveFrame | None = None  # the frame on screen
        self.live_s = 0.0  # monotonic time it reached the GUI
        self._result: tuple[InferenceResult, float] | None = None  # newest result, the time it reached the GUI
        self._overlay_frame: int | None = None  # frame id of the result whose overlay is on screen
        self._show_lock = threading.Lock()

    # --------------------------------------------------------------------------------------- inputs
    def run(self) -> None:
        """The thread: take the newest live frame (skipping older ones) and show it."""
        frames = self.app.channels.display_frames
        while not self.app._stopping.is_set():
            try:
                live = frames.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                return
            self.stats.frames_received += 1
            while True:
                try:
                    live = frames.get_nowait()
                except queue.Empty:
                    break
                self.stats.frames_received += 1
                self.stats.frames_skipped += 1
            try:
                self.show(live)
            except Exception as error:  # noqa: BLE001 - show it, keep the console alive
                self.app._warn(f"display failed: {error}")

    def result_arrived(self, result: InferenceResult, received_s: float) -> None:
        """A new result (the results thread): drawn now on its own frame, or when live frames have paused."""
        self._result = (result, received_s)
        live = self.live
        own = live is not None and live.frame.frame_id == result.frame.frame_id
        if live is None or result.frame.acquired_s > live.frame.acquired_s:
            self.show(LiveFrame(result.frame))  # its frame is newer than the one on screen
        elif own or time.monotonic() - self.live_s > LIVE_PAUSED_S:
            self.show(live)

    def redraw(self) -> None:
        """Show the frame on screen again (the marks changed while the source may be still)."""
        live = self.live
        if live is not None:
            self.show(live)

    # --------------------------------------------------------------------------------------- output
    def show(self, live: LiveFrame) -> None:
        """Draw `live` with the newest result for every watching browser and send it."""
        app = self.app
        with self._show_lock:
            if self.live is not None and live.frame.acquired_s < self.live.frame.acquired_s:
                return  # never step back to an older frame
            new_frame = self.live is None or live.frame.frame_id != self.live.frame.frame_id
            if new_frame:
                self.live_s = time.monotonic()
            self.live = live
            pending = self._result
            result = pending[0] if pending and pending[0].frame.acquired_s <= live.frame.acquired_s else None
            sessions = [s for s in app.browsers.watching() if s.widgets is not None]
            sent = self._send(sessions, live, result)
            shown_s = time.monotonic()
            new_overlay = result is not None and result.frame.frame_id != self._overlay_frame
            if sessions:
                self.stats.frame_shown(len({key for key, _ in sent}), {cid: n for _, (cid, n) in sent}, new_frame,
                                       new_overlay)
                app.timings.live_shown(live.frame, shown_s)
                if new_overlay:
                    self._overlay_frame = result.frame.frame_id
                    app.timings.frame_shown(result, pending[1], shown_s)

    def _send(self, sessions: list[ClientSession], live: LiveFrame, result: InferenceResult | None) -> list:
        """One JPEG per overlay options group, sent to its members: [(options, (client id, bytes))] per browser."""
        cfg = self.app.config
        groups: dict[object, list[ClientSession]] = {}
        for session in sessions:
            groups.setdefault(session.overlay, []).append(session)
        planes = plane_order(live.frame.images)
        shapes = [live.frame.images[p].shape[:2] for p in planes]
        shapes = [(round(h / live.image_scale), round(w / live.image_scale)) for h, w in shapes]  # source px
        roadmap = self.app.marks.roadmap
        info = frame_info_html(live, result, self.app.target, roadmap.origin)
        sent, shown_px = [], 0
        for options, members in groups.items():
            layout = max((layout_for(shapes, canvas_px(s), cfg.display_size_px) for s in members),
                         key=lambda lay: lay.plane_h_px)  # the largest any member shows
            shown_px = max(shown_px, _longest_side_px(layout, shapes))
            jpeg = compose(live, result, options, layout, cfg.jpeg_quality, roadmap)
            shown = Shown(layout, planes, tuple((w, h) for h, w in shapes))
            for session in members:
                session.shown = shown
                sent.append((options, (session.client.client_id, self._push(session, jpeg, info))))
        shared = self.app.channels.screen_px
        if shared is not None and shown_px:
            shared.value = shown_px  # the next live frames travel at this size (console.live_frames)
        return sent

    @staticmethod
    def _push(session: ClientSession, jpeg: bytes, info: str) -> int:
        """The frame and its line to one browser, at once; returns the bytes handed over."""
        w = session.widgets
        with session.lock:
            n = send_to_viewport(session, jpeg)
            if w.shown_frame_info != info:
                w.shown_frame_info = info
                w.frame_info.content = info
                n += len(info)
        try:
            session.client.flush()  # send now instead of at the end of viser's 1/60 s message window
        except Exception:  # noqa: BLE001 - a browser that just left
            pass
        return n


def _longest_side_px(layout: Layout, shapes: list[tuple[int, int]]) -> int:
    """A plane's longer side as the layout encodes it (planes (H, W) in source px)."""
    return max(round(layout.plane_h_px * max(1.0, w / float(h))) for h, w in shapes)
