"""The robot's control loop, in its own process (multiprocessing, spawn).

This process owns the robot (simulated or GRBL) behind the safety layer, and for the simulator it owns the
environment too: it steps the physics and publishes the rendered frames. Nothing else touches the robot.

    GUI --MoveRequest/CancelMoves/NewEpisode/ResetStop/Shutdown--> command queue (bounded) --> control loop
    GUI --STOP--> multiprocessing.Event (+ the time it was set) --> stop watcher thread + every tick
    control loop --ControlStatus/StopAck/WorkerEvent--> status queue --> GUI
    control loop --FrameMsg--> frame queue (bounded, stale frames dropped) --> inference worker

Each tick applies at most one move: the newest request not older than `max_command_age_s` (a watchdog:
when requests stop coming, the robot stops). A move request is used once, and dropped unapplied when a
CancelMoves for its source comes after it (the mode that allowed it has ended). While the STOP latch is set,
moves are dropped until the GUI clears the Event and sends ResetStop.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from console.messages import (
    CancelMoves,
    ControlStatus,
    FrameMsg,
    MoveRequest,
    NewEpisode,
    ResetStop,
    Shutdown,
    StopAck,
    WorkerEvent,
)
from console.signals import SharedFlag, StopSignal, WakeFlag, leave_on_signals

ROBOT_KINDS = ("sim", "grbl")


@dataclass(frozen=True)
class ControlConfig:
    """How the control process runs. Validated on creation."""

    robot: str = "sim"  # "sim" (the MuJoCo simulator's wire) or "grbl" (the real robot on a serial port)
    serial_port: str | None = None  # serial device of the GRBL robot (required for robot="grbl")
    rate_hz: float | None = None  # control ticks per second (None: the simulator's real time, 20 for GRBL)
    max_command_age_s: float = 0.3  # move requests older than this are ignored (watchdog)
    publish_frames: bool = True  # simulator only: render and publish frames (False when another source is used)
    fluoro_fps: float = 20.0  # simulator only: fluoroscopy frames per second (at most, with frames_on_demand)
    frames_on_demand: bool = False  # simulator only: acquire a frame when the model asks for one (no queue wait)
    settle_ticks: int = 3  # simulator only: physics keeps running this many ticks after the last move
    policy_wait_s: float = 0.3  # simulator autonomy: how long a tick waits for the policy's answer
    seed: int = 0  # simulator: anatomy seed of the first episode
    target: str = "bca"  # simulator: target of the first episode
    wire: str = "angled"  # simulator: wire of the first episode
    env_options: dict = field(default_factory=dict)  # simulator: extra EnvConfig fields (e.g. image size)
    plant_factory: object = None  # tests only: a picklable callable(ControlConfig) -> plant (see SimPlant)

    def __post_init__(self) -> None:
        if self.robot not in ROBOT_KINDS:
            raise ValueError(f"--robot must be one of {ROBOT_KINDS}, got {self.robot!r}")
        if self.robot == "grbl" and not self.serial_port:
            raise ValueError("--robot grbl needs --serial-port (e.g. /dev/ttyACM0)")
        if self.rate_hz is not None and not 1.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"control rate_hz must be within 1..200, got {self.rate_hz}")
        if not 1.0 <= self.fluoro_fps <= 60.0:
            raise ValueError(f"fluoro_fps must be within 1..60, got {self.fluoro_fps}")
        if self.max_command_age_s <= 0:
            raise ValueError("max_command_age_s must be > 0")
        if self.target not in ("bca", "lcca", "lsa"):
            raise ValueError(f"target must be bca, lcca or lsa, got {self.target!r}")


@dataclass
class TickResult:
    """What a plant reports after one tick."""

    connected: bool
    state: str
    advance_mm: float | None
    rotate_deg: float | None
    position_known: bool = True
    alarm: str | None = None
    frame: FrameMsg | None = None
    target: str | None = None
    distance_to_target_mm: float | None = None
    tip_force_n: float | None = None
    episode_done: bool = False
    episode_success: bool = False
    warning: str | None = None


@dataclass(frozen=True)
class _SimSnapshot:
    """The simulator state after a physics step, read by the fluoroscope thread."""

    renderer: object  # hardware.sim.fluoro.renderer.FluoroRenderer of this anatomy (frames between steps)
    rng: object  # np.random.Generator for those frames (noise, dose: drawn per frame as the env does)
    step_images: dict  # view -> (H, W) uint8: the env's own frame after this step (what `navigate` sees)
    step_target_px: dict  # view -> (2,)
    route_px: dict  # view -> (R, 2) planned route to the target
    contrast: bool
    wire_mm: np.ndarray  # (N, 3) tip first
    target_point_mm: np.ndarray  # (3,)
    target: str
    step_index: int
    sim_time_s: float
    inserted_mm: float
    rotation_deg: float
    tip_force_n: float
    distance_to_target_mm: float


class _SafetyPlant:
    """What both plants share: a robot behind hardware.safety's layer, whose new events become warnings."""

    robot = None  # hardware.safety.SafetyLayer
    _safety_seen_s = -1e18

    def _tick_result(self, status, warning: str | None, **fields) -> TickResult:
        """The tick's result from the robot's status; without a warning of its own, the newest safety note."""
        notes, self._safety_seen_s = safety_warnings(self.robot, self._safety_seen_s)
        return TickResult(connected=status.connected, alarm=status.alarm,
                          warning=warning or (notes[-1] if notes else None), **fields)


