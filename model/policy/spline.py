"""Behaviour-cloning navigation policy on the compact SplineFormer state (docs/design.md).

The state of one control step is built from what the console really has: per view (AP and lateral) the
*predicted* guidewire spline (its curve sampled from the tip, the tip, the shape model's EOS confidence),
the pooled encoder features, the target site marked on the roadmap (pixels in each view), the chosen target,
the robot's own encoders (inserted length, rotation) and a short history (the last few executed moves and
tip displacements). `PolicyStateBuilder` turns a stream of those into fixed-size vectors, in exactly the
same way for training (over recorded demonstrations) and at test time (in the loop), so inputs match.

`PolicyNet` is an MLP on the normalised compact vector plus a small projection of the pooled features,
with an action head (model/policy/action_head.py: binned classification by default, or tanh regression) giving
`a in [-1,1]^2` (translation, rotation; hardware.robot units).
Checkpoints are `NAME.safetensors` (weights and normalisation) plus `NAME.json` (config and metadata).
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
from hardware.sim.anatomy.route import ROUTE_SPACING_MM

POLICY_KIND = "splineformer-policy"
VIEWS = ("ap", "lat")
INSERTED_SCALE_MM = 400.0  # inserted length is divided by this before entering the network
PROGRESS_WINDOW_STEPS = 20  # progress features: executed moves averaged over this many steps
PROGRESS_DEEPER_MM = 1.0  # progress features: the wire "got deeper" when it passes its deepest point by this


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of the policy's input and network. Validated on creation; stored in every checkpoint."""

    views: tuple[str, ...] = VIEWS  # planes read every step, in this order
    targets: tuple[str, ...] = ("bca", "lcca", "lsa")  # one-hot order of the chosen target
    tip_points: int = 10  # curve points sampled from the tip at fixed arc-length spacing (per view)
    tip_spacing: float = 0.02  # spacing of those points as a fraction of the image width
    body_points: int = 6  # points spread evenly over the whole predicted curve (per view)
    history: int = 6  # previous steps whose executed move (read off the encoders) is appended
    tip_history: bool = False  # also append the predicted tip displacement of those steps (needs every frame)
    angle_features: bool = True  # per view: tip/shaft/to-target directions and their signed angles
    route_features: bool = False  # where the tip is relative to the planned route (needs ViewState.route_px)
    route_lookahead_mm: tuple[float, ...] = (5.0, 10.0, 20.0, 40.0)  # route points this far past the nearest
    progress_features: bool = False  # how long since the wire last got deeper (robot encoders; see progress_vector)
    pooled_dim: int = 0  # length of the shape model's pooled features per view (0 = not used)
    pooled_proj: int = 32  # pooled features (all views) are projected to this many values
    hidden: int = 256  # width of the MLP layers
    layers: int = 3  # number of hidden layers
    dropout: float = 0.1  # dropout after each hidden layer (training only)
    head: str = "bins"  # "bins" (classification over action bins, commits to one mode) or "tanh" (regression)
    translation_bins: int = 5  # bins of the translation action (centres -1, -0.5, 0, 0.5, 1)
    rotation_bins: int = 9  # bins of the rotation action
    ensemble: int = 1  # networks trained apart whose action probabilities are averaged (combine_policies)
    stall_recovery_steps: int = 0  # run with model/policy/stall_recovery.py: this long standing still -> pull back (0: off)
    stall_reapproach: bool = False  # after the pull-back the rule also turns the bend and pushes past the stall
    stall_no_progress_steps: int = 0  # the rule also fires after this long without getting 1 mm deeper (0: off)

    # Fields that change how the policy is trained or run, not the state its network reads.
    RUN_FIELDS = ("dropout", "stall_recovery_steps", "stall_reapproach", "stall_no_progress_steps")

    def __post_init__(self) -> None:
        from model.policy.action_head import HEADS

        if self.head not in HEADS:
            raise ValueError(f"PolicyConfig.head must be one of {HEADS}, got {self.head!r}")
        if self.translation_bins < 2 or self.rotation_bins < 2:
            raise ValueError("PolicyConfig.translation_bins and rotation_bins must be >= 2")
        object.__setattr__(self, "views", tuple(self.views))
        object.__setattr__(self, "targets", tuple(self.targets))
        object.__setattr__(self, "route_lookahead_mm", tuple(float(d) for d in self.route_lookahead_mm))
        if any(d <= 0 for d in self.route_lookahead_mm):
            raise ValueError("PolicyConfig.route_lookahead_mm must be positive distances")
        if not self.views:
            raise ValueError("PolicyConfig.views must name at least one plane")
        if not self.targets:
            raise ValueError("PolicyConfig.targets must name at least one target")
        for name in ("tip_points", "body_points", "hidden", "layers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PolicyConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.history < 0 or self.pooled_dim < 0 or self.pooled_proj < 1:
            raise ValueError("PolicyConfig.history and pooled_dim must be >= 0, pooled_proj >= 1")
        if not 0.0 < self.tip_spacing < 0.5:
            raise ValueError(f"PolicyConfig.tip_spacing must be in (0, 0.5), got {self.tip_spacing}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PolicyConfig.dropout must be in [0, 1), got {self.dropout}")
        for name in ("stall_recovery_steps", "stall_no_progress_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"PolicyConfig.{name} must be >= 0, got {getattr(self, name)}")
        if int(self.ensemble) < 1:
            raise ValueError(f"PolicyConfig.ensemble must be >= 1, got {self.ensemble}")

    @property
    def per_view_dim(self) -> int:
        # tip (2) + tip points rel. tip (2*T) + body points (2*B) + target rel. tip (2) + target (2) + eos, valid
        # (+ angle features: tip dir (2), shaft dir (2), target dir (2), 3 x (cross, dot), target distance)
        return 2 + 2 * self.tip_points + 2 * self.body_points + 2 + 2 + 2 + (13 if self.angle_features else 0)

    @property
    def route_dim(self) -> int:
        # per view: offset of the tip from the nearest route point (2), route direction there (2), each
        # lookahead point relative to the tip (2 each); once: joint distance, progress share, remaining length
        if not self.route_features:
            return 0
        return len(self.views) * (4 + 2 * len(self.route_lookahead_mm)) + 3

    @property
    def progress_dim(self) -> int:
        return 4 if self.progress_features else 0

    @property
    def compact_dim(self) -> int:
        """Length of the compact state vector (everything except the pooled features)."""
        per_history = 2 + (2 * len(self.views) if self.tip_history else 0)  # move (+ tip displacement per view)
        return (
            len(self.views) * self.per_view_dim
            + self.route_dim
            + self.progress_dim
            + len(self.targets)
            + 3  # sin, cos of rotation; inserted length
            + self.history * per_history
        )

    @property
    def pooled_total(self) -> int:
        return self.pooled_dim * len(self.views)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(payload: dict) -> PolicyConfig:
        known = {f.name for f in fields(PolicyConfig)}
        unknown = set(payload) - known
        if unknown:
            raise ValueError(f"policy config has unknown fields {sorted(unknown)}")
        return PolicyConfig(**payload)


@dataclass(frozen=True)
class ViewState:
    """What the shape model (or, as a stand-in, the simulator's ground truth) says about one view."""

    curve_px: np.ndarray  # (S, 2) points along the wire, tip first, pixels
    image_size_px: tuple[int, int]  # (W, H)
    target_px: np.ndarray  # (2,) target site in this view, pixels
    eos_confidence: float = 1.0
    valid: bool = True
    pooled: np.ndarray | None = None  # (d,) pooled encoder features, None when unavailable
    route_px: np.ndarray | None = None  # (R, 2) planned route in this view (hardware/sim/anatomy/route.py), or None

    @staticmethod
    def from_prediction(prediction, image_size_px: tuple[int, int], target_px, route_px=None) -> ViewState:
        """From a model.shape.predictor.ShapePrediction (curve_px, tip_px, eos_confidence, valid, pooled_features)."""
        curve = np.asarray(prediction.curve_px, dtype=np.float64).reshape(-1, 2)
        tip = np.asarray(prediction.tip_px, dtype=np.float64).reshape(2)
        if curve.shape[0] == 0 or not np.all(np.isfinite(curve)):
            curve = tip[None, :]
        elif np.linalg.norm(curve[0] - tip) > np.linalg.norm(curve[-1] - tip):
            curve = curve[::-1]
        pooled = getattr(prediction, "pooled_features", None)
        return ViewState(
            curve_px=curve,
            image_size_px=(int(image_size_px[0]), int(image_size_px[1])),
            target_px=np.asarray(target_px, dtype=np.float64).reshape(2),
            eos_confidence=float(getattr(prediction, "eos_confidence", 1.0)),
            valid=bool(getattr(prediction, "valid", True)),
            pooled=None if pooled is None else np.asarray(pooled, dtype=np.float32).reshape(-1),
            route_px=None if route_px is None else np.asarray(route_px, dtype=np.float64).reshape(-1, 2),
        )


def resample_from_tip(curve_px: np.ndarray, spacing_px: float, count: int) -> np.ndarray:
    """`count` points at arc length 0, spacing, 2*spacing, ... from the tip; past the end the last point."""
    curve = np.asarray(curve_px, dtype=np.float64).reshape(-1, 2)
    if curve.shape[0] == 1:
        return np.repeat(curve, count, axis=0)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(np.arange(count) * spacing_px, cum[-1])
    return np.stack([np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])], axis=1)  # (count, 2)


