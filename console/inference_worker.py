"""The shape model and the navigation policy, in their own worker process (multiprocessing, spawn).

Frames arrive on a bounded queue (from the control process for the simulator, or from a frame-source thread
inside this worker for a video file, image folder or capture device). The worker always takes the NEWEST
frame and drops the stale ones, runs the shape model on every plane, then the policy, and puts one
`InferenceResult` on a bounded results queue (oldest dropped). A stalled model therefore never backs up the
control loop, and the GUI never shows an old frame as if it were new.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing
import queue
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from common.agent import AgentRefusal, Observation
from common.roadmap import frame_sizes_px
from console.control.channels import worker_queue
from console.live_frames import screen_copy, screen_px
from console.messages import FrameMsg, InferenceResult, PlanePrediction, WorkerEvent, to_frame_msg
from console.signals import Heartbeat, SharedFlag, run_worker
from hardware.frames import FrameSourceEnded
from hardware.sources import open_source
from model.checkpoint import config_path
from model.defaults import SPLINE_POLICY_CHECKPOINT
from model.policy.agents import SplineAgent
from model.policy.spline_policy import SplinePolicy


@dataclass(frozen=True)
class InferenceConfig:
    """What the inference worker loads and how it reads frames."""

    checkpoint: str | None = None  # shape model checkpoint (None = the one shipped in static/)
    policy_checkpoint: str | None = None  # navigation policy checkpoint (None = the one shipped in static/)
    use_policy: bool = True  # load a policy (AUTONOMOUS needs one)
    source: str = "sim"  # "sim" (frames from the control process) or a source spec (see hardware.sources)
    attention_size_px: int = 64  # attention maps are sent to the GUI at this coarse size (uint8)
    attention_every_s: float = 1.0  # attention maps once per this for the recording (every frame while shown)
    # CPU threads for torch (and OpenCV) here: on 2 cores the model keeps one, the simulator and web server share
    # the other (their OpenCV pools are one thread: console.control.loop.set_control_threads); docs/results.md
    torch_threads: int = 1
    fast_model: bool = True  # model/shape/fast_path.py (int8 encoder, folded channels-last convs; tested tolerance)
    predictor_factory: object = None  # tests only: picklable callable(InferenceConfig) -> predictor
    policy_factory: object = None  # tests only: picklable callable(InferenceConfig) -> policy runner

    def __post_init__(self) -> None:
        if not 8 <= self.attention_size_px <= 512:
            raise ValueError(f"attention_size_px must be within 8..512, got {self.attention_size_px}")
        if self.torch_threads < 1:
            raise ValueError("torch_threads must be >= 1")


@dataclass(frozen=True)
class PolicyTarget:
    """GUI -> worker: the chosen target; also resets the policy's history (new episode or autonomy start)."""

    target: str


@dataclass(frozen=True)
class AttentionWanted:
    """GUI -> worker: a browser shows the attention overlay (maps on every frame) or none does."""

    wanted: bool


@dataclass(frozen=True)
class PolicyDriving:
    """GUI -> worker: whether the policy's moves are executed now (AUTONOMOUS). Its stall recovery counts
    and acts only then, so a wire left still in IDLE or TELEOP does not start a pull-back on engaging."""

    active: bool


@dataclass(frozen=True)
class PolicyPoke:
    """GUI -> worker: answer the current step again (autonomy starts while the wire is still)."""


@dataclass(frozen=True)
class SetRoadmap:
    """GUI -> worker: the marks the policy follows from now on (common.roadmap.Roadmap), in place of the
    frames' own; None: the frames' own (a source that carries marks)."""

    roadmap: object


@dataclass(frozen=True)
class InjectFault:
    """Fault suite -> worker (console.faults): spoil the next frame as a fault would. "corrupt_frame": the
    frame's images become unreadable bytes; "nan_prediction": the model's answer becomes NaN, still saying valid."""

    kind: str


@dataclass
class InferenceChannels:
    frames: object  # mp.Queue of FrameMsg in (bounded; the worker drains it and keeps the newest)
    results: object  # mp.Queue of InferenceResult out (bounded, oldest dropped)
    events: object  # mp.Queue of WorkerEvent out
    commands: object  # mp.Queue of PolicyTarget in
    shutdown: object  # console.signals.SharedFlag
    position: object  # RawArray("d", 3) written by the control process: advance_mm, rotate_deg, known
    frame_request: object = None  # console.signals.WakeFlag: set when the worker wants the next simulator frame
    heartbeat: object = None  # console.signals.Heartbeat: stamped by the main loop every frame (console.liveness)
    display_frames: object = None  # mp.Queue of LiveFrame to the GUI: a live source's every frame (latest only)
    screen_px: object = None  # RawValue("i"): a plane's longer side as the browsers show it (live_frames.screen_copy)