class SimPlant(_SafetyPlant):
    """The simulator: a NavigationEnv (physics only) stepped once per tick, plus a fluoroscope thread.

    Physics: one env step (`control_dt_s` of simulated time) per tick with the tick's action; when the wire
    has been still for `settle_ticks`, physics pauses (nothing moves) until the next move.
    Fluoroscope: free-running, like a real imager it acquires at its own rate (`fluoro_fps`); on demand
    (`frames_on_demand`, what the console uses) it acquires when the model asks for the next frame, at most
    `fluoro_fps` times a second, so a frame never waits in a queue while the model is busy with an older one
    and no frame is rendered only to be dropped. The first frame after a physics step is the env's own
    rendering of that step (exactly the frame `splineformer navigate` gives the policy), published at once
    when the model is waiting; the frames in between render the same wire state again with fresh noise and dose.
    After an episode ends the wire is not moved until a NewEpisode.
    """

    lockstep = True  # policy moves are matched to the frame of the previous step (as in `navigate`)

    @property
    def default_rate_hz(self) -> float:
        return 1.0 / float(self.env.config.control_dt_s)  # real time

    def __init__(self, config: ControlConfig) -> None:
        from hardware.safety import SafetyLayer
        from hardware.sim.env import EnvConfig, NavigationEnv
        from hardware.sim.robot import SimRobot

        self.config = config
        options = {"max_steps": 10**7, **config.env_options, "render": True}
        self.env = NavigationEnv(EnvConfig(**options))
        self.views = tuple(self.env.config.views)
        self.size_px = int(self.env.config.image_size_px)
        self.sim_robot = SimRobot(self.env, step_when_idle=False)
        self.sim_robot.connect()
        # The same safety layer as for the real robot; its speed limits are set so that a full action per
        # control step (2 mm, 15 deg, as the policy was trained) passes, with margin for tick jitter.
        self.robot = SafetyLayer(self.sim_robot, sim_safety_config(config.rate_hz or self.default_rate_hz))
        self.steps = 0
        self.still_ticks = 0
        self.done = False
        self.success = False
        self.reason: str | None = None
        self.tip_force_n = 0.0
        self.snapshot: _SimSnapshot | None = None
        self._renderer_key = None
        self._renderer = None
        self._frame_thread: threading.Thread | None = None
        self._frame_id = 0
        self._published_step: tuple | None = None  # (episode, step) whose env frame was published
        self._safety_seen_s = -1e18
        self._episode = 0
        self._new_state = threading.Event()
        self.new_episode(config.seed, config.target, config.wire)

    # --- physics (the control loop's thread) ---------------------------------------------------------
    def new_episode(self, seed: int, target: str, wire: str) -> None:
        from hardware.sim.fluoro.renderer import FluoroRenderer

        observation = self.sim_robot.reset(seed=int(seed), target=target, wire=wire)
        if self._renderer_key != int(seed):
            self._renderer = FluoroRenderer(self.env.tree, views=self.views, size_px=self.size_px, seed=int(seed))
            self._renderer_key = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0]))
        self.target = target
        self.done = False
        self.success = False
        self.reason = None
        self.tip_force_n = 0.0
        self.steps = 0
        self.still_ticks = self.config.settle_ticks + 1  # no settling steps before the first move
        self._episode += 1
        self._snap(observation)

    def _snap(self, observation) -> None:
        env = self.env
        wire = np.asarray(observation.wire_mm, float)
        target_point = env.target_point_mm()
        self.snapshot = _SimSnapshot(
            renderer=self._renderer, rng=self._rng, step_images=dict(observation.images),
            step_target_px={k: np.asarray(v, float) for k, v in observation.target_px.items()},
            route_px={k: np.asarray(v, float) for k, v in observation.route_px.items()},
            contrast=bool(env.contrast), wire_mm=wire,
            target_point_mm=target_point, target=self.target, step_index=self.steps,
            sim_time_s=float(env.data.time), inserted_mm=float(env.inserted_mm()),
            rotation_deg=float(env.rotation_deg()), tip_force_n=float(self.tip_force_n),
            distance_to_target_mm=float(np.linalg.norm(wire[0] - target_point)),
        )
        self._new_state.set()  # the fluoroscope shows a new wire state at once (the policy waits for it)

    def tick(self, action: np.ndarray | None, source: str = "operator") -> TickResult:
        """One physics step with `action` (2,) in [-1, 1] through the safety layer (None = hold still)."""
        warning = None
        moving = action is not None and bool(np.any(action))
        commanded = action is not None  # a policy's zero action still steps the physics (lockstep)
        if moving:
            try:
                self.robot.move_action((float(action[0]), float(action[1])), source=source)
            except (OSError, RuntimeError, ValueError) as error:  # RobotFault and the like: reported
                warning = f"simulated robot refused the move: {error}"
        self.still_ticks = 0 if commanded else self.still_ticks + 1
        # After motion the wire settles for a few steps; then physics pauses until the next move.
        self.sim_robot.step_when_idle = self.still_ticks <= self.config.settle_ticks
        stepped = None
        if not self.done:
            try:
                stepped = self.sim_robot.tick()
            except (OSError, RuntimeError) as error:
                warning = f"simulator step failed: {error}"
        if stepped is not None:
            observation, done, info = stepped
            self.steps += 1
            self.tip_force_n = float(info.tip_force_n)
            if done:
                self.done = True
                self.success = bool(info.success)
                self.reason = info.reason
                warning = f"simulator episode ended: {info.reason}" + (" (target reached)" if self.success else "")
            self._snap(observation)
        snap = self.snapshot
        status = self.robot.status()
        state = "Jog" if stepped is not None and moving and status.state == "Idle" else status.state
        return self._tick_result(
            status, warning, state=state, advance_mm=snap.inserted_mm, rotate_deg=snap.rotation_deg,
            target=self.target, distance_to_target_mm=snap.distance_to_target_mm, tip_force_n=snap.tip_force_n,
            episode_done=self.done, episode_success=self.success,
        )

    # --- fluoroscope (its own thread) ------------------------------------------------------------------
    def render_frame(self) -> FrameMsg:
        snap = self.snapshot
        key = (self._episode, snap.step_index)
        if key != self._published_step and snap.step_images:
            self._published_step = key  # the env's own frame of this step, once
            images, target_px = snap.step_images, snap.step_target_px
        else:
            views = snap.renderer.render(snap.wire_mm, contrast=snap.contrast, rng=snap.rng)
            images = {name: view.image for name, view in views.items()}
            target_px = {name: np.asarray(snap.renderer.target_px(name, snap.target_point_mm), float)
                         for name in views}
        self._frame_id += 1
        return FrameMsg(
            frame_id=self._frame_id,
            acquired_s=time.monotonic(),
            images=images,
            target=snap.target,
            target_px=target_px,
            route_px=snap.route_px,
            distance_to_target_mm=snap.distance_to_target_mm,
            inserted_mm=snap.inserted_mm,
            rotation_deg=snap.rotation_deg,
            tip_force_n=snap.tip_force_n,
            sim_time_s=snap.sim_time_s,
            step_index=snap.step_index,
        )

    def _step_frame_pending(self) -> bool:
        snap = self.snapshot
        return bool(snap.step_images) and (self._episode, snap.step_index) != self._published_step

    def start_frames(self, publish, shutdown, request=None) -> None:
        """Acquire frames until `shutdown` is set; `publish(FrameMsg)` must not block.

        request None: free-running at `fluoro_fps`. request (a console.signals.WakeFlag the model sets when
        it wants the next frame): one frame per request, at most `fluoro_fps` a second; a physics step's own
        frame goes out as soon as it is wanted.
        """
        if not self.config.publish_frames:
            return
        period_s = 1.0 / self.config.fluoro_fps

        def acquire() -> None:
            self._new_state.clear()
            try:
                publish(self.render_frame())
            except Exception as error:  # noqa: BLE001 - a failed render is reported, the loop goes on
                publish(WorkerEvent("control", "warning", f"fluoroscopy render failed: {error}"))

        def free_running() -> None:
            next_s = time.monotonic()
            while not shutdown.is_set():
                acquire()
                next_s += period_s
                delay = next_s - time.monotonic()
                if delay <= 0 or self._new_state.wait(delay):
                    next_s = time.monotonic()  # behind, or a physics step just ended: acquire now

        def on_demand() -> None:
            last_s = -1e9
            while not shutdown.is_set():
                if not request.wait(timeout=0.1):
                    continue  # nobody wants a frame yet
                delay = last_s + period_s - time.monotonic()
                if delay > 0 and not self._step_frame_pending():
                    self._new_state.wait(delay)  # the rate cap; a physics step ending meanwhile is shown at once
                request.clear()  # cleared before acquiring: a request made while rendering is not lost
                last_s = time.monotonic()
                acquire()

        target = free_running if request is None else on_demand
        self._frame_thread = threading.Thread(target=target, name="fluoroscope", daemon=True)
        self._frame_thread.start()

    def stop_now(self) -> bool:
        """From the stop watcher thread: drop all queued motion at once. A physics step already running
        finishes (it cannot be cut), so the loop acknowledges the stop when that step has ended."""
        self.robot.stop(source="STOP")
        return False

    def stop(self) -> None:
        self.robot.stop(source="STOP")

    def close(self) -> None:
        if self._frame_thread is not None:
            self._frame_thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self.robot.disconnect()


