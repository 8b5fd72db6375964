"""Navigation agents (common.agent.Agent) for every closed loop: `splineformer navigate`, demonstration
collection and the console's autonomy.

- `SplineAgent` runs the shape model on the frames of both views (or takes the predictions the console
  already made), builds the compact state and asks the spline policy for the action. No ground truth
  enters unless `state="gt"` (development only: simulator ground truth in the loop).
- `ImageBCAgent` runs the image-only CNN baseline on the raw frames.
- `make_agent` builds any of them, the scripted expert included, by the name `navigate --policy` takes.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.agent import AgentRefusal
from hardware.sim.expert import ScriptedExpert
from model.checkpoint import file_digest
from model.defaults import IMAGE_BC_POLICY_CHECKPOINT, SPLINE_POLICY_CHECKPOINT
from model.policy.features import ViewState
from model.policy.image_bc import ImageBCPolicy, ImageBCStateBuilder
from model.policy.spline_policy import SplinePolicy
from model.policy.state import PolicyStateBuilder

AGENT_NEEDS_IMAGES = {"expert": False, "splineformer": True, "image-bc": True}  # False: render off (faster)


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


def refusal(obs, views: tuple[str, ...], *, needs_route: bool) -> str | None:
    """Why an agent cannot act on `obs` (planes, marks or the robot's position missing), or None."""
    missing = [v for v in views if v not in obs.images]
    if missing:
        return f"policy needs planes {list(views)}, the source has {sorted(obs.images)}"
    no_target = [v for v in views if v not in (obs.target_px or {})]
    if no_target:
        return f"target site not marked in plane(s) {no_target}"
    no_route = [v for v in views if v not in (getattr(obs, "route_px", None) or {})] if needs_route else []
    if no_route:
        return f"planned route not drawn in plane(s) {no_route}"
    if obs.inserted_mm is None or obs.rotation_deg is None:
        return "robot position unknown"
    return None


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
    """Shape model -> compact spline state -> policy. `state="predicted"` is the only reported mode.

    The policy's stall recovery (pull back and re-approach) counts and acts only while the agent drives
    (`driving`): always in the simulator, only in AUTONOMOUS in the console.
    """

    name = "splineformer"

    def __init__(self, policy, predictor=None, *, state: str = "predicted") -> None:
        if state not in ("predicted", "gt"):
            raise ValueError(f"state must be 'predicted' or 'gt', got {state!r}")
        self.policy = policy
        self.predictor = predictor  # None: every observation must carry its predictions (the console's)
        self.state = state
        self.builder = PolicyStateBuilder(policy.config)
        self.recovery = policy.stall_recovery()
        self.driving = True
        self.target: str | None = None
        self.wire = "angled"
        self.last: AgentStep | None = None

    @staticmethod
    def load(policy_checkpoint: Path | None = None, shape_checkpoint: Path | None = None, *,
             state: str = "predicted") -> SplineAgent:
        policy = SplinePolicy.load(Path(policy_checkpoint) if policy_checkpoint else SPLINE_POLICY_CHECKPOINT)
        predictor = None
        if state == "predicted":
            from model.shape.predictor import ShapePredictor  # torch, cv2 and scipy

            # The policy was trained on states from the curve-only rule: its own predictor keeps that rule, so the
            # state matches its training. The image check (validity.py) gates autonomy in the console instead.
            predictor = ShapePredictor.load(shape_checkpoint, image_check=False)
            _warn_if_other_shape_model(policy, predictor, shape_checkpoint)
        return SplineAgent(policy, predictor, state=state)

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.policy.config.views)

    def reset(self, target: str, wire: str = "angled") -> None:
        self.target = target
        self.wire = wire
        self.builder.reset()
        self.recovery.reset()
        self.last = None

    def set_driving(self, active: bool) -> None:
        """Whether the agent's moves are executed now; a change ends any pull-back under way."""
        if active != self.driving:
            self.recovery.reset()
        self.driving = bool(active)

    @property
    def rule_phase(self) -> str | None:
        """The stall recovery's phase while it drives instead of the network ("pull back", "turn", "push")."""
        return self.recovery.phase if self.driving else None

    def _predictions(self, obs, images: dict[str, np.ndarray]) -> list:
        given = getattr(obs, "predictions", None)
        if given is not None:
            return [given[v] for v in self.views]
        if self.predictor is None:
            raise AgentRefusal("no shape model: the observation carries no predictions")
        return self.predictor.predict_batch([images[v] for v in self.views], attention=False)

    def view_states(self, obs) -> tuple[list, AgentStep]:
        views = self.views
        images = {v: np.asarray(obs.images[v]) for v in views}
        states, curves, tips, eos, valid, pooled = [], {}, {}, {}, {}, {}
        if self.state == "predicted":
            for v, p in zip(views, self._predictions(obs, images), strict=True):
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
        """(2,) action; raises AgentRefusal when planes, marks or the robot's position are missing."""
        if self.target is None:
            raise AgentRefusal("no target chosen")
        why = refusal(obs, self.views, needs_route=bool(self.policy.config.route_features))
        if why is not None:
            raise AgentRefusal(why)
        states, step = self.view_states(obs)
        inserted, rotation = float(obs.inserted_mm), float(obs.rotation_deg)
        compact, pooled = self.builder.build(states, self.target, inserted, rotation)
        action = np.clip(np.asarray(self.policy.act(compact, pooled), np.float64).reshape(2), -1.0, 1.0)
        if self.driving:
            action = self.recovery.filter(inserted, action, rotation)
        self.last = AgentStep(action, step.curves_px, step.tips_px, step.eos, step.valid, step.pooled)
        return action