def make_inference_channels(ctx, frames) -> InferenceChannels:
    return InferenceChannels(
        frames=frames,
        results=worker_queue(ctx, 2),
        events=worker_queue(ctx, 256),
        commands=worker_queue(ctx, 16),
        shutdown=SharedFlag(ctx),
        position=None,
        heartbeat=Heartbeat(ctx),
    )


# --------------------------------------------------------------------------------------------- adapters


def _coarse_map(attention, size_px: int) -> np.ndarray | None:
    """(H, W) float attention -> (size, size) uint8 scaled to its own maximum."""
    import cv2

    if attention is None:
        return None
    a = np.asarray(attention, dtype=np.float32)
    if a.ndim != 2 or a.size == 0 or not np.all(np.isfinite(a)):
        return None
    a = cv2.resize(a, (size_px, size_px), interpolation=cv2.INTER_AREA)
    peak = float(a.max())
    if peak <= 0:
        return np.zeros((size_px, size_px), np.uint8)
    return np.clip(a / peak * 255.0, 0, 255).astype(np.uint8)


def to_plane_prediction(prediction, size_px: int) -> PlanePrediction:
    """A model.shape.predictor.ShapePrediction -> the compact message the GUI and the recorder use."""
    cross = getattr(prediction, "cross_attention", None)
    cross_maps = None
    if cross is not None:
        maps = [_coarse_map(m, size_px) for m in np.asarray(cross)]
        if maps and all(m is not None for m in maps):
            cross_maps = np.stack(maps)  # (n, size, size) uint8
    curve = np.asarray(prediction.curve_px, np.float32).reshape(-1, 2)
    points = np.asarray(prediction.control_points_px, np.float32).reshape(-1, 2)
    tip = np.asarray(prediction.tip_px, np.float32).reshape(2)
    confidence = float(prediction.eos_confidence)
    # A model that put out NaN or infinity may still say valid: never pass that on as a valid prediction.
    finite = bool(np.isfinite(curve).all() and np.isfinite(points).all() and np.isfinite(tip).all()
                  and np.isfinite(confidence))
    reason = str(getattr(prediction, "reason", "") or "") if finite else "prediction not finite (NaN or infinity)"
    return PlanePrediction(
        curve_px=curve,
        control_points_px=points,
        tip_px=tip,
        eos_confidence=confidence if np.isfinite(confidence) else 0.0,
        valid=bool(prediction.valid) and finite,
        encoder_attention=_coarse_map(getattr(prediction, "encoder_attention", None), size_px),
        cross_attention=cross_maps,
        latency_ms=float(getattr(prediction, "latency_ms", 0.0)),
        reason=reason,
    )


def load_predictor(config: InferenceConfig):
    if config.predictor_factory is not None:
        return config.predictor_factory(config)
    from model.shape.predictor import ShapePredictor  # torch loads in the worker process only

    return ShapePredictor.load(config.checkpoint, fast=config.fast_model)


def observation_of(frame: FrameMsg, raw: dict, position: tuple[float, float] | None,
                   roadmap=None) -> Observation:
    """The agent's observation of a console frame: the console's marks (`roadmap`, common.roadmap.Roadmap; None:
    the source's own), the robot's position (the frame's own when the simulator gives one, else the robot's
    encoders), and the predictions already made for it."""
    inserted = frame.inserted_mm if frame.inserted_mm is not None else (position[0] if position else None)
    rotation = frame.rotation_deg if frame.rotation_deg is not None else (position[1] if position else None)
    target_px, route_px = dict(frame.target_px), dict(frame.route_px)
    if roadmap is not None:
        target_px, route_px = roadmap.policy_marks(frame_sizes_px(frame.images))
    return Observation(images=dict(frame.images), target_px=target_px, route_px=route_px, inserted_mm=inserted,
                       rotation_deg=rotation, predictions=raw)


def policy_answer(agent, frame: FrameMsg, raw: dict, position: tuple[float, float] | None, roadmap=None):
    """(2,) action, or a string saying why the agent cannot act on this frame."""
    try:
        return np.asarray(agent.act(observation_of(frame, raw, position, roadmap)), np.float64).reshape(2)
    except AgentRefusal as refusal:
        return str(refusal)


def console_agent(policy):
    """The console's agent for a spline policy: it acts on the worker's own predictions (no second shape
    model) and drives only when the console says its moves are executed (AUTONOMOUS)."""
    agent = SplineAgent(policy)
    agent.set_driving(False)
    return agent


def load_policy(config: InferenceConfig):
    if config.policy_factory is not None:
        return config.policy_factory(config)
    return console_agent(SplinePolicy.load(config.policy_checkpoint or default_policy_checkpoint()))