def sim_safety_config(rate_hz: float):
    """Safety limits for the simulated robot: full steps at the control rate pass (x1.5 for jitter)."""
    from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
    from hardware.safety import SafetyConfig

    return SafetyConfig(max_advance_speed_mm_s=1.5 * MAX_ADVANCE_MM_PER_STEP * rate_hz,
                        max_rotate_speed_deg_s=1.5 * MAX_ROTATE_DEG_PER_STEP * rate_hz)


class RobotPlant(_SafetyPlant):
    """A real robot (GRBL) behind the safety layer; frames come from another source."""

    lockstep = False
    steps = 0

    def __init__(self, config: ControlConfig) -> None:
        from hardware.grbl.driver import GrblRobot

        self.config = config
        robot = GrblRobot(config.serial_port)
        self.robot = _wrap_safety(robot, config)
        self.robot.connect()
        self._safety_seen_s = -1e18
        self._lock = threading.Lock()

    def new_episode(self, seed: int, target: str, wire: str) -> None:
        raise ValueError("a new simulator episode needs --robot sim")

    def start_frames(self, publish, shutdown, request=None) -> None:
        pass  # frames come from the console's frame source

    def tick(self, action: np.ndarray | None, source: str = "operator") -> TickResult:
        warning = None
        if action is not None and np.any(action):
            try:
                self.robot.move_action((float(action[0]), float(action[1])), source=source)
            except Exception as error:  # noqa: BLE001 - alarm, lost port...: reported, the loop goes on
                warning = f"robot refused the move: {error}"
        try:
            status = self.robot.status()
        except Exception as error:  # noqa: BLE001
            return TickResult(connected=False, state="Disconnected", advance_mm=None, rotate_deg=None,
                              position_known=False, alarm=None, warning=f"robot status failed: {error}")
        return self._tick_result(status, warning, state=status.state, advance_mm=status.advance_mm,
                                 rotate_deg=status.rotate_deg, position_known=status.position_known)

    def stop_now(self) -> bool:
        # GRBL's realtime jog cancel may be written from any thread; the driver serialises its writes and
        # returns once GRBL has left Jog (escalating to a soft reset if it does not).
        self.robot.stop(source="STOP")
        return True

    def stop(self) -> None:
        self.robot.stop(source="STOP")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.robot.stop()
        self.robot.disconnect()


