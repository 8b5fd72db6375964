"""The robot's control loop, in its own process (multiprocessing, spawn).

This process owns the robot (simulated or GRBL) behind the safety layer, and for the simulator it owns the
environment too: it steps the physics and publishes the rendered frames. Nothing else touches the robot.

    GUI --MoveRequest/NewEpisode/ResetStop/Shutdown--> command queue (bounded) --> control loop
    GUI --STOP--> multiprocessing.Event (+ the time it was set) --> stop watcher thread + every tick
    control loop --ControlStatus/StopAck/WorkerEvent--> status queue --> GUI
    control loop --FrameMsg--> frame queue (bounded, stale frames dropped) --> inference worker

Each tick applies at most one move: the newest request not older than `max_command_age_s` (a watchdog:
when requests stop coming, the robot stops). A move request is used once. While the STOP latch is set,
moves are dropped until the GUI clears the Event and sends ResetStop.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import threading
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from console.messages import (
    ControlStatus,
    FrameMsg,
    MoveRequest,
    NewEpisode,
    ResetStop,
    Shutdown,
    StopAck,
    WorkerEvent,
)

ROBOT_KINDS = ("sim", "grbl")


@dataclass(frozen=True)
class ControlConfig:
    """How the control process runs. Validated on creation."""

    robot: str = "sim"  # "sim" (the MuJoCo simulator's wire) or "grbl" (the real robot on a serial port)
    serial_port: str | None = None  # serial device of the GRBL robot (required for robot="grbl")
    rate_hz: float = 20.0  # control ticks per second (one simulator step or one robot move per tick)
    max_command_age_s: float = 0.3  # move requests older than this are ignored (watchdog)
    publish_frames: bool = True  # simulator only: render and publish frames (False when another source is used)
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
        if not 1.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"control rate_hz must be within 1..200, got {self.rate_hz}")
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


class SimPlant:
    """The simulator: a NavigationEnv stepped once per tick with the tick's action (zero when idle).

    The env is the simulated robot and the simulated fluoroscope at once; after an episode ends the last
    frame is republished (so the operator keeps seeing it) and the wire is not moved until a NewEpisode.
    """

    def __init__(self, config: ControlConfig) -> None:
        from hardware.sim.env import EnvConfig, NavigationEnv

        self.config = config
        self.env = NavigationEnv(EnvConfig(**config.env_options))
        self.frame_id = 0
        self.target = config.target
        self.done = False
        self.success = False
        self.observation = None
        self.sim_time_s = 0.0
        self.new_episode(config.seed, config.target, config.wire)

    def new_episode(self, seed: int, target: str, wire: str) -> None:
        self.observation = self.env.reset(seed=seed, target=target, wire=wire)
        self.target = target
        self.done = False
        self.success = False
        self.sim_time_s = 0.0

    def tick(self, action: np.ndarray | None) -> TickResult:
        """Step the physics once with `action` (2,) in [-1, 1] (None = hold still) and render."""
        warning = None
        if not self.done:
            obs, done, info = self.env.step(np.zeros(2) if action is None else np.asarray(action, float))
            self.observation = obs
            self.sim_time_s = float(getattr(info, "time_s", self.sim_time_s))
            if done:
                self.done = True
                self.success = bool(getattr(info, "success", False))
                reason = getattr(info, "reason", None) or ("target reached" if self.success else "episode ended")
                warning = f"simulator episode ended: {reason}"
        obs = self.observation
        self.frame_id += 1
        frame = None
        if self.config.publish_frames:
            frame = FrameMsg(
                frame_id=self.frame_id,
                acquired_s=time.monotonic(),
                images={k: np.asarray(v) for k, v in obs.images.items()},
                target=self.target,
                target_px={k: np.asarray(v, float) for k, v in (obs.target_px or {}).items()},
                distance_to_target_mm=_opt_float(obs.distance_to_target_mm),
                inserted_mm=_opt_float(obs.inserted_mm),
                rotation_deg=_opt_float(obs.rotation_deg),
                tip_force_n=_opt_float(obs.tip_force_n),
                sim_time_s=self.sim_time_s,
            )
        return TickResult(
            connected=True,
            state="Done" if self.done else ("Jog" if action is not None and np.any(action) else "Idle"),
            advance_mm=_opt_float(obs.inserted_mm),
            rotate_deg=_opt_float(obs.rotation_deg),
            frame=frame,
            target=self.target,
            distance_to_target_mm=_opt_float(obs.distance_to_target_mm),
            tip_force_n=_opt_float(obs.tip_force_n),
            episode_done=self.done,
            episode_success=self.success,
            warning=warning,
        )

    def stop_now(self) -> bool:
        """Called from the stop watcher thread. The env is not thread-safe: the loop stops it at the tick."""
        return False

    def stop(self) -> None:
        pass  # the simulated wire only moves inside tick(); nothing is queued

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if close is not None:
            close()


class RobotPlant:
    """A real robot (GRBL) behind the safety layer; frames come from another source."""

    def __init__(self, config: ControlConfig) -> None:
        from hardware.grbl import GrblRobot

        self.config = config
        robot = GrblRobot(config.serial_port)
        self.robot = _wrap_safety(robot, config)
        self.robot.connect()
        self._lock = threading.Lock()

    def new_episode(self, seed: int, target: str, wire: str) -> None:
        raise ValueError("a new simulator episode needs --robot sim")

    def tick(self, action: np.ndarray | None) -> TickResult:
        if action is not None and np.any(action):
            self.robot.move_action((float(action[0]), float(action[1])))
        status = self.robot.status()
        return TickResult(
            connected=status.connected,
            state=status.state,
            advance_mm=status.advance_mm,
            rotate_deg=status.rotate_deg,
            position_known=status.position_known,
            alarm=status.alarm,
        )

    def stop_now(self) -> bool:
        # GRBL's realtime jog cancel may be written from any thread; the driver serialises its writes.
        self.robot.stop()
        return True

    def stop(self) -> None:
        self.robot.stop()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.robot.stop()
        self.robot.disconnect()


def _wrap_safety(robot, config: ControlConfig):
    """Put hardware.safety's layer (clamps, rate limit, watchdog, latching e-stop) between us and the robot."""
    from hardware import safety

    wrapper = getattr(safety, "SafeRobot", None) or getattr(safety, "SafetyLayer", None)
    if wrapper is None:
        raise ImportError("hardware.safety has no SafeRobot/SafetyLayer")
    return wrapper(robot)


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

    commands: object  # mp.Queue of MoveRequest / NewEpisode / ResetStop / Shutdown (bounded)
    status: object  # mp.Queue of ControlStatus (bounded, oldest dropped)
    events: object  # mp.Queue of StopAck / WorkerEvent (bounded, never dropped while there is room)
    frames: object  # mp.Queue of FrameMsg to the inference worker (bounded, oldest dropped)
    stop_event: object  # mp.Event: STOP requested (latched until the GUI clears it)
    stop_time: object  # mp.Value("d"): monotonic time STOP was requested
    shutdown: object  # mp.Event: leave the loop
    position: object  # mp.Array("d", 3): advance_mm, rotate_deg, known (read by the inference worker)


