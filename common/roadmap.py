"""The operator's marks on each view: the target site (one click) and the roadmap, the route from the access to
the target as a few clicked waypoints joined by straight segments. Frame pixels of that view, each view marked
on its own (nothing ties a point of one view to a point of the other).

A `Roadmap` is immutable: every edit returns a new one, so a reader on another thread never sees half an edit.
It travels as JSON (`--roadmap FILE`, the console's Save/Load):

    {"format": "splineformer-roadmap/1", "origin": "operator",
     "views": {"ap": {"frame_size_px": [1024, 1024], "target_px": [x, y], "route_px": [[x, y], ...],
                      "field_of_view_mm": 150.0}, "lat": {...}}}

`field_of_view_mm` (optional) is the frame's width at the isocentre; it turns the route's pixels into the
millimetres the policy's route features count in. The default is the simulator's (150 mm).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.polyline import arc_lengths, cut_polyline_to_image, resample_even

ROADMAP_FORMAT = "splineformer-roadmap/1"
MIN_WAYPOINTS = 3  # fewer: the route counts as not drawn
MAX_WAYPOINTS = 12
MAX_SIMULATOR_ROUTE_POINTS = 2000  # the simulator's own route, 1 mm apart (hardware/sim/anatomy/route.py)
DEFAULT_FIELD_OF_VIEW_MM = 150.0  # the simulator's frame width at the isocentre (hardware/sim/fluoro/projection.py)
ORIGINS = ("operator", "simulator", "file")  # who drew the marks: the UI says which


class RoadmapError(ValueError):
    """A roadmap file or edit that cannot be used; the message names the file, view and field."""


@dataclass(frozen=True)
class ViewMarks:
    """One view's marks, in the pixels of a frame of `frame_size_px`."""

    frame_size_px: tuple[int, int]  # (W, H)
    target_px: tuple[float, float] | None = None
    route_px: tuple[tuple[float, float], ...] = ()  # access end first
    field_of_view_mm: float = DEFAULT_FIELD_OF_VIEW_MM

    def scaled_to(self, frame_size_px: tuple[int, int]) -> ViewMarks:
        """The same marks on a frame of another size (a 1024 capture shown or fed at 256, say)."""
        w, h = (int(v) for v in frame_size_px)
        if (w, h) == tuple(self.frame_size_px):
            return self
        sx, sy = w / self.frame_size_px[0], h / self.frame_size_px[1]
        target = None if self.target_px is None else (self.target_px[0] * sx, self.target_px[1] * sy)
        return replace(self, frame_size_px=(w, h), target_px=target,
                       route_px=tuple((x * sx, y * sy) for x, y in self.route_px))

    @property
    def pixel_mm(self) -> float:
        return self.field_of_view_mm / float(self.frame_size_px[0])