def _wrap_safety(robot, config: ControlConfig):
    """Put hardware.safety's layer (clamps, rate limit, watchdog) between the loop and the robot."""
    from hardware.safety import SafetyLayer

    return SafetyLayer(robot)


def safety_warnings(layer, since_s: float) -> tuple[list[str], float]:
    """Travel-limit / watchdog / dropped-move events of a hardware.safety.SafetyLayer newer than `since_s`."""
    events = [e for e in list(getattr(layer, "events", [])) if e.time_s > since_s]
    texts = [f"safety layer: {e.kind} ({e.source}): {e.detail}" for e in events
             if e.kind in ("limit", "watchdog", "dropped")]
    return texts, max([since_s] + [e.time_s for e in events])


def _opt_float(value) -> float | None:
    return None if value is None else float(value)


def make_plant(config: ControlConfig):
    if config.plant_factory is not None:
        return config.plant_factory(config)
    if config.robot == "sim":
        return SimPlant(config)
    return RobotPlant(config)


def _put_latest(q: mp.Queue, item) -> bool:
    """Put without blocking; when the queue is full drop its oldest item (stale frames go first)."""
    for _ in range(3):
        try:
            q.put_nowait(item)
            return True
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                q.get_nowait()
    return False


def _put_nowait(q: mp.Queue, item) -> None:
    with contextlib.suppress(queue.Full):
        q.put_nowait(item)