def _warn_if_other_shape_model(policy, predictor, shape_checkpoint) -> None:
    """The policy was trained on one shape model's predictions; say so when another one feeds it."""

    trained_on = policy.meta.get("shape_checkpoint_id")
    if not trained_on or trained_on == "gt":
        return
    try:
        used = shape_checkpoint_id(predictor, shape_checkpoint)
    except OSError:
        return
    if used not in ("default", trained_on):
        print(f"note: this policy was trained on shape model {trained_on} "
              f"({policy.meta.get('shape_checkpoint')}); running it with shape model {used}", file=sys.stderr)


class ImageBCAgent:
    """The image-only baseline: both raw frames -> CNN -> action."""

    name = "image-bc"

    def __init__(self, policy) -> None:
        self.policy = policy
        self.builder = ImageBCStateBuilder(policy.config)
        self.target = "bca"
        self.last: AgentStep | None = None

    @staticmethod
    def load(policy_checkpoint: Path | None = None) -> ImageBCAgent:
        return ImageBCAgent(ImageBCPolicy.load(Path(policy_checkpoint) if policy_checkpoint else IMAGE_BC_POLICY_CHECKPOINT))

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


def shape_checkpoint_id(predictor, checkpoint: Path | None) -> str:
    """Short digest of the shape model's weights file ("default" when none is found): keys prediction caches
    and tells which shape model a policy was trained on."""
    for candidate in (checkpoint, getattr(predictor, "checkpoint_path", None), getattr(predictor, "path", None)):
        if candidate is None:
            continue
        path = Path(candidate)
        for p in (path, path.with_suffix(".safetensors")):
            if p.is_file():
                return file_digest(p)
    return "default"


def make_agent(name: str, env=None, *, policy_checkpoint: Path | None = None, shape_checkpoint: Path | None = None,
               state: str = "predicted"):
    """The agent `navigate --policy NAME` runs: "expert" (the scripted expert on `env`, simulator ground
    truth), "splineformer" or "image-bc" (the shipped checkpoints unless others are given)."""
    if name == "expert":
        if env is None:
            raise ValueError("the scripted expert needs the simulator environment")
        return ScriptedExpert(env)
    if name == "splineformer":
        return SplineAgent.load(policy_checkpoint, shape_checkpoint, state=state)
    if name == "image-bc":
        return ImageBCAgent.load(policy_checkpoint)
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(AGENT_NEEDS_IMAGES)}")