def default_policy_checkpoint() -> str:
    """The spline policy shipped in static/ (the same default as `splineformer navigate`)."""
    if not config_path(SPLINE_POLICY_CHECKPOINT).exists():
        raise FileNotFoundError(f"{config_path(SPLINE_POLICY_CHECKPOINT)}: no shipped navigation policy; "
                                "pass --policy-checkpoint")
    return str(SPLINE_POLICY_CHECKPOINT)


# ------------------------------------------------------------------------------------------- the worker


def _put_latest(q, item) -> None:
    for _ in range(3):
        try:
            q.put_nowait(item)
            return
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                q.get_nowait()


def _event(channels: InferenceChannels, kind: str, message: str) -> None:
    with contextlib.suppress(queue.Full):
        channels.events.put_nowait(WorkerEvent("inference", kind, message))


class _SourceReader(threading.Thread):
    """Reads a video file / image folder / capture device into a one-slot local queue (newest wins), and
    sends every frame to the screen on its own path (channels.display_frames), whether the model is busy or not."""

    def __init__(self, spec: str, channels: InferenceChannels) -> None:
        super().__init__(name="frame-source", daemon=True)
        self.spec = spec
        self.channels = channels
        self.latest: queue.Queue = queue.Queue(maxsize=1)

    def run(self) -> None:
        try:
            source = open_source(self.spec)
        except (OSError, ValueError) as error:
            _event(self.channels, "source_ended", f"cannot open source {self.spec}: {error}")
            return
        _event(self.channels, "info", f"source {self.spec}: planes {list(source.planes)}")
        with source:
            while not self.channels.shutdown.is_set():
                try:
                    frame = source.read()
                except FrameSourceEnded as end:
                    _event(self.channels, "source_ended", f"source {self.spec} ended{': ' + str(end) if str(end) else ''}")
                    return
                except OSError as error:
                    _event(self.channels, "source_ended", f"source {self.spec} failed: {error}")
                    return
                message = to_frame_msg(frame)
                _put_latest(self.latest, message)
                if self.channels.display_frames is not None:
                    _put_latest(self.channels.display_frames, screen_copy(message, screen_px(self.channels.screen_px)))

    def get(self, timeout: float):
        return self.latest.get(timeout=timeout)


