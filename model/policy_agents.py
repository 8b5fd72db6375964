"""Learned navigation agents for the closed loop (simulator trials, DAgger, the console).

- `SplineAgent` runs the shape model on the rendered frames of both views, builds the compact state and
  asks the spline policy for the action. No ground truth enters unless `state="gt"` (development only).
- `ImageBCAgent` runs the image-only CNN baseline on the raw frames.

Both take an observation with `images` ({view: (H, W) uint8}), `target_px` ({view: (2,)}), `inserted_mm`
and `rotation_deg` (hardware.sim.env.Observation) and return `a in [-1, 1]^2`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from console.paths import STATIC_DIR

DEFAULT_SPLINE_POLICY = STATIC_DIR / "policy_splineformer"
DEFAULT_IMAGE_BC_POLICY = STATIC_DIR / "policy_image_bc"


@dataclass(frozen=True)
class AgentStep:
    """What an agent saw and decided at one control step (for recordings and DAgger caches)."""

    action: np.ndarray  # (2,) in [-1, 1]
    curves_px: dict[str, np.ndarray]  # view -> (S, 2) predicted wire, tip first ({} for image-bc)
    tips_px: dict[str, np.ndarray]  # view -> (2,)
    eos: dict[str, float]
    valid: dict[str, bool]
    pooled: dict[str, np.ndarray]


def _target_px(obs, view: str) -> np.ndarray:
    target = getattr(obs, "target_px", None)
    if target is None or view not in target:
        raise ValueError(f"observation has no target_px for view {view!r}")
    return np.asarray(target[view], np.float64).reshape(2)


def _route_px(obs, view: str) -> np.ndarray | None:
    """The planned route in `view` (None when the source has none; policies with route features refuse)."""
    route = getattr(obs, "route_px", None) or {}
    return None if view not in route else np.asarray(route[view], np.float64).reshape(-1, 2)


def _ground_truth_curve(obs, view: str) -> np.ndarray:
    gt = getattr(obs, "ground_truth_px", None)
    if gt is None or view not in gt:
        raise ValueError(f"observation has no ground_truth_px for view {view!r} (needed by state='gt')")
    return np.asarray(gt[view], np.float64).reshape(-1, 2)


class SplineAgent:
    """Shape model -> compact spline state -> policy. `state="predicted"` is the only reported mode."""

    name = "splineformer"

    def __init__(self, policy, predictor=None, *, state: str = "predicted") -> None:
        from model.policy import PolicyStateBuilder

        if state not in ("predicted", "gt"):
            raise ValueError(f"state must be 'predicted' or 'gt', got {state!r}")
        if state == "predicted" and predictor is None:
            raise ValueError("SplineAgent needs a shape predictor for state='predicted'")
        self.policy = policy
        self.predictor = predictor
        self.state = state
        self.builder = PolicyStateBuilder(policy.config)
        self.recovery = policy.stall_recovery()
        self.target = "bca"
        self.last: AgentStep | None = None

    @staticmethod
    def load(policy_checkpoint: Path | None = None, shape_checkpoint: Path | None = None, *,
             state: str = "predicted") -> SplineAgent:
        from model.policy import SplinePolicy

        policy = SplinePolicy.load(Path(policy_checkpoint) if policy_checkpoint else DEFAULT_SPLINE_POLICY)
        predictor = None
        if state == "predicted":
            from model.predictor import ShapePredictor

            predictor = ShapePredictor.load(shape_checkpoint)
            _warn_if_other_shape_model(policy, predictor, shape_checkpoint)
        return SplineAgent(policy, predictor, state=state)

    def reset(self, target: str, wire: str = "angled") -> None:
        self.target = target
        self.wire = wire
        self.builder.reset()
        self.recovery.reset()
        self.last = None

    def view_states(self, obs) -> tuple[list, AgentStep]:
        from model.policy import ViewState

        views = self.policy.config.views
        images = {v: np.asarray(obs.images[v]) for v in views}
        states, curves, tips, eos, valid, pooled = [], {}, {}, {}, {}, {}
        if self.state == "predicted":
            predictions = self.predictor.predict_batch([images[v] for v in views], attention=False)
            for v, p in zip(views, predictions, strict=True):
                h, w = images[v].shape[:2]
                s = ViewState.from_prediction(p, (w, h), _target_px(obs, v), _route_px(obs, v))
                if not self.policy.config.pooled_dim:
                    s = replace(s, pooled=None)
                states.append(s)
                pooled[v] = np.asarray(getattr(p, "pooled_features", np.zeros(0)), np.float32)
        else:
            for v in views:
                h, w = images[v].shape[:2]
                curve = _ground_truth_curve(obs, v)
                ok = len(curve) >= 2
                if not ok:  # the wire is out of view: an invalid state (the builder keeps the last valid one)
                    curve = np.array([[w / 2.0, h / 2.0]])
                states.append(ViewState(curve, (w, h), _target_px(obs, v), 1.0, ok, route_px=_route_px(obs, v)))
                pooled[v] = np.zeros(0, np.float32)
        for v, s in zip(views, states, strict=True):
            curves[v], tips[v], eos[v], valid[v] = s.curve_px, s.curve_px[0], s.eos_confidence, s.valid
        return states, AgentStep(np.zeros(2), curves, tips, eos, valid, pooled)

    def act(self, obs) -> np.ndarray:
        states, step = self.view_states(obs)
        compact, pooled = self.builder.build(states, self.target, float(obs.inserted_mm), float(obs.rotation_deg))
        action = self.recovery.filter(float(obs.inserted_mm), np.clip(self.policy.act(compact, pooled), -1.0, 1.0),
                                      float(obs.rotation_deg))
        self.last = AgentStep(action, step.curves_px, step.tips_px, step.eos, step.valid, step.pooled)
        return action


def _warn_if_other_shape_model(policy, predictor, shape_checkpoint) -> None:
    """The policy was trained on one shape model's predictions; say so when another one feeds it."""
    import sys

    from model.cli_policy import shape_checkpoint_id
    from model.policy_train import file_digest

    trained_on = policy.meta.get("shape_checkpoint_id")
    if not trained_on or trained_on == "gt":
        return
    try:
        used = shape_checkpoint_id(predictor, shape_checkpoint, file_digest)
    except OSError:
        return
    if used not in ("default", trained_on):
        print(f"note: this policy was trained on shape model {trained_on} "
              f"({policy.meta.get('shape_checkpoint')}); running it with shape model {used}", file=sys.stderr)