def resample_even(curve_px: np.ndarray, count: int) -> np.ndarray:
    """`count` points spread evenly by arc length over the whole curve, tip first."""
    curve = np.asarray(curve_px, dtype=np.float64).reshape(-1, 2)
    if curve.shape[0] == 1:
        return np.repeat(curve, count, axis=0)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], count)
    return np.stack([np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])], axis=1)  # (count, 2)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.zeros(2)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def angle_features(near_px: np.ndarray, target_px: np.ndarray, scale_px: float) -> np.ndarray:
    """(13,) from the tip-sampled points (T, 2): directions of the tip (first segment), of the shaft (the
    farthest sampled segment) and from the tip to the target, the signed sine / cosine between each pair
    (tip-shaft = the bend as seen in this view; target-shaft; target-tip) and the tip-target distance."""
    tip = near_px[0]
    tip_dir = _unit(near_px[0] - near_px[1])
    k = len(near_px)
    shaft_dir = _unit(near_px[max(k - 3, 0)] - near_px[k - 1])
    if not shaft_dir.any():
        shaft_dir = tip_dir
    to_target = target_px - tip
    target_dir = _unit(to_target)
    return np.array([
        *tip_dir, *shaft_dir, *target_dir,
        _cross(shaft_dir, tip_dir), float(shaft_dir @ tip_dir),
        _cross(shaft_dir, target_dir), float(shaft_dir @ target_dir),
        _cross(tip_dir, target_dir), float(tip_dir @ target_dir),
        float(np.linalg.norm(to_target)) / scale_px * 2.0,
    ])