@dataclass
class ControlChannels:
    """Everything the control process shares with the others (all picklable for spawn)."""

    commands: object  # mp.Queue of MoveRequest / CancelMoves / NewEpisode / ResetStop / Shutdown (bounded)
    status: object  # mp.Queue of ControlStatus (bounded, oldest dropped)
    events: object  # mp.Queue of StopAck / WorkerEvent (bounded, never dropped while there is room)
    frames: object  # mp.Queue of FrameMsg to the inference worker (bounded, oldest dropped)
    stop_event: object  # console.signals.StopSignal: STOP requested (latched until the GUI clears it)
    stop_time: object  # RawValue("d"): monotonic time STOP was requested (= stop_event.set_time)
    shutdown: object  # console.signals.SharedFlag: leave the loop
    position: object  # RawArray("d", 3): advance_mm, rotate_deg, known (read by the inference worker)
    frame_request: object = None  # console.signals.WakeFlag: the model wants the next frame (frames_on_demand)


def make_channels(ctx=None, frame_queue_size: int = 2) -> ControlChannels:
    ctx = ctx or mp.get_context("spawn")
    stop = StopSignal(ctx)
    return ControlChannels(
        commands=ctx.Queue(maxsize=64),
        status=ctx.Queue(maxsize=32),
        events=ctx.Queue(maxsize=256),
        frames=ctx.Queue(maxsize=frame_queue_size),
        stop_event=stop,
        stop_time=stop.set_time,
        shutdown=SharedFlag(ctx),
        position=ctx.RawArray("d", 3),
        frame_request=WakeFlag(ctx),
    )