class InferenceLoop:
    def __init__(self, config: InferenceConfig, channels: InferenceChannels) -> None:
        self.config = config
        self.channels = channels
        self.predictor = None
        self.policy = None
        self.target: str | None = None
        self.policy_step: int | None = None  # step_index of the frame the policy last answered
        self.attention_wanted = False
        self.attention_made_s = -1e18  # when the worker last made attention maps (monotonic)
        self.frames_seen = 0
        self.injected: str | None = None  # InjectFault kind to apply to the next frame
        self.roadmap = None  # SetRoadmap: the console's marks (None: the frames' own)

    def _next_frame(self, reader: _SourceReader | None) -> tuple[FrameMsg | None, int]:
        """The newest frame (waiting up to 0.1 s) and how many older ones were dropped."""
        dropped = 0
        if reader is None and self.channels.frame_request is not None:
            self.channels.frame_request.set()  # the simulated fluoroscope acquires now (at most its frame rate)
        try:
            frame = reader.get(timeout=0.1) if reader is not None else self.channels.frames.get(timeout=0.1)
        except queue.Empty:
            return None, 0
        if reader is None:
            while True:
                try:
                    frame = self.channels.frames.get_nowait()
                    dropped += 1
                except queue.Empty:
                    break
        return frame, dropped

    def _drain_commands(self) -> None:
        while True:
            try:
                command = self.channels.commands.get_nowait()
            except queue.Empty:
                return
            if isinstance(command, PolicyTarget):
                self.target = command.target
                if self.policy is not None:
                    self.policy.reset(command.target)
                self.policy_step = None
            elif isinstance(command, PolicyDriving):
                if self.policy is not None:
                    self.policy.set_driving(command.active)
            elif isinstance(command, PolicyPoke):
                self.policy_step = None
            elif isinstance(command, AttentionWanted):
                self.attention_wanted = command.wanted
            elif isinstance(command, SetRoadmap):
                self.roadmap = command.roadmap
                self.policy_step = None  # answer the current step again, on the new marks
            elif isinstance(command, InjectFault):
                self.injected = command.kind

    def _beat(self) -> None:
        if self.channels.heartbeat is not None:
            self.channels.heartbeat.beat()

    def run(self) -> None:
        import cv2
        import torch

        torch.set_num_threads(self.config.torch_threads)
        cv2.setNumThreads(self.config.torch_threads)  # the refinement and image check's blurs and resizes
        self.predictor = load_predictor(self.config)
        if self.config.use_policy:
            try:
                self.policy = load_policy(self.config)
            except (FileNotFoundError, ValueError, ImportError) as error:
                _event(self.channels, "warning", f"no navigation policy, AUTONOMOUS disabled: {error}")
        self._beat()  # the console holds the worker to its heartbeat from "ready" on
        _event(self.channels, "ready", "shape model loaded" + (" + policy" if self.policy else ""))
        gc.collect()
        gc.freeze()  # the loaded model's objects are never collected again: shorter pauses on every frame
        reader = None
        if self.config.source != "sim":
            reader = _SourceReader(self.config.source, self.channels)
            reader.start()
        parent = multiprocessing.parent_process()
        while not self.channels.shutdown.is_set():
            self._beat()  # here, not in a side thread: a model call that hangs shows as a missed beat
            if parent is not None and not parent.is_alive():
                return
            self._drain_commands()
            frame, dropped = self._next_frame(reader)
            if frame is None:
                continue
            if reader is None and self.channels.frame_request is not None:
                self.channels.frame_request.set()  # the next frame is acquired while the model works on this one
            _put_latest(self.channels.results, self.process(frame, dropped))

    def process(self, frame: FrameMsg, dropped: int) -> InferenceResult:
        raw: dict = {}
        predictions: dict[str, PlanePrediction] = {}
        error = None
        t0 = time.perf_counter()
        planes = list(frame.images)
        # Attention maps cost a quarter of the model time: every frame only while shown, else once a second.
        now = time.monotonic()
        attention = self.attention_wanted or now - self.attention_made_s >= self.config.attention_every_s
        if attention:
            self.attention_made_s = now
        self.frames_seen += 1
        injected, self.injected = self.injected, None
        if injected == "corrupt_frame":
            frame = replace(frame, images={p: np.frombuffer(b"\x89PNG broken", np.uint8) for p in planes})
        try:
            batch = getattr(self.predictor, "predict_batch", None)
            if batch is not None:  # all planes in one batch: one encoder pass, one decoding loop
                size = self.config.attention_size_px  # maps made at the size the GUI and the recorder keep
                answers = batch([frame.images[p] for p in planes], attention=attention, attention_hw=(size, size))
            else:
                answers = [self.predictor.predict(frame.images[p]) for p in planes]
            for plane, answer in zip(planes, answers, strict=True):
                if injected == "nan_prediction":
                    answer = _nan_answer(answer)
                raw[plane] = answer
                predictions[plane] = to_plane_prediction(answer, self.config.attention_size_px)
        except Exception as failure:  # noqa: BLE001 - one bad frame is reported; the worker keeps running
            error = f"frame {frame.frame_id}: prediction failed: {type(failure).__name__}: {failure}"
        model_ms = (time.perf_counter() - t0) * 1e3
        action = None
        policy_note = None
        policy_rule = None
        policy_ms = 0.0
        # The policy answers once per simulator step (the first frame showing it), as in `navigate`;
        # for live sources (no step index) it answers every frame.
        policy_due = frame.step_index is None or frame.step_index != self.policy_step
        policy_ran = False
        if self.policy is not None and error is None and policy_due:
            policy_ran = True
            self.policy_step = frame.step_index
            t1 = time.perf_counter()
            position = None
            if self.channels.position is not None and self.channels.position[2] > 0.5:
                position = (float(self.channels.position[0]), float(self.channels.position[1]))
            if self.policy.target is None and (self.target or frame.target):
                self.policy.reset(self.target or frame.target)
            try:
                answer = policy_answer(self.policy, frame, raw, position, self.roadmap)
            except Exception as failure:  # noqa: BLE001 - reported; autonomy stops on it
                answer = f"policy failed: {type(failure).__name__}: {failure}"
            policy_ms = (time.perf_counter() - t1) * 1e3
            if isinstance(answer, str):
                policy_note = answer
            else:
                action = (float(answer[0]), float(answer[1]))
                policy_rule = getattr(self.policy, "rule_phase", None)
        return InferenceResult(
            frame=frame, predictions=predictions, policy_action=action, model_latency_ms=model_ms,
            policy_latency_ms=policy_ms, done_s=time.monotonic(), dropped_frames=dropped, error=error,
            policy_note=policy_note, policy_ran=policy_ran, policy_rule=policy_rule,
        )


def _nan_answer(answer):
    """The model's answer with every coordinate NaN (its own `valid` left as it was)."""
    import dataclasses

    nan = {name: np.full(np.shape(getattr(answer, name)), np.nan, np.float32)
           for name in ("curve_px", "control_points_px", "tip_px")}
    if dataclasses.is_dataclass(answer):
        return dataclasses.replace(answer, **nan)  # ShapePrediction is frozen
    for name, value in nan.items():
        setattr(answer, name, value)
    return answer


def inference_main(config: InferenceConfig, channels: InferenceChannels) -> None:
    """Process entry point (spawn). A failure is reported on the events queue before the process exits."""
    run_worker(lambda: InferenceLoop(config, channels).run(), channels, "inference", "inference worker failed")