def encode_view(view: ViewState, config: PolicyConfig) -> np.ndarray:
    """(per_view_dim,) features of one view; positions in image-width units, centred on the image."""
    w, h = view.image_size_px
    scale = float(max(w, h))
    centre = np.array([w / 2.0, h / 2.0])
    curve = np.asarray(view.curve_px, dtype=np.float64).reshape(-1, 2)
    tip = curve[0]
    near = resample_from_tip(curve, config.tip_spacing * w, config.tip_points)  # (T, 2)
    body = resample_even(curve, config.body_points)  # (B, 2)
    target = np.asarray(view.target_px, dtype=np.float64).reshape(2)
    parts = [
        (tip - centre) / scale * 2.0,
        ((near - tip) / (config.tip_spacing * w * config.tip_points)).reshape(-1),
        ((body - centre) / scale * 2.0).reshape(-1),
        (target - tip) / scale * 2.0,
        (target - centre) / scale * 2.0,
        [float(view.eos_confidence), 1.0 if view.valid else 0.0],
    ]
    if config.angle_features:
        parts.append(angle_features(near, target, scale))
    return np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts]).astype(np.float32)


def route_features(views: list[ViewState], config: PolicyConfig,
                   spacing_mm: float = ROUTE_SPACING_MM) -> np.ndarray:
    """(route_dim,) where the tip is relative to the planned route. The route's projections are index-aligned
    across views (the same 3-D point at the same index), so the nearest route point is found in all views at
    once: a tip that looks on the route in one plane but lies off it in the other (dropped into a side branch
    seen end-on) is off the route."""
    routes, tips, scales = [], [], []
    for view in views:
        if view.route_px is None or len(view.route_px) < 2:
            raise ValueError("this policy needs the planned route (route_px) in every view")
        routes.append(np.asarray(view.route_px, np.float64).reshape(-1, 2))
        tips.append(np.asarray(view.curve_px[0], np.float64))
        scales.append(float(max(view.image_size_px)))
    n = min(len(r) for r in routes)
    d2 = sum(((r[:n] - t) / s) ** 2 for r, t, s in zip(routes, tips, scales, strict=True)).sum(axis=1)  # (n,)
    i = int(np.argmin(d2))
    parts = []
    for route, tip, scale in zip(routes, tips, scales, strict=True):
        parts.append((tip - route[i]) / scale * 2.0)
        ahead = route[min(i + 2, n - 1)] - route[max(i - 2, 0)]
        parts.append(_unit(ahead))
        for d in config.route_lookahead_mm:
            j = min(i + int(round(d / spacing_mm)), n - 1)
            parts.append((route[j] - tip) / scale * 2.0)
    parts.append([math.sqrt(float(d2[i])) * 2.0, i / max(n - 1, 1), (n - 1 - i) * spacing_mm / 100.0])
    return np.concatenate([np.asarray(p, np.float64).reshape(-1) for p in parts]).astype(np.float32)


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


