"""What the spline policy reads and how its network is sized: `PolicyConfig`, stored in every checkpoint.

The state of one control step is built from what the console really has: per view (AP and lateral) the
*predicted* guidewire spline (its curve sampled from the tip, the tip, the shape model's EOS confidence),
the pooled encoder features, the target site marked on the roadmap (pixels in each view), the chosen target,
the robot's own encoders (inserted length, rotation) and a short history (the last few executed moves and
tip displacements). The `*_dim` properties give the length of each part of that state vector.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from model.policy.action_head import HEADS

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
