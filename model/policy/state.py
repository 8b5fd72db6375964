"""`PolicyStateBuilder`: one episode's stream of observations -> the spline policy's input vectors.

The same code builds the state for training (over recorded demonstrations) and at test time (in the loop),
so inputs match.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
from model.policy.config import INSERTED_SCALE_MM, PROGRESS_DEEPER_MM, PROGRESS_WINDOW_STEPS, PolicyConfig
from model.policy.features import ViewState, encode_view, route_features


@dataclass
class PolicyStateBuilder:
    """Turns one episode's stream of observations into policy inputs, keeping the short history.

    Call `reset()` at the start of an episode, then `build(...)` once per control step, in order.
    The executed move of the previous step is read off the robot's encoders (change of inserted length
    and rotation), so it is the same whether the move came from the expert, noise or the policy.
    """

    config: PolicyConfig
    _moves: deque = field(init=False)
    _tip_deltas: deque = field(init=False)
    _last_tips: np.ndarray | None = field(init=False, default=None)
    _last_robot: tuple[float, float] | None = field(init=False, default=None)
    _last_valid: list | None = field(init=False, default=None)
    _recent_moves: deque = field(init=False)
    _deepest_mm: float = field(init=False, default=-math.inf)
    _steps_since_deeper: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        k = self.config.history
        n = len(self.config.views)
        self._moves = deque([np.zeros(2, np.float32)] * k, maxlen=max(k, 1))
        self._tip_deltas = deque([np.zeros(2 * n, np.float32)] * k, maxlen=max(k, 1))
        self._last_tips = None
        self._last_robot = None
        self._last_valid = None
        self._recent_moves = deque(maxlen=PROGRESS_WINDOW_STEPS)
        self._deepest_mm = -math.inf
        self._steps_since_deeper = 0

    def observe_robot(self, inserted_mm: float, rotation_deg: float, tips: np.ndarray | None = None) -> None:
        """Advance the history by one control step. `build` calls it; call it alone for steps whose frames
        are skipped (training on a subsample of frames; only without `tip_history`)."""
        move = None
        if self._last_robot is not None:  # the executed move since the last step, in action units
            move = np.array([(inserted_mm - self._last_robot[0]) / MAX_ADVANCE_MM_PER_STEP,
                             (rotation_deg - self._last_robot[1]) / MAX_ROTATE_DEG_PER_STEP])
        if self.config.progress_features:
            self._observe_progress(inserted_mm, move)
        if self.config.history and move is not None:
            self._moves.append(np.clip(move.astype(np.float32), -3.0, 3.0))
            if tips is not None and self._last_tips is not None:
                self._tip_deltas.append(np.clip((tips - self._last_tips) * 10.0, -3.0, 3.0).astype(np.float32))
        if tips is not None:
            self._last_tips = tips
        self._last_robot = (float(inserted_mm), float(rotation_deg))

    def _observe_progress(self, inserted_mm: float, move: np.ndarray | None) -> None:
        if move is not None:
            self._recent_moves.append(move)
        if inserted_mm > self._deepest_mm + PROGRESS_DEEPER_MM:
            self._deepest_mm = float(inserted_mm)
            self._steps_since_deeper = 0
        else:
            self._steps_since_deeper += 1

    def progress_vector(self) -> np.ndarray:
        """(4,) from the encoders: how far the wire is pulled back from its deepest insertion (per 50 mm), steps
        since it last got 1 mm deeper (per 50, capped at 3), and the mean executed move (translation, rotation)
        over the last PROGRESS_WINDOW_STEPS steps. They tell a wire dithering at an ostium it cannot enter
        (the expert then pulls back and re-approaches) from one that has just arrived there."""
        mean_move = np.mean(self._recent_moves, axis=0) if self._recent_moves else np.zeros(2)
        pulled_back = self._deepest_mm - self._last_robot[0] if self._last_robot is not None else 0.0
        return np.array([pulled_back / 50.0, min(self._steps_since_deeper / 50.0, 3.0),
                         *np.clip(mean_move, -3.0, 3.0)], np.float32)

    def build(
        self, views: list[ViewState], target: str, inserted_mm: float, rotation_deg: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns (compact (compact_dim,), pooled (pooled_total,)) float32 for this step."""
        cfg = self.config
        if len(views) != len(cfg.views):
            raise ValueError(f"policy expects {len(cfg.views)} views {cfg.views}, got {len(views)}")
        if target not in cfg.targets:
            raise ValueError(f"unknown target {target!r}; this policy knows {list(cfg.targets)}")
        # An invalid prediction (the shape model found no wire) falls back to the last valid one of that view.
        if self._last_valid is None:
            self._last_valid = list(views)
        views = [v if v.valid or self._last_valid[i] is None else _as_stale(self._last_valid[i], v)
                 for i, v in enumerate(views)]
        self._last_valid = [v if v.valid else self._last_valid[i] for i, v in enumerate(views)]

        tips = np.concatenate(
            [(np.asarray(v.curve_px[0], np.float64) / max(v.image_size_px)) * 2.0 for v in views]
        )
        self.observe_robot(inserted_mm, rotation_deg, tips)

        one_hot = np.zeros(len(cfg.targets), np.float32)
        one_hot[cfg.targets.index(target)] = 1.0
        rot = math.radians(rotation_deg)
        parts = [encode_view(v, cfg) for v in views]
        if cfg.route_features:
            parts.append(route_features(views, cfg))
        if cfg.progress_features:
            parts.append(self.progress_vector())
        parts.append(one_hot)
        parts.append(np.array([math.sin(rot), math.cos(rot), inserted_mm / INSERTED_SCALE_MM], np.float32))
        if cfg.history:
            parts.extend(list(self._moves))
            if cfg.tip_history:
                parts.extend(list(self._tip_deltas))
        compact = np.concatenate(parts).astype(np.float32)
        assert compact.shape == (cfg.compact_dim,), (compact.shape, cfg.compact_dim)
        if cfg.pooled_dim:
            pooled = []
            for v in views:
                if v.pooled is None:
                    pooled.append(np.zeros(cfg.pooled_dim, np.float32))
                elif v.pooled.shape != (cfg.pooled_dim,):
                    raise ValueError(f"pooled features have length {v.pooled.shape[0]}, policy expects {cfg.pooled_dim}")
                else:
                    pooled.append(v.pooled.astype(np.float32))
            pooled_vec = np.concatenate(pooled)
        else:
            pooled_vec = np.zeros(0, np.float32)
        return compact, pooled_vec


def _as_stale(last: ViewState, now: ViewState) -> ViewState:
    """The last valid view state, marked invalid, with the current target and pooled features."""
    return ViewState(last.curve_px, now.image_size_px, now.target_px, now.eos_confidence, False,
                     now.pooled if now.pooled is not None else last.pooled, now.route_px)