class ImageBCAgent:
    """The image-only baseline: both raw frames -> CNN -> action."""

    name = "image-bc"

    def __init__(self, policy) -> None:
        from model.image_bc import ImageBCStateBuilder

        self.policy = policy
        self.builder = ImageBCStateBuilder(policy.config)
        self.target = "bca"
        self.last: AgentStep | None = None

    @staticmethod
    def load(policy_checkpoint: Path | None = None) -> ImageBCAgent:
        from model.image_bc import ImageBCPolicy

        return ImageBCAgent(ImageBCPolicy.load(Path(policy_checkpoint) if policy_checkpoint else DEFAULT_IMAGE_BC_POLICY))

    def reset(self, target: str, wire: str = "angled") -> None:
        self.target = target
        self.wire = wire
        self.builder.reset()
        self.last = None

    def act(self, obs) -> np.ndarray:
        views = self.policy.config.views
        images = {v: np.asarray(obs.images[v]) for v in views}
        target_px = {v: _target_px(obs, v) for v in views}
        frames, side = self.builder.build(images, target_px, self.target, float(obs.inserted_mm),
                                          float(obs.rotation_deg))
        action = np.clip(self.policy.act(frames, side), -1.0, 1.0)
        self.last = AgentStep(action, {}, {}, {}, {}, {})
        return action


def make_agent(name: str, *, policy_checkpoint: Path | None = None, shape_checkpoint: Path | None = None,
               state: str = "predicted"):
    """The learned agent called `name` ("splineformer" or "image-bc") with the shipped checkpoints by default."""
    if name == "splineformer":
        return SplineAgent.load(policy_checkpoint, shape_checkpoint, state=state)
    if name == "image-bc":
        return ImageBCAgent.load(policy_checkpoint)
    raise ValueError(f"unknown learned policy {name!r}; choose splineformer or image-bc")


LEARNED_POLICIES = ("splineformer", "image-bc")