# ----------------------------------------------------------------------------------------------- network


def _torch():
    import torch

    return torch


def build_network(config: PolicyConfig):
    """The policy network: normalise -> MLP -> action head. Normalisation statistics are buffers (saved with it)."""
    from model.policy.action_head import decode, output_size
    from model.policy.action_head import loss as head_loss

    torch = _torch()
    nn = torch.nn

    class PolicyNet(nn.Module):
        def __init__(self, cfg: PolicyConfig) -> None:
            super().__init__()
            self.config = cfg
            self.register_buffer("compact_mean", torch.zeros(cfg.compact_dim))
            self.register_buffer("compact_std", torch.ones(cfg.compact_dim))
            width_in = cfg.compact_dim
            if cfg.pooled_dim:
                self.register_buffer("pooled_mean", torch.zeros(cfg.pooled_total))
                self.register_buffer("pooled_std", torch.ones(cfg.pooled_total))
                self.pooled = nn.Sequential(nn.Linear(cfg.pooled_total, cfg.pooled_proj), nn.Tanh())
                width_in += cfg.pooled_proj
            layers: list = []
            for i in range(cfg.layers):
                layers += [nn.Linear(width_in if i == 0 else cfg.hidden, cfg.hidden), nn.GELU(),
                           nn.Dropout(cfg.dropout)]
            self.mlp = nn.Sequential(*layers)
            self.head = nn.Linear(cfg.hidden, output_size(cfg.head, cfg.translation_bins, cfg.rotation_bins))

        def forward(self, compact, pooled=None):  # compact (B, C), pooled (B, P) -> raw head output (B, O)
            x = (compact - self.compact_mean) / self.compact_std
            if self.config.pooled_dim:
                if pooled is None:
                    raise ValueError("this policy needs pooled features")
                p = (pooled - self.pooled_mean) / self.pooled_std
                x = torch.cat([x, self.pooled(p)], dim=1)
            return self.head(self.mlp(x))

        def actions(self, compact, pooled=None):  # -> (B, 2) in [-1, 1]
            cfg = self.config
            return decode(self.forward(compact, pooled), cfg.head, cfg.translation_bins, cfg.rotation_bins)

        def loss(self, raw, targets, rotation_weight: float = 1.0):
            cfg = self.config
            return head_loss(raw, targets, cfg.head, cfg.translation_bins, cfg.rotation_bins, rotation_weight)

        def set_normalisation(self, compact: np.ndarray, pooled: np.ndarray | None = None) -> None:
            """Set input statistics from training inputs compact (N, C), pooled (N, P)."""
            self.compact_mean.copy_(torch.as_tensor(compact.mean(0), dtype=torch.float32))
            self.compact_std.copy_(torch.as_tensor(compact.std(0) + 1e-3, dtype=torch.float32))
            if self.config.pooled_dim and pooled is not None:
                self.pooled_mean.copy_(torch.as_tensor(pooled.mean(0), dtype=torch.float32))
                self.pooled_std.copy_(torch.as_tensor(pooled.std(0) + 1e-3, dtype=torch.float32))

    class EnsembleNet(nn.Module):
        """Members trained apart on the same inputs; the action comes from their averaged probabilities
        (bins: the mean of each member's softmax; tanh: the mean action). Each member keeps its own input
        normalisation. Trained member by member (train-policy), joined with `combine_policies`."""

        def __init__(self, cfg: PolicyConfig) -> None:
            super().__init__()
            self.config = cfg
            member = replace(cfg, ensemble=1)
            self.members = nn.ModuleList([PolicyNet(member) for _ in range(cfg.ensemble)])

        def forward(self, compact, pooled=None):  # -> (B, O) raw output that decodes to the averaged action
            raws = torch.stack([m(compact, pooled) for m in self.members])  # (M, B, O)
            cfg = self.config
            if cfg.head == "tanh":
                return torch.atanh(torch.tanh(raws).mean(0).clamp(-1 + 1e-6, 1 - 1e-6))
            t = cfg.translation_bins
            log_p = torch.cat([torch.log_softmax(raws[..., :t], -1), torch.log_softmax(raws[..., t:], -1)], -1)
            return torch.logsumexp(log_p, 0) - math.log(len(self.members))  # log of the mean probabilities

        def actions(self, compact, pooled=None):  # -> (B, 2) in [-1, 1]
            cfg = self.config
            return decode(self.forward(compact, pooled), cfg.head, cfg.translation_bins, cfg.rotation_bins)

        def loss(self, raw, targets, rotation_weight: float = 1.0):
            raise ValueError("an ensemble policy is not trained as a whole: train its members, then combine them")

        def set_normalisation(self, compact: np.ndarray, pooled: np.ndarray | None = None) -> None:
            raise ValueError("an ensemble policy keeps its members' normalisation")

    return EnsembleNet(config) if config.ensemble > 1 else PolicyNet(config)