@dataclass(frozen=True)
class Roadmap:
    views: dict[str, ViewMarks] = field(default_factory=dict)
    origin: str = "operator"

    # ------------------------------------------------------------------------------------------- edits
    def as_operator(self) -> Roadmap:
        """These marks as the operator's own: the simulator's dense routes become MAX_WAYPOINTS waypoints along
        their visible part (the simulator's access end lies below the frame)."""
        if self.origin != "simulator":
            return self
        return Roadmap({v: replace(m, route_px=_waypoints_along(visible_part(m.route_px, m.frame_size_px)))
                        for v, m in self.views.items()}, "operator")

    def _view(self, view: str, frame_size_px: tuple[int, int] | None) -> ViewMarks:
        marks = self.as_operator().views.get(view)
        if marks is None:
            if frame_size_px is None:
                raise RoadmapError(f"view {view!r}: nothing marked yet and no frame size given")
            return ViewMarks((int(frame_size_px[0]), int(frame_size_px[1])))
        return marks if frame_size_px is None else marks.scaled_to(frame_size_px)

    def _with(self, view: str, marks: ViewMarks) -> Roadmap:
        """Any edit makes the marks the operator's."""
        return Roadmap({**self.as_operator().views, view: marks}, "operator")

    def with_target(self, view: str, xy_px, frame_size_px=None) -> Roadmap:
        return self._with(view, replace(self._view(view, frame_size_px), target_px=_point(xy_px, view, "target_px")))

    def with_waypoint(self, view: str, xy_px, frame_size_px=None) -> Roadmap:
        """A waypoint added at the route's end (the operator clicks from the access toward the target)."""
        marks = self._view(view, frame_size_px)
        if len(marks.route_px) >= MAX_WAYPOINTS:
            raise RoadmapError(f"view {view!r}: the route already has {MAX_WAYPOINTS} waypoints (the most)")
        return self._with(view, replace(marks, route_px=(*marks.route_px, _point(xy_px, view, "route_px"))))

    def with_waypoint_moved(self, view: str, index: int, xy_px, frame_size_px=None) -> Roadmap:
        marks = self._view(view, frame_size_px)
        route = list(marks.route_px)
        route[_index(route, index, view)] = _point(xy_px, view, "route_px")
        return self._with(view, replace(marks, route_px=tuple(route)))

    def without_waypoint(self, view: str, index: int) -> Roadmap:
        marks = self._view(view, None)
        route = list(marks.route_px)
        del route[_index(route, index, view)]
        return self._with(view, replace(marks, route_px=tuple(route)))

    def with_views(self, frame_sizes_px: dict[str, tuple[int, int]]) -> Roadmap:
        """Every view of `frame_sizes_px` present (an empty entry for a view not marked yet)."""
        views = {v: ViewMarks((int(size[0]), int(size[1]))) for v, size in frame_sizes_px.items()}
        return replace(self, views={**views, **self.views})

    def cleared(self, view: str | None = None) -> Roadmap:
        """No marks in `view` (every view when None)."""
        if view is None:
            return Roadmap({}, "operator")
        views = dict(self.views)
        if view in views:
            views[view] = ViewMarks(views[view].frame_size_px, field_of_view_mm=views[view].field_of_view_mm)
        return Roadmap(views, "operator")

    def nearest_waypoint(self, view: str, xy_px, radius_px: float) -> int | None:
        """Index of the waypoint within `radius_px` of `xy_px` (the nearest, as the operator's), or None."""
        marks = self.as_operator().views.get(view)
        if marks is None or not marks.route_px:
            return None
        d = np.hypot(*(np.asarray(marks.route_px, float) - np.asarray(xy_px, float)).T)  # (R,)
        i = int(np.argmin(d))
        return i if d[i] <= radius_px else None

    # -------------------------------------------------------------------------------------- for policy
    def why_incomplete(self, views, *, needs_route: bool = True) -> str | None:
        """Why these marks cannot drive a policy in `views` (what is missing, by view), or None."""
        no_target = [v for v in views if v not in self.views or self.views[v].target_px is None]
        if no_target:
            return f"target site not marked in plane(s) {no_target}"
        short = [v for v in views if len(self.views[v].route_px) < MIN_WAYPOINTS]
        if needs_route and short:
            return f"planned route not drawn in plane(s) {short} (at least {MIN_WAYPOINTS} waypoints)"
        return None

    def mismatch(self, frame_sizes_px: dict[str, tuple[int, int]], where: str = "marks") -> str | None:
        """Why these marks do not fit frames of these sizes (a view the source lacks or lacks marks for, or a
        frame of another shape), or None. A frame of the same shape at another size is fine (rescaled)."""
        missing = sorted(set(frame_sizes_px) - set(self.views))
        if missing:
            return f"{where}: no view {missing[0]!r} (the source's planes: {sorted(frame_sizes_px)})"
        extra = sorted(set(self.views) - set(frame_sizes_px))
        if extra:
            return f"{where}: view {extra[0]!r} is not a plane of the source ({sorted(frame_sizes_px)})"
        for view, (w, h) in frame_sizes_px.items():
            mw, mh = self.views[view].frame_size_px
            if abs(mw / mh - w / h) > 0.01 * (w / h):
                return f"{where}: views.{view}.frame_size_px {mw}x{mh} does not fit the source's {w}x{h} frames"
        return None

    def policy_marks(self, frame_sizes_px: dict[str, tuple[int, int]], spacing_mm: float = 1.0):
        """(target_px, route_px) per view on frames of these sizes, as the policy reads them: each route a dense
        polyline along the clicked straight segments, every view with the same number of points spread evenly
        along its own length (the k-th point of each view at the same fraction of the route), as many as the
        route's length in mm (route_length_mm) over `spacing_mm`; a view with fewer than MIN_WAYPOINTS has no
        route. The simulator's own routes go as they are (already dense and index-aligned: the same 3-D point at
        the same index). Views without marks are left out."""
        scaled = {v: self.views[v].scaled_to(size) for v, size in frame_sizes_px.items() if v in self.views}
        targets = {v: np.asarray(m.target_px, float) for v, m in scaled.items() if m.target_px is not None}
        drawn = {v: m for v, m in scaled.items() if len(m.route_px) >= MIN_WAYPOINTS}
        if not drawn:
            return targets, {}
        if self.origin == "simulator":
            return targets, {v: np.asarray(m.route_px, float) for v, m in drawn.items()}
        length_mm = route_length_mm(drawn)
        count = max(2, int(math.ceil(length_mm / spacing_mm)) + 1)
        return targets, {v: resample_even(m.route_px, count) for v, m in drawn.items()}

    # ------------------------------------------------------------------------------------------- JSON
    def to_json(self) -> dict:
        return {"format": ROADMAP_FORMAT, "origin": self.origin, "views": {
            v: {"frame_size_px": list(m.frame_size_px),
                "target_px": None if m.target_px is None else [float(c) for c in m.target_px],
                "route_px": [[float(x), float(y)] for x, y in m.route_px],
                "field_of_view_mm": float(m.field_of_view_mm)} for v, m in self.views.items()}}

    @staticmethod
    def from_json(data, where: str = "roadmap") -> Roadmap:
        if not isinstance(data, dict):
            raise RoadmapError(f"{where}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != ROADMAP_FORMAT:
            raise RoadmapError(f"{where}: field 'format' must be {ROADMAP_FORMAT!r}, got {data.get('format')!r}")
        origin = data.get("origin", "file")
        if origin not in ORIGINS:
            raise RoadmapError(f"{where}: field 'origin' must be one of {ORIGINS}, got {origin!r}")
        views = data.get("views")
        if not isinstance(views, dict) or not views:
            raise RoadmapError(f"{where}: field 'views' must be an object with one entry per view")
        simulator = origin == "simulator"  # its route is dense and starts off the frame (the access)
        return Roadmap({str(v): _view_from_json(m, f"{where}: views.{v}", simulator) for v, m in views.items()},
                       origin)

    def save(self, path: Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        tmp.replace(path)  # never half a file

    @staticmethod
    def load(path: Path) -> Roadmap:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as error:
            raise RoadmapError(f"{path}: cannot read: {error.strerror or error}") from error
        except json.JSONDecodeError as error:
            raise RoadmapError(f"{path}: not JSON: {error}") from error
        return Roadmap.from_json(data, str(path))


def frame_sizes_px(images: dict) -> dict[str, tuple[int, int]]:
    """view -> (W, H) of a frame's images (view -> (H, W) array), the sizes marks are kept and read at."""
    return {view: (int(image.shape[1]), int(image.shape[0])) for view, image in images.items()}


def route_length_mm(views: dict[str, ViewMarks], samples: int = 200) -> float:
    """The drawn route's length in mm. With both the AP and the lateral plane drawn, from the two together: they
    share the patient's head-foot axis (image y), AP shows left-right and LAT front-back, so points at the same
    fraction of each plane's route give the 3-D steps. Else the longest plane's own (a projection: shorter)."""
    if {"ap", "lat"} <= set(views):
        ap = np.diff(resample_even(views["ap"].route_px, samples) * views["ap"].pixel_mm, axis=0)  # (samples-1, 2)
        lat = np.diff(resample_even(views["lat"].route_px, samples) * views["lat"].pixel_mm, axis=0)
        return float(np.sqrt(ap[:, 0] ** 2 + lat[:, 0] ** 2 + (0.5 * (ap[:, 1] + lat[:, 1])) ** 2).sum())
    return max(arc_lengths(m.route_px)[-1] * m.pixel_mm for m in views.values())


def _point(xy, view: str, name: str) -> tuple[float, float]:
    try:
        x, y = (float(c) for c in xy)
    except (TypeError, ValueError) as error:
        raise RoadmapError(f"view {view!r}: {name} must be [x, y], got {xy!r}") from error
    if not (math.isfinite(x) and math.isfinite(y)):
        raise RoadmapError(f"view {view!r}: {name} must be finite, got {xy!r}")
    return x, y


def _index(route: list, index: int, view: str) -> int:
    if not -len(route) <= int(index) < len(route):
        raise RoadmapError(f"view {view!r}: no waypoint {index} (the route has {len(route)})")
    return int(index) % len(route)


def _view_from_json(m, where: str, simulator: bool) -> ViewMarks:
    if not isinstance(m, dict):
        raise RoadmapError(f"{where}: expected an object")
    size = m.get("frame_size_px")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise RoadmapError(f"{where}.frame_size_px: expected [width, height] in pixels, got {size!r}")
    w, h = size
    target = m.get("target_px")
    if target is not None:
        target = _point(target, where, "target_px")
        _inside(target, w, h, f"{where}.target_px")
    route = m.get("route_px", [])
    most = MAX_SIMULATOR_ROUTE_POINTS if simulator else MAX_WAYPOINTS
    if not isinstance(route, list) or len(route) > most:
        raise RoadmapError(f"{where}.route_px: expected a list of at most {most} [x, y] waypoints")
    points = []
    for i, p in enumerate(route):
        point = _point(p, where, f"route_px[{i}]")
        if not simulator:
            _inside(point, w, h, f"{where}.route_px[{i}]")
        points.append(point)
    fov = m.get("field_of_view_mm", DEFAULT_FIELD_OF_VIEW_MM)
    if not isinstance(fov, (int, float)) or not 1.0 <= float(fov) <= 1000.0:
        raise RoadmapError(f"{where}.field_of_view_mm: expected millimetres within 1..1000, got {fov!r}")
    return ViewMarks((w, h), target, tuple(points), float(fov))


def _inside(point, w: int, h: int, where: str) -> None:
    x, y = point
    if not (0.0 <= x <= w and 0.0 <= y <= h):
        raise RoadmapError(f"{where}: {list(point)} lies outside the {w}x{h} frame")


def visible_part(route_px, frame_size_px) -> np.ndarray:
    """(R', 2) the part of a route (access end first) from where it last enters the frame to its end; (0, 2)
    when its end is out of view."""
    points = np.asarray(route_px, float).reshape(-1, 2)
    return cut_polyline_to_image(points[::-1], tuple(frame_size_px))[::-1]


def _waypoints_along(route_px) -> tuple[tuple[float, float], ...]:
    if len(route_px) <= MAX_WAYPOINTS:
        return tuple((float(x), float(y)) for x, y in route_px)
    return tuple((float(x), float(y)) for x, y in resample_even(route_px, MAX_WAYPOINTS))


def roadmap_from_simulator(target_px: dict, route_px: dict, frame_sizes_px: dict) -> Roadmap:
    """The simulator's own target site and planned route (exact, dense), loaded as if an operator had drawn them
    (origin "simulator", which the console labels as such; the first edit turns the route into waypoints)."""
    views = {}
    for view, size in frame_sizes_px.items():
        target = target_px.get(view)
        route = route_px.get(view)
        points = () if route is None or len(route) < 2 else tuple((float(x), float(y)) for x, y in route)
        views[view] = ViewMarks((int(size[0]), int(size[1])),
                                None if target is None else (float(target[0]), float(target[1])), points)
    return Roadmap(views, "simulator")