def make_channels(ctx=None, frame_queue_size: int = 2) -> ControlChannels:
    ctx = ctx or mp.get_context("spawn")
    return ControlChannels(
        commands=ctx.Queue(maxsize=64),
        status=ctx.Queue(maxsize=32),
        events=ctx.Queue(maxsize=256),
        frames=ctx.Queue(maxsize=frame_queue_size),
        stop_event=ctx.Event(),
        stop_time=ctx.Value("d", 0.0),
        shutdown=ctx.Event(),
        position=ctx.Array("d", 3),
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
        self.latched = False
        self._latch_lock = threading.Lock()
        self._ack_pending = False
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
                    time.sleep(0.005)
                    continue
                self.latched = True
            stopped_now = False
            try:
                stopped_now = bool(self.plant.stop_now())
            except Exception as error:  # noqa: BLE001 - report, the loop still refuses moves
                _put_nowait(self.events_out, WorkerEvent("control", "error", f"robot stop failed: {error}"))
            if stopped_now:
                _put_nowait(self.events_out, StopAck(float(self.stop_time.value), time.monotonic()))
            else:
                self._ack_pending = True  # the loop acks at the end of the in-flight tick

    def _check_stop_in_loop(self) -> None:
        if self.stop_event.is_set():
            with self._latch_lock:
                if not self.latched:
                    self.latched = True
                    self._ack_pending = True

    # --- commands ------------------------------------------------------------------------------------
    def _drain_commands(self) -> MoveRequest | None:
        newest: MoveRequest | None = None
        while True:
            try:
                command = self.commands.get_nowait()
            except queue.Empty:
                return newest
            if isinstance(command, MoveRequest):
                newest = command
            elif isinstance(command, NewEpisode):
                try:
                    self.plant.new_episode(command.seed, command.target, command.wire)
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

    def run(self) -> None:
        self.plant = make_plant(self.config)
        _put_nowait(self.events_out, WorkerEvent("control", "ready", f"robot {self.config.robot} ready"))
        watcher = threading.Thread(target=self._watch_stop, name="stop-watcher", daemon=True)
        watcher.start()
        period_s = 1.0 / self.config.rate_hz
        next_tick = time.monotonic()
        rate_hz = 0.0
        last_tick_start = None
        try:
            while not self.shutdown_event.is_set():
                start = time.monotonic()
                if last_tick_start is not None:
                    dt = start - last_tick_start
                    rate_hz = 0.9 * rate_hz + 0.1 * (1.0 / dt) if rate_hz else 1.0 / dt
                last_tick_start = start
                self._check_stop_in_loop()
                request = self._drain_commands()
                action = None
                source = "none"
                if request is not None and not self.latched and start - request.sent_s <= self.config.max_command_age_s:
                    action = np.clip(np.asarray(request.action, dtype=np.float64), -1.0, 1.0)  # (2,)
                    source = request.source
                self._check_stop_in_loop()
                if self.latched:
                    action, source = None, "none"
                result = self.plant.tick(action)
                if self._ack_pending:
                    self._ack_pending = False
                    self.plant.stop()
                    _put_nowait(self.events_out, StopAck(float(self.stop_time.value), time.monotonic()))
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
                    applied_action=applied, applied_source=source, tick_ms=(time.monotonic() - start) * 1e3,
                    rate_hz=rate_hz, target=result.target, distance_to_target_mm=result.distance_to_target_mm,
                    tip_force_n=result.tip_force_n, episode_done=result.episode_done,
                    episode_success=result.episode_success, warning=result.warning,
                ))
                next_tick += period_s
                delay = next_tick - time.monotonic()
                if delay > 0:
                    # Sleep in the stop event so a STOP wakes the loop at once.
                    self.stop_event.wait(timeout=delay) if not self.latched else time.sleep(delay)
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
    try:
        ControlLoop(config, channels).run()
    except BaseException as error:  # noqa: BLE001 - the GUI must learn why the robot process died
        detail = "".join(traceback.format_exception_only(type(error), error)).strip()
        with contextlib.suppress(Exception):
            status_out.put(WorkerEvent("control", "error", f"control process failed: {detail}"), timeout=1.0)
        traceback.print_exc()
        raise SystemExit(1) from None