class ControlLoop:
    """The loop body, separated from the process entry so it can be exercised in-process too."""

    def __init__(self, config: ControlConfig, channels: ControlChannels) -> None:
        self.config = config
        self.commands = channels.commands
        self.status_out = channels.status
        self.events_out = channels.events
        self.frames_out = channels.frames
        self.stop_event = channels.stop_event
        self.stop_time = channels.stop_time
        self.shutdown_event = channels.shutdown
        self.position = channels.position
        self.frame_request = channels.frame_request if config.frames_on_demand else None
        self.latched = False
        self._latch_lock = threading.Lock()
        self._ack_pending: float | None = None  # seen_s of a STOP the loop still has to acknowledge
        self._pending: MoveRequest | None = None  # newest move request not used yet
        self._last_policy_s = -1e9  # when the last policy move was applied (lockstep autonomy)
        self.plant = None
        self.tick = 0

    # --- stop path -----------------------------------------------------------------------------------
    def _watch_stop(self) -> None:
        """Sees STOP within milliseconds, whatever the loop is doing, and stops a real robot at once."""
        while not self.shutdown_event.is_set():
            if not self.stop_event.wait(timeout=0.05):
                continue
            with self._latch_lock:
                if self.latched:
                    seen = None
                else:
                    self.latched = True
                    seen = time.monotonic()
            if seen is None:
                time.sleep(0.005)
                continue
            stopped_now = False
            try:
                stopped_now = bool(self.plant.stop_now())
            except Exception as error:  # noqa: BLE001 - report, the loop still refuses moves
                _put_nowait(self.events_out, WorkerEvent("control", "error", f"robot stop failed: {error}"))
            if stopped_now:
                _put_nowait(self.events_out, StopAck(float(self.stop_time.value), seen, time.monotonic()))
            else:
                self._ack_pending = seen  # the loop acks when the in-flight tick has ended

    def _check_stop_in_loop(self) -> None:
        if self.stop_event.is_set():
            with self._latch_lock:
                if not self.latched:
                    self.latched = True
                    self._ack_pending = time.monotonic()

    # --- commands ------------------------------------------------------------------------------------
    def _drain_commands(self) -> None:
        while True:
            try:
                command = self.commands.get_nowait()
            except queue.Empty:
                return
            if isinstance(command, MoveRequest):
                self._pending = command
            elif isinstance(command, CancelMoves):
                if self._pending is not None and self._pending.source in command.sources:
                    self._pending = None
                if "policy" in command.sources:
                    self._last_policy_s = -1e9  # no policy answer to wait for any more
            elif isinstance(command, NewEpisode):
                try:
                    self.plant.new_episode(command.seed, command.target, command.wire)
                    self._pending = None
                    _put_nowait(self.events_out, WorkerEvent(
                        "control", "info", f"new episode: seed {command.seed}, target {command.target.upper()}"))
                except (ValueError, RuntimeError) as error:
                    _put_nowait(self.events_out, WorkerEvent("control", "warning", str(error)))
            elif isinstance(command, ResetStop):
                with self._latch_lock:
                    if not self.stop_event.is_set():
                        self.latched = False
            elif isinstance(command, Shutdown):
                self.shutdown_event.set()

    def _take_move(self, now: float) -> MoveRequest | None:
        """The newest usable move request (used once), or None (hold still)."""
        self._drain_commands()
        if getattr(self.plant, "lockstep", False) and now - self._last_policy_s < 1.0:
            # Autonomy on the simulator: wait (briefly) for the policy's answer to the last step's frame,
            # so the policy sees every step as in `splineformer navigate`. Operator input ends the wait.
            deadline = now + self.config.policy_wait_s
            while not self.latched and not self.shutdown_event.is_set():
                request = self._pending
                if request is not None and (request.source != "policy" or request.step_index is None
                                            or request.step_index >= self.plant.steps):
                    break
                if time.monotonic() >= deadline:
                    break
                self.stop_event.wait(0.003)
                self._check_stop_in_loop()
                self._drain_commands()
        request, self._pending = self._pending, None
        if request is None or time.monotonic() - request.sent_s > self.config.max_command_age_s:
            return None
        if request.source == "policy" and request.step_index is not None and request.step_index < self.plant.steps:
            return None  # an answer to an older frame than the wire's current state
        return request

    def _publish(self, item) -> None:
        if isinstance(item, FrameMsg):
            _put_latest(self.frames_out, item)
        else:
            _put_nowait(self.events_out, item)

    def run(self) -> None:
        self.plant = make_plant(self.config)
        rate = self.config.rate_hz or getattr(self.plant, "default_rate_hz", None) or 20.0
        _put_nowait(self.events_out, WorkerEvent("control", "ready", f"robot {self.config.robot} ready, {rate:.0f} Hz"))
        watcher = threading.Thread(target=self._watch_stop, name="stop-watcher", daemon=True)
        watcher.start()
        if self.frame_request is not None:
            self.plant.start_frames(self._publish, self.shutdown_event, request=self.frame_request)
        else:
            self.plant.start_frames(self._publish, self.shutdown_event)
        period_s = 1.0 / rate
        next_tick = time.monotonic()
        rate_hz = 0.0
        mean_dt = None
        last_tick_start = None
        try:
            parent = mp.parent_process()
            while not self.shutdown_event.is_set():
                start = time.monotonic()
                if parent is not None and not parent.is_alive():
                    _put_nowait(self.events_out, WorkerEvent("control", "error", "the console process died"))
                    break  # the finally block stops the robot
                if last_tick_start is not None:  # average the period, not its inverse (one short tick is no spike)
                    dt = start - last_tick_start
                    mean_dt = dt if mean_dt is None else 0.9 * mean_dt + 0.1 * dt
                    rate_hz = 1.0 / mean_dt if mean_dt > 0 else 0.0
                last_tick_start = start
                self._check_stop_in_loop()
                if self.latched:
                    self._drain_commands()  # ResetStop / NewEpisode still count; moves are dropped below
                    self._pending = None
                    request = None
                else:
                    request = self._take_move(start)
                self._check_stop_in_loop()
                action, source = None, "none"
                if request is not None and not self.latched:
                    action = np.clip(np.asarray(request.action, dtype=np.float64), -1.0, 1.0)  # (2,)
                    source = request.source
                    if source == "policy":
                        self._last_policy_s = time.monotonic()
                    elif source == "operator":
                        self._last_policy_s = -1e9
                if self.latched:
                    self._last_policy_s = -1e9
                work_start = time.monotonic()
                result = self.plant.tick(action, source)
                if self._ack_pending is not None:
                    seen, self._ack_pending = self._ack_pending, None
                    self.plant.stop()
                    _put_nowait(self.events_out, StopAck(float(self.stop_time.value), seen, time.monotonic()))
                if result.frame is not None:
                    _put_latest(self.frames_out, result.frame)
                if result.advance_mm is not None and result.rotate_deg is not None:
                    self.position[0], self.position[1], self.position[2] = result.advance_mm, result.rotate_deg, 1.0
                else:
                    self.position[2] = 0.0
                self.tick += 1
                applied = (0.0, 0.0) if action is None else (float(action[0]), float(action[1]))
                _put_latest(self.status_out, ControlStatus(
                    tick=self.tick, time_s=time.monotonic(), connected=result.connected, state=result.state,
                    advance_mm=result.advance_mm, rotate_deg=result.rotate_deg,
                    position_known=result.position_known, alarm=result.alarm, stopped=self.latched,
                    applied_action=applied, applied_source=source, tick_ms=(time.monotonic() - work_start) * 1e3,
                    rate_hz=rate_hz, target=result.target, distance_to_target_mm=result.distance_to_target_mm,
                    tip_force_n=result.tip_force_n, episode_done=result.episode_done,
                    episode_success=result.episode_success, warning=result.warning,
                    tick_started_s=work_start, step_index=getattr(self.plant, "steps", None),
                ))
                next_tick += period_s
                delay = next_tick - time.monotonic()
                if delay > 0:
                    self.shutdown_event.wait(timeout=delay, poll_s=0.02)  # STOP has its own watcher
                else:
                    next_tick = time.monotonic()  # fell behind: do not try to catch up with a burst
        finally:
            with contextlib.suppress(Exception):
                self.plant.stop()
            with contextlib.suppress(Exception):
                self.plant.close()


def control_main(config: ControlConfig, channels: ControlChannels) -> None:
    """Process entry point (spawn). Any failure is reported on the events queue before the process exits."""
    status_out = channels.events
    leave_on_signals(channels.shutdown)
    try:
        ControlLoop(config, channels).run()
    except BaseException as error:  # noqa: BLE001 - the GUI must learn why the robot process died
        detail = "".join(traceback.format_exception_only(type(error), error)).strip()
        with contextlib.suppress(Exception):
            status_out.put(WorkerEvent("control", "error", f"control process failed: {detail}"), timeout=1.0)
        if os.environ.get("SPLINEFORMER_DEBUG"):
            traceback.print_exc()
        raise SystemExit(1) from None
