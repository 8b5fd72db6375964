"""The operator's marks in the console: where a click on the live planes lands, and the one roadmap every
browser sees (common.roadmap.Roadmap) with its edits.

A click reaches the server as viser's scene click (the live image lets clicks through to the scene canvas
beneath it, console.gui.main_view): a position on the canvas from 0 to 1. The image shows the planes side by
side, scaled to fit the canvas (`object-fit: contain`), as the browser's last `Shown` layout placed them;
`click_on_plane` undoes that to a plane and a point in the source frame's pixels.

Only the controlling browser edits (console.gui.marks_panel checks). Every change goes to the inference
worker, the recording and every browser's overlay (ConsoleApp._marks_changed).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from common.roadmap import Roadmap, RoadmapError
from console.gui.main_view import Layout

MARK_TOOLS = ("off", "target", "add waypoint", "move waypoint", "delete waypoint")
EDGE_SLACK = 0.01  # of the plane's height: a click this far beside a plane lands on its edge
PICK_RADIUS = 0.04  # a click this far (fraction of the frame's width) from a waypoint picks it


@dataclass(frozen=True)
class Shown:
    """What one browser's live image showed: the layout it was encoded with and each plane's source size."""

    layout: Layout
    planes: tuple[str, ...]  # in layout order
    frame_sizes_px: tuple[tuple[int, int], ...]  # (W, H) of each plane's source frame


def click_on_plane(screen_pos: tuple[float, float], canvas_px: tuple[int, int],
                   shown: Shown) -> tuple[str, tuple[float, float]] | None:
    """(plane, (x, y) in that plane's source pixels) under a click at `screen_pos` (0..1 over the canvas of
    `canvas_px` (W, H)), or None when the click is beside the planes."""
    cw, ch = (float(v) for v in canvas_px)
    iw, ih = (float(v) for v in shown.layout.image_px)
    scale = min(cw / iw, ch / ih)  # object-fit: contain
    x = (float(screen_pos[0]) * cw - (cw - iw * scale) / 2.0) / scale  # encoded-image pixels
    y = (float(screen_pos[1]) * ch - (ch - ih * scale) / 2.0) / scale
    plane_h = float(shown.layout.plane_h_px)
    edge = EDGE_SLACK * plane_h  # a click on a plane's very edge (the mouse's pixel rounding) still counts
    if not -edge <= y <= plane_h + edge:
        return None
    for i, (plane, left) in enumerate(zip(shown.planes, shown.layout.plane_x_px, strict=False)):
        w_px, h_px = shown.frame_sizes_px[i]
        width = plane_h * w_px / float(h_px)
        if left - edge <= x <= left + width + edge:
            k = h_px / plane_h  # source pixels per encoded pixel
            return plane, (min(max((x - left) * k, 0.0), float(w_px)), min(max(y * k, 0.0), float(h_px)))
    return None


class MarksBook:
    """The console's roadmap and the edits a click or a button makes (thread-safe; each edit replaces it)."""

    def __init__(self, roadmap: Roadmap | None = None) -> None:
        self._lock = threading.Lock()
        self.roadmap = roadmap or Roadmap()
        self.version = 0
        self.seeded_for: int | None = None  # simulator: the anatomy seed its roadmap was loaded for
        self._picked: dict[int, tuple[str, int]] = {}  # client id -> (plane, waypoint) picked to move

    def replace(self, roadmap: Roadmap, seeded_for: int | None = None) -> Roadmap:
        """The roadmap as a whole; `seeded_for`: it is the simulator's own for that anatomy (else the anatomy it
        was seeded for stays: marks loaded over the simulator's are not replaced by them again)."""
        with self._lock:
            self.roadmap = roadmap
            self.version += 1
            if seeded_for is not None:
                self.seeded_for = seeded_for
            self._picked.clear()
            return roadmap

    def click(self, client_id: int, tool: str, plane: str, xy_px: tuple[float, float],
              frame_size_px: tuple[int, int]) -> tuple[Roadmap | None, str]:
        """Apply `tool` at a click; (the new roadmap or None when nothing changed, what happened)."""
        radius = PICK_RADIUS * frame_size_px[0]
        label = plane.upper()
        with self._lock:
            old = self.roadmap
            try:
                if tool == "target":
                    new, what = old.with_target(plane, xy_px, frame_size_px), f"target set in {label}"
                elif tool == "add waypoint":
                    new = old.with_waypoint(plane, xy_px, frame_size_px)
                    what = f"waypoint {len(new.views[plane].route_px)} added in {label}"
                elif tool == "delete waypoint":
                    index = old.nearest_waypoint(plane, _in(old, plane, xy_px, frame_size_px), radius)
                    if index is None:
                        return None, f"no waypoint near the click in {label}"
                    new, what = old.without_waypoint(plane, index), f"waypoint {index + 1} deleted in {label}"
                elif tool == "move waypoint":
                    picked = self._picked.pop(client_id, None)
                    if picked is None or picked[0] != plane:
                        index = old.nearest_waypoint(plane, _in(old, plane, xy_px, frame_size_px), radius)
                        if index is None:
                            return None, f"no waypoint near the click in {label}: click on one to move it"
                        self._picked[client_id] = (plane, index)
                        return None, f"waypoint {index + 1} in {label} picked: click where it goes"
                    new = old.with_waypoint_moved(plane, picked[1], xy_px, frame_size_px)
                    what = f"waypoint {picked[1] + 1} moved in {label}"
                else:
                    return None, "marking is off: choose a tool under Marks"
            except RoadmapError as error:
                return None, str(error)
            self.roadmap = new
            self.version += 1
            return new, what

    def edit(self, change) -> Roadmap:
        """Apply `change` (Roadmap -> Roadmap, may raise RoadmapError) as one edit."""
        with self._lock:
            self.roadmap = change(self.roadmap)
            self.version += 1
            self._picked.clear()
            return self.roadmap


def _in(roadmap: Roadmap, plane: str, xy_px, frame_size_px) -> tuple[float, float]:
    """A click's point in the pixels the plane's marks are kept in."""
    marks = roadmap.views.get(plane)
    if marks is None or tuple(marks.frame_size_px) == tuple(frame_size_px):
        return xy_px
    return (xy_px[0] * marks.frame_size_px[0] / frame_size_px[0], xy_px[1] * marks.frame_size_px[1] / frame_size_px[1])


def undo_last_waypoint(roadmap: Roadmap, plane: str) -> Roadmap:
    marks = roadmap.as_operator().views.get(plane)
    if marks is None or not marks.route_px:
        raise RoadmapError(f"no waypoint to undo in {plane.upper()}")
    return roadmap.without_waypoint(plane, len(marks.route_px) - 1)


def describe(roadmap: Roadmap, planes, needs_route: bool = True) -> str:
    """One line for the Marks panel: who drew them and what is still missing."""
    origin = {"simulator": "the simulator's own roadmap (loaded as if drawn)", "operator": "drawn by the operator",
              "file": "loaded from a file"}[roadmap.origin]
    parts = []
    for plane in planes:
        marks = roadmap.as_operator().views.get(plane)
        target = "target set" if marks is not None and marks.target_px is not None else "no target"
        count = 0 if marks is None else len(marks.route_px)
        parts.append(f"{plane.upper()}: {target}, {count} waypoints")
    missing = roadmap.why_incomplete(planes, needs_route=needs_route) if planes else None
    return f"Marks {origin}. " + "; ".join(parts) + (f". **Autonomy refuses: {missing}.**" if missing else ".")