# -------------------------------------------------------------------------------------------- checkpoints


def checkpoint_paths(path: Path) -> tuple[Path, Path]:
    """`run/policy` or `run/policy.safetensors` or `run/policy.json` -> (weights, config) paths."""
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    return path.with_suffix(".safetensors"), path.with_suffix(".json")


def save_checkpoint(path: Path, network, *, kind: str, config_json: dict, meta: dict | None = None) -> Path:
    """Write weights (safetensors) and `{kind, config, meta}` (JSON) side by side; returns the weights path."""
    from safetensors.torch import save_file

    weights, config_path = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    tmp = weights.with_suffix(".safetensors.tmp")
    save_file(state, str(tmp))
    tmp.replace(weights)
    payload = {"kind": kind, "config": config_json, "meta": meta or {}}
    config_path.write_text(json.dumps(payload, indent=2, default=_json_default))
    return weights


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def read_checkpoint_json(path: Path, expected_kind: str) -> tuple[dict, dict, Path]:
    """(config dict, meta dict, weights path) of a checkpoint, with clear errors for what is wrong."""
    weights, config_path = checkpoint_paths(path)
    if not config_path.exists():
        raise FileNotFoundError(f"{config_path}: policy checkpoint config not found")
    if not weights.exists():
        raise FileNotFoundError(f"{weights}: policy checkpoint weights not found")
    try:
        payload = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{config_path}: not valid JSON ({error})") from error
    if not isinstance(payload, dict) or "config" not in payload:
        raise ValueError(f"{config_path}: missing field 'config'")
    if payload.get("kind") != expected_kind:
        raise ValueError(f"{config_path}: checkpoint kind is {payload.get('kind')!r}, expected {expected_kind!r}")
    return dict(payload["config"]), dict(payload.get("meta", {})), weights


def load_state_dict_into(network, weights: Path) -> None:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights}: cannot read safetensors weights ({error})") from error
    own = network.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"{weights}: weights do not match the config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    for key, tensor in state.items():
        if tuple(tensor.shape) != tuple(own[key].shape):
            raise ValueError(f"{weights}: tensor {key} has shape {tuple(tensor.shape)}, config needs {tuple(own[key].shape)}")
    network.load_state_dict(state)


