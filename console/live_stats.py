"""What the live view did, for the status panel and benchmarks/console.py: live frames and overlays shown per
second, JPEG encodes, and the bytes handed to each browser per second. Thread-safe; times are monotonic."""

from __future__ import annotations

import threading
import time
from collections import deque

RATE_WINDOW_S = 2.0  # rates are counted over this many recent seconds


class LiveStats:
    def __init__(self) -> None:
        self.frames_received = 0  # live frames that reached the GUI process
        self.frames_skipped = 0  # live frames a newer one replaced before they were shown (the GUI was busy)
        self.frames_shown = 0  # distinct live frames handed to the browsers (however many browsers)
        self.redraws = 0  # a frame on screen drawn again with a newer overlay
        self.overlays_shown = 0  # results whose overlay reached the browsers
        self.encodes = 0  # JPEGs made (one per overlay option group and canvas shape, per shown frame)
        self.last_encodes = 0  # JPEGs made for the newest shown frame
        self.bytes_sent: dict[int, int] = {}  # viser client id -> bytes handed to its connection, all told
        self._lock = threading.Lock()
        self._shown_s: deque = deque()
        self._overlay_s: deque = deque()
        self._bytes: dict[int, deque] = {}  # client id -> (monotonic s, bytes)

    def frame_shown(self, encodes: int, bytes_by_client: dict[int, int], new_frame: bool, new_overlay: bool) -> None:
        now = time.monotonic()
        with self._lock:
            self.encodes += encodes
            self.last_encodes = encodes
            if new_frame:
                self.frames_shown += 1
                self._shown_s.append(now)
            else:
                self.redraws += 1
            if new_overlay:
                self.overlays_shown += 1
                self._overlay_s.append(now)
            for client_id, n in bytes_by_client.items():
                self.bytes_sent[client_id] = self.bytes_sent.get(client_id, 0) + n
                self._bytes.setdefault(client_id, deque()).append((now, n))
            self._trim(now)

    def forget_client(self, client_id: int) -> None:
        with self._lock:
            self._bytes.pop(client_id, None)

    def _trim(self, now: float) -> None:
        for times in (self._shown_s, self._overlay_s):
            while times and now - times[0] > RATE_WINDOW_S:
                times.popleft()
        for sent in self._bytes.values():
            while sent and now - sent[0][0] > RATE_WINDOW_S:
                sent.popleft()

    def live_fps(self) -> float:
        """Live frames shown per second, recently."""
        with self._lock:
            self._trim(time.monotonic())
            return len(self._shown_s) / RATE_WINDOW_S

    def overlay_fps(self) -> float:
        """New overlays (results) shown per second, recently."""
        with self._lock:
            self._trim(time.monotonic())
            return len(self._overlay_s) / RATE_WINDOW_S

    def bytes_per_s(self) -> dict[int, float]:
        """Client id -> bytes per second handed to that browser's connection, recently."""
        with self._lock:
            self._trim(time.monotonic())
            return {cid: sum(n for _, n in sent) / RATE_WINDOW_S for cid, sent in self._bytes.items()}

    def snapshot(self) -> dict:
        rates = self.bytes_per_s()
        return {"live_fps": self.live_fps(), "overlay_fps": self.overlay_fps(),
                "live_frames_received": self.frames_received, "live_frames_skipped": self.frames_skipped,
                "live_frames_shown": self.frames_shown, "live_redraws": self.redraws,
                "overlays_shown": self.overlays_shown,
                "display_encodes": self.encodes, "display_encodes_last_frame": self.last_encodes,
                "display_bytes_per_s": rates}
