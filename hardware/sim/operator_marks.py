"""A seeded model of an operator marking the roadmap: each view clicked on its own from what the simulator knows
exactly (the target site and the planned route, hardware/sim/env.py), with the errors a person makes.

`navigate --marks operator` drives the policy from these marks instead of the simulator's exact ones, which is
what the console's operator gives it: a few waypoints joined by straight segments, clicked a few pixels off, the
target clicked near the site rather than on it, and nothing tying a point of one view to a point of the other.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from common.polyline import points_at_fractions
from common.roadmap import MAX_WAYPOINTS, MIN_WAYPOINTS, Roadmap, ViewMarks, frame_sizes_px, visible_part

MARKS_SEED_TAG = 0x0FE7  # keeps the marks' random stream apart from the environment's (seed, 0xE17)


@dataclass(frozen=True)
class OperatorModel:
    """How an operator clicks; fractions are of the frame width, so errors scale with the frame."""

    min_waypoints: int = 4  # waypoints per view drawn uniformly in [min, max], each view on its own
    max_waypoints: int = 8
    spacing_jitter: float = 0.3  # interior waypoints move by up to this share of their even arc-length spacing
    click_sigma: float = 0.008  # every click's Gaussian error per axis: about 2 px at 256, 8 px at 1024
    target_offset: tuple[float, float] = (0.01, 0.03)  # target clicked this far off the site, random direction

    def __post_init__(self) -> None:
        if not MIN_WAYPOINTS <= self.min_waypoints <= self.max_waypoints <= MAX_WAYPOINTS:
            raise ValueError(f"OperatorModel: need {MIN_WAYPOINTS} <= min_waypoints <= max_waypoints <= "
                             f"{MAX_WAYPOINTS}, got {self.min_waypoints}, {self.max_waypoints}")
        if not 0.0 <= self.spacing_jitter < 0.5:  # below half the spacing the waypoints keep their order
            raise ValueError(f"OperatorModel.spacing_jitter must be in [0, 0.5), got {self.spacing_jitter}")
        low, high = self.target_offset
        if self.click_sigma < 0 or not 0.0 <= low <= high:
            raise ValueError("OperatorModel: need click_sigma >= 0 and 0 <= target_offset[0] <= target_offset[1]")


def simulated_operator_roadmap(target_px: dict, route_px: dict, frame_sizes_px: dict, rng: np.random.Generator,
                               model: OperatorModel = OperatorModel(), *, target_only: bool = False) -> Roadmap:
    """The roadmap an operator following `model` would click on frames of `frame_sizes_px` (view -> (W, H)),
    given the exact `target_px` (view -> (2,)) and dense `route_px` (view -> (R, 2), access end first). The
    route's waypoints go along its visible part (a click off the frame cannot be made). `target_only`: the
    target sites alone, no route drawn."""
    views = {}
    for view, size in frame_sizes_px.items():
        w, h = int(size[0]), int(size[1])
        target = None
        if view in target_px:
            angle = rng.uniform(0.0, 2.0 * np.pi)
            offset = rng.uniform(*model.target_offset) * w * np.array([np.cos(angle), np.sin(angle)])
            target = _click(np.asarray(target_px[view], float) + offset, w, h, rng, model)[0]
        route = ()
        route_of_view = route_px.get(view)
        visible = np.zeros((0, 2)) if route_of_view is None else visible_part(route_of_view, (w, h))
        if not target_only and len(visible) >= 2:
            route = tuple(_click(_waypoints(visible, rng, model), w, h, rng, model))
        views[view] = ViewMarks((w, h), target, route)
    return Roadmap(views, "operator")


def _waypoints(route: np.ndarray, rng: np.random.Generator, model: OperatorModel) -> np.ndarray:
    """(n, 2) points on `route`: its two ends and n - 2 at jittered, evenly spaced fractions of its length
    (in this view's pixels: the operator sees only the projection)."""
    n = int(rng.integers(model.min_waypoints, model.max_waypoints + 1))
    spacing = 1.0 / (n - 1)
    fractions = np.arange(n) * spacing
    fractions[1:-1] += rng.uniform(-model.spacing_jitter, model.spacing_jitter, n - 2) * spacing
    return points_at_fractions(route, fractions)


def _click(points, w: int, h: int, rng: np.random.Generator, model: OperatorModel) -> list[tuple[float, float]]:
    """Each of (n, 2) `points` as clicked: Gaussian error, inside the frame."""
    points = np.asarray(points, float).reshape(-1, 2)
    clicked = points + rng.normal(0.0, model.click_sigma * w, points.shape)
    clicked = np.clip(clicked, 0.0, [w, h])
    return [(float(x), float(y)) for x, y in clicked]


class OperatorMarks:
    """Observation filter for one trial: the simulator's exact target and route replaced by an operator's marks,
    drawn once from the first observation it sees (reproducibly from `seed`, the trial's anatomy seed)."""

    def __init__(self, seed: int, model: OperatorModel = OperatorModel(), *, target_only: bool = False) -> None:
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), MARKS_SEED_TAG]))
        self.model = model
        self.target_only = target_only
        self.roadmap: Roadmap | None = None
        self._marks: tuple[dict, dict] | None = None  # frame sizes stay the same within a trial

    def __call__(self, obs):
        if self.roadmap is None:
            sizes = frame_sizes_px(obs.images)
            self.roadmap = simulated_operator_roadmap(obs.target_px, obs.route_px, sizes, self.rng, self.model,
                                                      target_only=self.target_only)
            self._marks = self.roadmap.policy_marks(sizes)
        target_px, route_px = self._marks
        return replace(obs, target_px=target_px, route_px=route_px)


def operator_roadmap_for(seed: int, target: str, model: OperatorModel = OperatorModel()) -> Roadmap:
    """The marks the simulated operator clicks on the console's simulator frames of anatomy `seed` (the
    console's `--marks operator` world: the tests and tools.check_procedure play the operator with it)."""
    from hardware.sim.env import EnvConfig, NavigationEnv

    env = NavigationEnv(EnvConfig(render=False))
    obs = env.reset(seed=seed, target=target)
    size = int(env.config.image_size_px)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), MARKS_SEED_TAG]))
    return simulated_operator_roadmap(obs.target_px, obs.route_px, {v: (size, size) for v in obs.target_px}, rng,
                                      model)


def with_operator_marks(records: list, frame_sizes_px, copies: int = 1, model: OperatorModel = OperatorModel()) -> list:
    """Each demonstration episode (model.policy.episodes.EpisodeRecord) again `copies` times, its target site and
    route replaced by what the simulated operator clicks (seeded by the episode's anatomy seed and the copy), as
    the policy reads them (Roadmap.policy_marks): a policy trained on them learns to act on an operator's marks.
    `frame_sizes_px(record)` -> view -> (W, H). An episode without a route, or whose route ends out of view in a
    plane, gets no copy."""
    out = []
    for record in records:
        if record.route_px is None:
            continue
        sizes = frame_sizes_px(record)
        for copy in range(copies):
            rng = np.random.default_rng(np.random.SeedSequence([int(record.seed or 0), MARKS_SEED_TAG, copy + 1]))
            roadmap = simulated_operator_roadmap(record.target_px, record.route_px, sizes, rng, model)
            target_px, route_px = roadmap.policy_marks(sizes)
            if set(route_px) == set(sizes) and set(target_px) == set(sizes):
                out.append(replace(record, target_px=target_px, route_px=route_px,
                                   source=f"{record.source}+operator"))
    return out