def load_policy_parts(path: Path, kind: str, config_from_json, build) -> tuple[object, object, dict]:
    """(config, network in eval mode, meta) of a `kind` checkpoint; shared by every policy class.
    `config_from_json(dict) -> config`, `build(config) -> network`."""
    config_json, meta, weights = read_checkpoint_json(path, kind)
    try:
        config = config_from_json(config_json)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{checkpoint_paths(path)[1]}: bad {kind} config ({error})") from error
    network = build(config)
    load_state_dict_into(network, weights)
    network.eval()
    return config, network, meta


@dataclass
class SplinePolicy:
    """A loaded policy: config + network (eval mode) + metadata."""

    config: PolicyConfig
    network: object
    meta: dict

    def save(self, path: Path) -> Path:
        return save_checkpoint(path, self.network, kind=POLICY_KIND, config_json=self.config.to_json(), meta=self.meta)

    @staticmethod
    def load(path: Path) -> SplinePolicy:
        return SplinePolicy(*load_policy_parts(path, POLICY_KIND, PolicyConfig.from_json, build_network))

    def stall_recovery(self):
        """The pull-back rule this policy runs with (model/policy/stall_recovery.py; off when its config says 0)."""
        from model.policy.stall_recovery import StallRecovery

        return StallRecovery(stall_steps=int(self.config.stall_recovery_steps),
                             no_progress_steps=int(self.config.stall_no_progress_steps),
                             reapproach=bool(self.config.stall_reapproach))

    def act(self, compact: np.ndarray, pooled: np.ndarray) -> np.ndarray:
        """(2,) action in [-1, 1] for one state (the network alone, without the stall recovery)."""
        torch = _torch()
        with torch.no_grad():
            c = torch.as_tensor(compact, dtype=torch.float32).reshape(1, -1)
            p = torch.as_tensor(pooled, dtype=torch.float32).reshape(1, -1) if self.config.pooled_dim else None
            return self.network.actions(c, p)[0].numpy().astype(np.float64)


def combine_policies(members: list[SplinePolicy], note: str = "") -> SplinePolicy:
    """One ensemble policy from policies trained apart on the same state (every config field equal but
    `PolicyConfig.RUN_FIELDS`: dropout only acts in training, and the stall recovery is the first member's).
    Members that are ensembles themselves are flattened."""
    nets, metas = [], []
    for policy in members:
        if policy.config.ensemble > 1:
            nets.extend(policy.network.members)
            metas.extend(policy.meta.get("members", [policy.meta] * policy.config.ensemble))
        else:
            nets.append(policy.network)
            metas.append(policy.meta)
    if len(nets) < 2:
        raise ValueError("an ensemble needs at least two member policies")
    first = replace(members[0].config, ensemble=1)
    for i, policy in enumerate(members[1:], start=1):
        other = replace(policy.config, ensemble=1, **{name: getattr(first, name) for name in PolicyConfig.RUN_FIELDS})
        if other != first:
            differ = [f.name for f in fields(PolicyConfig) if getattr(other, f.name) != getattr(first, f.name)]
            raise ValueError(f"member {i} reads a different state than member 0 (config fields {differ})")
    shape_models = {m.get("shape_checkpoint_id") for m in metas}
    if len(shape_models) > 1:
        raise ValueError(f"members were trained on different shape models {sorted(map(str, shape_models))}")
    config = replace(first, ensemble=len(nets))
    network = build_network(config)
    for member, net in zip(network.members, nets, strict=True):
        member.load_state_dict(net.state_dict())
    network.eval()
    keep = ("data", "episodes", "steps", "train_seed", "epochs", "shape_checkpoint_id", "note")
    meta = {
        "kind": "splineformer", "note": note,
        "members": [{k: ([Path(d).name for d in m[k]] if k == "data" else m[k]) for k in keep if k in m}
                    for m in metas],
        "shape_checkpoint_id": metas[0].get("shape_checkpoint_id"),
        "state": metas[0].get("state", "predicted"),
        "episodes": max(int(m.get("episodes", 0)) for m in metas),
    }
    return SplinePolicy(config, network, meta)
