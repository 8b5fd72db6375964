"""The control loop and the control process's entry point (`control_main`, started with spawn).

Each tick applies at most one move: the newest request not older than `max_command_age_s` (a watchdog:
when requests stop coming, the robot stops). A move request is used once, and dropped unapplied when a
CancelMoves for its source comes after it (the mode that allowed it has ended). While the STOP latch is set,
moves are dropped until the GUI clears the STOP flag and sends ResetStop.
A plant's `latch` (a robot reset, a position jump, a lost cable) latches STOP the same way, with its message
(WorkerEvent "stop"); ResetStop is refused while the plant's position is lost. RobotAction goes to the plant.
A HaltRobot stops the robot without latching (the controlling browser was lost). The main loop stamps the
channels' heartbeat on every tick, so the console sees a hung loop (console.liveness).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import threading
import time

import numpy as np

from console.control.channels import ControlChannels, put_latest, put_nowait
from console.control.config import ControlConfig
from console.control.grbl_plant import GrblPlant
from console.control.sim_plant import SimPlant
from console.liveness import NEW_EPISODE_PAUSE_S
from console.messages import (
    CancelMoves,
    ControlStatus,
    FrameMsg,
    HaltRobot,
    LiveFrame,
    MoveRequest,
    NewEpisode,
    ResetStop,
    RobotAction,
    Shutdown,
    StopAck,
    WorkerEvent,
)
from console.signals import run_worker


def make_plant(config: ControlConfig):
    """The plant `config` asks for: a test's factory, the simulator, or the GRBL robot."""
    if config.plant_factory is not None:
        return config.plant_factory(config)
    if config.robot == "sim":
        return SimPlant(config)
    return GrblPlant(config)


class TickRateMeter:
    """The measured control rate: the inverse of the running mean tick period (one short tick is no spike)."""

    def __init__(self) -> None:
        self.rate_hz = 0.0
        self._mean_period_s: float | None = None
        self._last_start_s: float | None = None

    def tick(self, start_s: float) -> float:
        if self._last_start_s is not None:
            period_s = start_s - self._last_start_s
            self._mean_period_s = period_s if self._mean_period_s is None else 0.9 * self._mean_period_s + 0.1 * period_s
            self.rate_hz = 1.0 / self._mean_period_s if self._mean_period_s > 0 else 0.0
        self._last_start_s = start_s
        return self.rate_hz


class ControlLoop:
    """The loop body, separated from the process entry so it can be exercised in-process too."""

    def __init__(self, config: ControlConfig, channels: ControlChannels) -> None:
        self.config = config
        self.commands = channels.commands
        self.status_out = channels.status
        self.events_out = channels.events
        self.frames_out = channels.frames
        self.display_out = channels.display_frames  # every frame, for the screen (None: nobody shows them)
        self.stop_event = channels.stop_event
        self.stop_time = channels.stop_time
        self.shutdown_event = channels.shutdown
        self.position = channels.position
        self.frame_request = channels.frame_request if config.frames_on_demand else None
        self.heartbeat = channels.heartbeat  # stamped by the main loop only (console.liveness)
        self.halts = 0  # HaltRobot messages carried out
        self.halted_s = 0.0  # when the last one had stopped the robot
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
                put_nowait(self.events_out, WorkerEvent("control", "error", f"robot stop failed: {error}"))
            if stopped_now:
                put_nowait(self.events_out, StopAck(float(self.stop_time.value), seen, time.monotonic()))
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
            elif isinstance(command, HaltRobot):
                self._halt()
            elif isinstance(command, NewEpisode):
                try:
                    if self.heartbeat is not None:  # seconds of MuJoCo and renderer setup (robot IDLE)
                        self.heartbeat.pause(NEW_EPISODE_PAUSE_S)
                    self.plant.new_episode(command.seed, command.target, command.wire)
                    self._pending = None
                    put_nowait(self.events_out, WorkerEvent(
                        "control", "info", f"new episode: seed {command.seed}, target {command.target.upper()}"))
                except (ValueError, RuntimeError) as error:
                    put_nowait(self.events_out, WorkerEvent("control", "warning", str(error)))
            elif isinstance(command, ResetStop):
                lost = getattr(self.plant, "position_lost", None)
                if lost:  # the GUI refuses this too: the origin must be set again first
                    put_nowait(self.events_out, WorkerEvent("control", "warning", f"reset refused: {lost}"))
                    continue
                with self._latch_lock:
                    if not self.stop_event.is_set():
                        self.latched = False
            elif isinstance(command, RobotAction):
                action = getattr(self.plant, "robot_action", None)
                if action is None:
                    put_nowait(self.events_out, WorkerEvent("control", "warning",
                                                            f"{command.name.replace('_', ' ')} needs --robot grbl"))
                else:
                    action(command.name, lambda kind, text: put_nowait(
                        self.events_out, WorkerEvent("control", kind, text)))
            elif isinstance(command, Shutdown):
                self.shutdown_event.set()

    def _halt(self) -> None:
        """HaltRobot: drop the pending move and stop the robot now (GRBL: jog cancel), without latching."""
        self._pending = None
        self._last_policy_s = -1e9
        try:
            self.plant.stop_now()
        except Exception as error:  # noqa: BLE001 - shown; the GUI has already left the moving modes
            put_nowait(self.events_out, WorkerEvent("control", "warning", f"robot halt failed: {error}"))
        self.halts += 1
        self.halted_s = time.monotonic()

    def _latch_fault(self, message: str) -> None:
        """The plant lost the robot's position (a reset, a lost cable): latch STOP as a STOP press does, stop
        the robot, and tell the console (WorkerEvent "stop": it shows STOPPED with `message`)."""
        with self._latch_lock:
            self.latched = True
        self._pending = None
        self._last_policy_s = -1e9
        self.stop_event.set()  # the GUI's Reset stop clears it, as after a STOP press
        with contextlib.suppress(Exception):
            self.plant.stop()
        put_nowait(self.events_out, WorkerEvent("control", "stop", message))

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
                self._beat()  # still the main loop: waiting for the policy is not a hang
                self._check_stop_in_loop()
                self._drain_commands()
        request, self._pending = self._pending, None
        if request is None or time.monotonic() - request.sent_s > self.config.max_command_age_s:
            return None
        if request.source == "policy" and request.step_index is not None and request.step_index < self.plant.steps:
            return None  # an answer to an older frame than the wire's current state
        return request

    def _publish(self, item) -> None:
        """A plant's frame (FrameMsg: for the model and the screen; LiveFrame: the screen only) or event."""
        if isinstance(item, FrameMsg):
            put_latest(self.frames_out, item)
            self._show(LiveFrame(item))
        elif isinstance(item, LiveFrame):
            self._show(item)
        else:
            put_nowait(self.events_out, item)

    def _show(self, live: LiveFrame) -> None:
        if self.display_out is not None:
            put_latest(self.display_out, live)

    def run(self) -> None:
        self.plant = make_plant(self.config)
        rate_hz = self.config.rate_hz or getattr(self.plant, "default_rate_hz", None) or 20.0
        self._beat()
        put_nowait(self.events_out, WorkerEvent("control", "ready", f"robot {self.config.robot} ready, {rate_hz:.0f} Hz"))
        watcher = threading.Thread(target=self._watch_stop, name="stop-watcher", daemon=True)
        watcher.start()
        if self.frame_request is not None:
            self.plant.start_frames(self._publish, self.shutdown_event, request=self.frame_request)
        else:
            self.plant.start_frames(self._publish, self.shutdown_event)
        period_s = 1.0 / rate_hz
        next_tick_s = time.monotonic()
        rate_meter = TickRateMeter()
        try:
            parent = mp.parent_process()
            while not self.shutdown_event.is_set():
                tick_start_s = time.monotonic()
                self._beat()
                if parent is not None and not parent.is_alive():
                    put_nowait(self.events_out, WorkerEvent("control", "error", "the console process died"))
                    break  # the finally block stops the robot
                self._run_one_tick(tick_start_s, rate_meter.tick(tick_start_s))
                next_tick_s += period_s
                delay_s = next_tick_s - time.monotonic()
                if delay_s > 0:
                    self.shutdown_event.wait(timeout=delay_s, poll_s=0.02)  # STOP has its own watcher
                else:
                    next_tick_s = time.monotonic()  # fell behind: do not try to catch up with a burst
        finally:
            with contextlib.suppress(Exception):
                self.plant.stop()
            with contextlib.suppress(Exception):
                self.plant.close()

    def _beat(self) -> None:
        if self.heartbeat is not None:
            self.heartbeat.beat()

    def _run_one_tick(self, tick_start_s: float, measured_rate_hz: float) -> None:
        """Take at most one move, tick the plant with it, acknowledge a pending STOP, publish the status."""
        self._check_stop_in_loop()
        if self.latched:
            self._drain_commands()  # ResetStop / NewEpisode still count; moves are dropped below
            self._pending = None
            request = None
        else:
            request = self._take_move(tick_start_s)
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
        work_start_s = time.monotonic()
        result = self.plant.tick(action, source)
        if self._ack_pending is not None:
            seen, self._ack_pending = self._ack_pending, None
            self.plant.stop()
            put_nowait(self.events_out, StopAck(float(self.stop_time.value), seen, time.monotonic()))
        if getattr(result, "latch", None):
            self._latch_fault(result.latch)
        for note in getattr(result, "notes", ()):
            put_nowait(self.events_out, WorkerEvent("control", "warning", note))
        if result.frame is not None:
            put_latest(self.frames_out, result.frame)
            self._show(LiveFrame(result.frame))
        if result.advance_mm is not None and result.rotate_deg is not None:
            self.position[0], self.position[1], self.position[2] = result.advance_mm, result.rotate_deg, 1.0
        else:
            self.position[2] = 0.0
        self.tick += 1
        applied = (0.0, 0.0) if action is None else (float(action[0]), float(action[1]))
        put_latest(self.status_out, ControlStatus(
            tick=self.tick, time_s=time.monotonic(), connected=result.connected, state=result.state,
            advance_mm=result.advance_mm, rotate_deg=result.rotate_deg,
            position_known=result.position_known, alarm=result.alarm, stopped=self.latched,
            applied_action=applied, applied_source=source, tick_ms=(time.monotonic() - work_start_s) * 1e3,
            rate_hz=measured_rate_hz, target=result.target, distance_to_target_mm=result.distance_to_target_mm,
            tip_force_n=result.tip_force_n, episode_done=result.episode_done,
            episode_success=result.episode_success, warning=result.warning,
            tick_started_s=work_start_s, step_index=getattr(self.plant, "steps", None),
            position_lost=getattr(result, "position_lost", None),
            halts=self.halts, halted_s=self.halted_s,
        ))


def control_main(config: ControlConfig, channels: ControlChannels) -> None:
    """Process entry point (spawn). Any failure is reported on the events queue before the process exits."""
    set_control_threads()
    run_worker(lambda: ControlLoop(config, channels).run(), channels, "control", "control process failed")


def set_control_threads() -> None:
    """One OpenCV thread for the simulator's renderer: on a 2-core machine the shape model (the inference
    worker, InferenceConfig.torch_threads) keeps one core and this process and the web server share the other,
    instead of OpenCV's pool spreading each render over both (docs/results.md, benchmarks/model_threads.py)."""
    import cv2

    cv2.setNumThreads(1)
