"""The operator console: a viser web app in front of the control process and the inference worker.

    browser(s) <-viser-> GUI process (this module: mode machine, overlays, status, recorder)
                            |  STOP: mp.Event (checked by the control process's watcher and every tick)
                            |  moves: bounded command queue  (operator jogs, policy actions)
                            v
                  control process (robot + safety; for the simulator also the env, which renders frames)
                            |  frames: bounded queue, stale ones dropped
                            v
                  inference worker (shape model on every plane + policy)  --results-->  GUI process

GUI callbacks only enqueue. One browser holds control, the others watch; with a passcode, a browser must
enter it before it can see or control anything. If a worker dies the robot is stopped and the console
says so.
"""

from __future__ import annotations

import contextlib
import gc
import ipaddress
import multiprocessing as mp
import queue
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from console.control_process import ControlConfig, control_main, make_channels
from console.inference_worker import (
    AttentionWanted,
    InferenceConfig,
    PolicyDriving,
    PolicyPoke,
    PolicyTarget,
    inference_main,
    make_inference_channels,
)
from console.messages import (
    CancelMoves,
    ControlStatus,
    InferenceResult,
    MoveRequest,
    NewEpisode,
    ResetStop,
    Shutdown,
    StopAck,
    WorkerEvent,
)
from console.modes import Mode, ModeMachine, Transition
from console.overlay import EncodedFrame, OverlayOptions, encode_frame, render_plane

TARGETS = ("bca", "lcca")
STALE_FRAME_STOP = "autonomy stopped: stale frame"  # both ways frames can come too slowly start with it
JOG_HZ = 20.0  # hold-to-jog callback rate; one move request per callback


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(ipaddress.ip_address(info[4][0]).is_loopback for info in socket.getaddrinfo(host, None))
        except OSError:
            return False


@dataclass(frozen=True)
class ConsoleConfig:
    """Everything `splineformer console` can set. Validated on creation."""

    source: str = "sim"  # sim | video path | image folder | capture:N (see console.sources)
    robot: str = "sim"  # sim | grbl
    serial_port: str | None = None  # GRBL serial device
    joystick: str | None = None  # None = no joystick; "" or a name/index = use a game controller
    host: str = "127.0.0.1"  # address the web server listens on
    http_port: int = 8080  # web port (viser moves to the next free one if taken; the real one is printed)
    passcode: str | None = None  # required when host is not a loopback address
    runs_dir: Path = Path("runs")  # where runs/<timestamp>.rrd recordings go
    checkpoint: str | None = None  # shape model (None = shipped in static/)
    policy_checkpoint: str | None = None  # navigation policy (None = shipped in static/)
    record: bool = True  # write a Rerun recording of the run
    control_rate_hz: float | None = None  # control ticks per second (None: simulator real time / 20 Hz GRBL)
    stale_frame_s: float = 0.5  # AUTONOMOUS stops when the newest processed frame is older than this
    min_confidence: float = 0.5  # AUTONOMOUS holds still below this EOS confidence ...
    max_bad_predictions: int = 3  # ... and stops after this many invalid/low-confidence frames in a row
    display_size_px: int = 384  # frames are shown at this height in the browser (the simulator renders 256 px;
    # 384 keeps the overlay lines crisp and cut frame -> browser by ~20 ms against 512 on the loaded 2-core box)
    seed: int = 500000  # simulator: first anatomy seed (as `navigate`: anatomies never used in training)
    target: str = "bca"  # first target
    wire: str = "angled"  # simulator wire
    image_size_px: int | None = None  # simulator: rendered frame size (None = the env's default)
    jpeg_quality: int = 85  # browser frames
    control_factories: dict = field(default_factory=dict)  # tests only: plant/predictor/policy factories

    def __post_init__(self) -> None:
        if self.robot not in ("sim", "grbl"):
            raise ValueError(f"--robot must be sim or grbl, got {self.robot!r}")
        if self.robot == "grbl" and not self.serial_port:
            raise ValueError("--robot grbl needs --serial-port")
        if not 0 <= int(self.http_port) <= 65535:
            raise ValueError(f"--http-port must be within 0..65535, got {self.http_port}")
        if not is_loopback(self.host) and not self.passcode:
            raise ValueError(f"--host {self.host} is not a loopback address: --passcode is required "
                             "(a browser must enter it before anything works)")
        if self.passcode is not None and len(self.passcode) < 4:
            raise ValueError("--passcode must be at least 4 characters")
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError("min_confidence must be within 0..1")
        if self.max_bad_predictions < 1:
            raise ValueError("max_bad_predictions must be >= 1")
        if self.source != "sim" and self.robot == "sim":
            pass  # allowed: replay a recording while the simulated robot moves (frames come from the source)

    def summary(self) -> dict:
        """The config as written once into the recording (no passcode, no test factories)."""
        out = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()
               if k not in ("control_factories", "passcode")}
        out["passcode_set"] = self.passcode is not None
        return out


@dataclass
class ClientSession:
    """One connected browser and its widgets."""

    client: object
    authenticated: bool
    handles: dict = field(default_factory=dict)
    images: dict = field(default_factory=dict)  # plane -> GuiImageHandle
    overlay: OverlayOptions = field(default_factory=OverlayOptions)
    lock: threading.Lock = field(default_factory=threading.Lock)


class ConsoleApp:
    """Owns the workers, the mode machine, the recorder and the viser server."""

    def __init__(self, config: ConsoleConfig) -> None:
        import warnings

        # A browser that just left may still get one status update queued: harmless, not worth a warning.
        warnings.filterwarnings("ignore", message="Queued a GuiUpdateMessage on a closed connection")
        self.config = config
        self.ctx = mp.get_context("spawn")
        self.channels = None  # ControlChannels, made by start()
        self.modes = ModeMachine()
        self._mode_events: queue.Queue = queue.Queue()
        self.modes.add_listener(self._on_mode_change)
        self.lock = threading.RLock()
        self.sessions: dict[int, ClientSession] = {}
        self.controller_id: int | None = None
        self.target = config.target
        self.seed = config.seed
        self.latest_result: InferenceResult | None = None
        self.latest_status: ControlStatus | None = None
        self.status_history: deque = deque(maxlen=600)  # recent ControlStatus (tests, STOP latency checks)
        self.moves_applied: Counter = Counter()  # control ticks that moved the robot, by source
        self.last_result_s: float | None = None
        self.frames_processed = 0
        self.frames_dropped = 0
        self.fps = 0.0
        self._frame_times: deque = deque(maxlen=30)
        self.display_latency_ms: deque = deque(maxlen=200)
        self.frame_wall_s: dict[int, float] = {}  # frame_id -> wall-clock acquisition time (benchmark)
        self.frame_shown_wall_s: dict[int, float] = {}  # frame_id -> wall-clock time handed to viser (benchmark)
        # Where each displayed frame's time went (ms): acquired -> model start, model, policy, model end -> GUI
        # thread, GUI (autonomy step, overlay, JPEG, hand-over to viser).
        self.frame_path_ms: deque = deque(maxlen=400)
        self.model_latency_ms: deque = deque(maxlen=200)
        self.result_gap_ms: deque = deque(maxlen=2000)  # time between processed frames (benchmark)
        self.stop_latency_ms: deque = deque(maxlen=50)
        self.stop_acks: deque = deque(maxlen=100)  # StopAck from the control process
        self.warnings: deque = deque(maxlen=8)
        self.bad_predictions = 0
        self.last_policy: tuple | None = None  # the policy's last answer: (action, note, latency_ms, step, frame, rule)
        self.last_command: tuple[tuple[float, float], str] | None = None
        self._last_command_lock = threading.Lock()
        self.recorder = None
        self.run_path: Path | None = None
        self.server = None
        self.control_proc = None
        self.inference_proc = None
        self.workers_ready = {"control": False, "inference": False}
        self.policy_available = False
        self.worker_dead: str | None = None
        self.source_note: str | None = None
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self.shutdown_reason: str | None = None  # set by request_shutdown (a signal): serve_forever returns
        self.planes: tuple[str, ...] = ()
        self.joystick = None  # console.joystick_bridge.JoystickBridge with --joystick

    # ----------------------------------------------------------------------------------- lifecycle
    def start(self) -> int:
        """Start the workers, the recorder and the web server; returns the real HTTP port."""
        cfg = self.config
        factories = cfg.control_factories
        self.channels = make_channels(self.ctx)
        env_options = {} if cfg.image_size_px is None else {"image_size_px": int(cfg.image_size_px)}
        control_config = ControlConfig(
            robot=cfg.robot, serial_port=cfg.serial_port, rate_hz=cfg.control_rate_hz,
            publish_frames=cfg.source == "sim", frames_on_demand=cfg.source == "sim", seed=cfg.seed,
            target=cfg.target, wire=cfg.wire,
            env_options=env_options, plant_factory=factories.get("plant"),
        )
        if cfg.source != "sim":
            from console.sources import parse_source

            parse_source(cfg.source)  # a bad --source fails here, before anything starts
        self.inference_channels = make_inference_channels(self.ctx, self.channels.frames)
        self.inference_channels.position = self.channels.position
        if cfg.source == "sim":
            self.inference_channels.frame_request = self.channels.frame_request
        inference_config = InferenceConfig(
            checkpoint=cfg.checkpoint, policy_checkpoint=cfg.policy_checkpoint, source=cfg.source,
            predictor_factory=factories.get("predictor"), policy_factory=factories.get("policy"),
        )
        if cfg.record:
            from console.recorder import RunRecorder, run_path

            self.run_path = run_path(cfg.runs_dir)
            self.recorder = RunRecorder(self.run_path, cfg.summary())
        self.control_proc = self.ctx.Process(target=control_main, args=(control_config, self.channels),
                                             name="splineformer-control", daemon=True)
        self.inference_proc = self.ctx.Process(target=inference_main, args=(inference_config, self.inference_channels),
                                               name="splineformer-inference", daemon=True)
        self.control_proc.start()
        self.inference_proc.start()
        self._put(self.inference_channels.commands, PolicyTarget(self.target))
        self._start_server()
        gc.collect()
        gc.freeze()  # everything loaded so far (viser, rerun, numpy) is never scanned again: short GC pauses
        for target, name in ((self._result_loop, "results"), (self._status_loop, "status"),
                             (self._supervisor_loop, "supervisor"), (self._mode_event_loop, "mode-events")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        if cfg.joystick is not None:
            try:
                self._start_joystick(cfg.joystick)
            except OSError:
                self.close()
                raise
        return self.port

    def _start_server(self) -> None:
        import viser

        self.server = viser.ViserServer(host=self.config.host, port=int(self.config.http_port), verbose=False,
                                        label="SplineFormer console")
        self.port = int(self.server.get_port())
        self.server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False,
                                        brand_color=(40, 120, 200))
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Block until both workers reported ready and a first frame was processed (or a worker died)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.shutdown_reason is None:
            if self.worker_dead:
                raise RuntimeError(self.worker_dead)
            if all(self.workers_ready.values()) and self.frames_processed > 0:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        """Stop the robot, end the workers, close the recording and the server."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        with contextlib.suppress(Exception):
            self.modes.request_idle("console shutting down")
        with contextlib.suppress(Exception):
            self.channels.commands.put(Shutdown(), timeout=0.5)
        self.channels.shutdown.set()
        self.inference_channels.shutdown.set()
        for proc in (self.control_proc, self.inference_proc):
            if proc is not None:
                proc.join(timeout=5.0)
                if proc.is_alive():
                    proc.terminate()  # SIGTERM: the worker's handler leaves its loop (the robot is stopped)
                    proc.join(timeout=2.0)
                if proc.is_alive():
                    proc.kill()  # stuck in native code: never hang the console's exit on it
                    proc.join(timeout=2.0)
        for thread in self._threads:
            thread.join(timeout=2.0)
        for q in (self.channels.commands, self.inference_channels.commands, self.channels.status,
                  self.channels.events, self.channels.frames, self.inference_channels.results,
                  self.inference_channels.events):
            with contextlib.suppress(Exception):
                q.cancel_join_thread()  # never hang at exit on a pipe nobody reads any more
        if self.recorder is not None:
            self.recorder.close()
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()

    # ------------------------------------------------------------------------------------ commands
    def press_stop(self, reason: str = "STOP pressed") -> None:
        """Emergency stop: the Event first (the fast path to the robot), then the mode and the display."""
        self.channels.stop_event.set()  # stores the time, wakes the control process's stop watcher
        self.modes.stop(reason)

    def reset_stop(self) -> Transition:
        why = self.worker_dead or ("" if self._robot_connected() else "robot not connected")
        transition = self.modes.reset_stop(allowed=not why, why_not=why)
        if transition.accepted:
            self.channels.stop_event.clear()
            self._put(self.channels.commands, ResetStop())
        return transition

    def _put(self, q, item) -> bool:
        """Enqueue for a worker without ever blocking a GUI thread (a full queue is reported)."""
        try:
            q.put_nowait(item)
            return True
        except queue.Full:
            self._warn(f"a worker is not keeping up: {type(item).__name__} dropped")
            return False

    def _robot_connected(self) -> bool:
        status = self.latest_status
        return status is not None and status.connected

    def autonomy_ready(self) -> tuple[bool, str]:
        if not self.policy_available:
            return False, "no navigation policy loaded"
        if not self._robot_connected():
            return False, "robot not connected"
        result = self.latest_result
        if result is None or self.last_result_s is None or time.monotonic() - self.last_result_s > self.config.stale_frame_s:
            return False, "no fresh frame"
        if result.error:
            return False, result.error
        bad = [f"{p.upper()} {'invalid' if not pred.valid else 'low confidence'}"
               for p, pred in result.predictions.items()
               if not pred.valid or pred.eos_confidence < self.config.min_confidence]
        if bad:
            return False, "the shape model does not see the wire well: " + ", ".join(bad)
        if self.last_policy is not None and self.last_policy[1]:
            return False, f"the policy cannot act: {self.last_policy[1]}"
        status = self.latest_status
        if status is not None and status.episode_done:
            return False, "the simulator episode has ended: start a new episode"
        return True, ""

    def request_autonomy(self) -> Transition:
        ready, why = self.autonomy_ready()
        transition = self.modes.request_autonomy(ready=ready, why_not=why)
        if transition.accepted and transition.previous is not Mode.AUTONOMOUS:
            self.bad_predictions = 0
            last = self.last_policy
            step = self.latest_result.frame.step_index if self.latest_result else None
            if last is not None and last[0] is not None and step is not None and last[3] == step:
                # The policy already answered the wire as it is now (as `navigate` would): use that answer.
                with self.modes.holding(Mode.AUTONOMOUS) as driving:
                    if driving:
                        self._send_move(last[0], "policy", last[4], step)
            else:
                self._put(self.inference_channels.commands, PolicyPoke())  # answer the wire as it is now
        return transition

    def operator_move(self, action: tuple[float, float], source: str = "jog button") -> bool:
        """An operator jog or joystick deflection: overrides autonomy, then moves if TELEOP."""
        if self.modes.mode is Mode.STOPPED:
            return False
        self.modes.operator_input(source)
        with self.modes.holding(Mode.TELEOP) as may_move:
            if may_move:
                self._send_move(action, "operator", None)
        return may_move

    def _send_move(self, action: tuple[float, float], source: str, frame_id: int | None,
                   step_index: int | None = None) -> None:
        request = MoveRequest((float(action[0]), float(action[1])), source, time.monotonic(), frame_id, step_index)
        with contextlib.suppress(queue.Full):
            self.channels.commands.put_nowait(request)
        with self._last_command_lock:
            self.last_command = (request.action, source)

    def new_episode(self, target: str | None = None) -> None:
        if self.config.robot != "sim":
            self._warn("a new episode needs the simulator (--robot sim)")
            return
        self.modes.request_idle("new episode")
        self.target = target or self.target
        self.seed += 1
        self._put(self.channels.commands, NewEpisode(self.seed, self.target, self.config.wire))
        self._put(self.inference_channels.commands, PolicyTarget(self.target))
        self._rotate_recording()

    def _rotate_recording(self) -> None:
        """One recording per procedure: a new episode starts a new runs/<timestamp>.rrd."""
        if self.recorder is None:
            return
        from console.recorder import RunRecorder, run_path

        old = self.recorder
        self.run_path = run_path(self.config.runs_dir)
        self.recorder = RunRecorder(self.run_path, {**self.config.summary(), "seed": self.seed, "target": self.target})
        closer = threading.Thread(target=old.close, name="recorder-close", daemon=True)
        closer.start()
        self._threads.append(closer)  # joined by close()
        self._warn(f"new recording: {self.run_path}")

    def set_target(self, target: str) -> None:
        target = target.lower()
        if target not in TARGETS or target == self.target:
            return
        if self.config.robot == "sim" and self.config.source == "sim":
            self.new_episode(target)  # the simulator's target site moves with it
        else:
            self.target = target
            self._put(self.inference_channels.commands, PolicyTarget(target))

    # ---------------------------------------------------------------------------------- mode events
    def _on_mode_change(self, transition: Transition) -> None:
        """Called inside the mode machine's lock: only enqueue (the mode-events thread does the work).

        A source the new mode no longer lets move has its pending move cancelled here, in the lock, so the
        cancel reaches the control loop after any move sent while the old mode held."""
        self._mode_events.put(transition)
        ended = {Mode.TELEOP: "operator", Mode.AUTONOMOUS: "policy"}.get(transition.previous)
        if transition.accepted and transition.mode is not transition.previous and ended is not None:
            if self.channels is not None:  # a full queue: the watchdog still drops the move within its age
                with contextlib.suppress(queue.Full):
                    self.channels.commands.put_nowait(CancelMoves((ended,)))

    def _mode_event_loop(self) -> None:
        while not self._stopping.is_set() or not self._mode_events.empty():
            try:
                transition = self._mode_events.get(timeout=0.1)
            except queue.Empty:
                continue
            self._show_mode_change(transition)

    def _show_mode_change(self, transition: Transition) -> None:
        text = (f"{transition.previous.value} -> {transition.mode.value}: {transition.reason}"
                if transition.accepted else transition.reason)
        if self.recorder is not None:
            self.recorder.record_mode(self.frames_processed, text)
        driving = transition.mode is Mode.AUTONOMOUS
        if transition.accepted and driving != (transition.previous is Mode.AUTONOMOUS):
            self._put(self.inference_channels.commands, PolicyDriving(driving))
        if not transition.accepted:
            self._warn(transition.reason)
        self._refresh_mode_widgets()

    def _warn(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        with self.lock:
            if self.warnings and self.warnings[-1][1] == text:
                return
            self.warnings.append((stamp, text))
        if self.recorder is not None:
            self.recorder.record_warning(self.frames_processed, text)

    # ------------------------------------------------------------------------------ worker threads
    def _result_loop(self) -> None:
        results = self.inference_channels.results
        while not self._stopping.is_set():
            try:
                result = results.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                return
            try:
                self._handle_result(result)
            except Exception as error:  # noqa: BLE001 - show it, keep the console alive
                self._warn(f"display failed: {error}")

    def _handle_result(self, result: InferenceResult) -> None:
        now = time.monotonic()
        self.latest_result = result
        if self.last_result_s is not None:
            self.result_gap_ms.append((now - self.last_result_s) * 1e3)  # what the stale-frame check sees
        self.last_result_s = now
        if result.policy_ran:
            self.last_policy = (result.policy_action, result.policy_note, result.policy_latency_ms,
                                result.frame.step_index, result.frame.frame_id, result.policy_rule)
        self.frames_dropped += result.dropped_frames
        self.model_latency_ms.append(result.model_latency_ms)
        self.frame_wall_s[result.frame.frame_id] = time.time() - (now - result.frame.acquired_s)
        if len(self.frame_wall_s) > 2000:
            for key in sorted(self.frame_wall_s)[:1000]:
                del self.frame_wall_s[key]
        self._frame_times.append(now)
        if len(self._frame_times) >= 2:
            span = self._frame_times[-1] - self._frame_times[0]
            self.fps = (len(self._frame_times) - 1) / span if span > 0 else 0.0
        if not self.planes or set(self.planes) != set(result.frame.images):
            self.planes = tuple(sorted(result.frame.images, key=lambda p: (p != "ap", p)))
        self._autonomy_step(result, now)
        with self._last_command_lock:
            command = self.last_command
            self.last_command = None
        # Display: one render and one JPEG per distinct overlay setting, the same bytes to every session.
        sessions = [s for s in list(self.sessions.values()) if s.authenticated]
        info = self._frame_info(result)
        encoded: dict[OverlayOptions, EncodedFrame] = {}
        for session in sessions:
            options = session.overlay
            if options not in encoded:
                encoded[options] = encode_frame({
                    plane: render_plane(result.frame.images[plane], result.predictions.get(plane),
                                        result.frame.target_px.get(plane), options, plane.upper(),
                                        route_px=result.frame.route_px.get(plane))
                    for plane in self.planes
                }, self.config.jpeg_quality)
            self._show_frames(session, encoded[options], info)
        shown = time.monotonic()
        display_ms = (shown - result.frame.acquired_s) * 1e3
        if sessions:
            self.display_latency_ms.append(display_ms)
            started = result.done_s - (result.model_latency_ms + result.policy_latency_ms) / 1e3
            self.frame_path_ms.append(((started - result.frame.acquired_s) * 1e3, result.model_latency_ms,
                                       result.policy_latency_ms, (now - result.done_s) * 1e3, (shown - now) * 1e3))
            self.frame_shown_wall_s[result.frame.frame_id] = time.time()
            if len(self.frame_shown_wall_s) > 2000:
                for key in sorted(self.frame_shown_wall_s)[:1000]:
                    del self.frame_shown_wall_s[key]
        if self.recorder is not None:
            from console.recorder import FrameRecord

            status = self.latest_status
            action, source = command if command is not None else ((0.0, 0.0), "none")
            self.recorder.record_frame(FrameRecord(
                index=self.frames_processed, wall_time_s=time.time(), result=result, action=action,
                action_source=source, robot_advance_mm=status.advance_mm if status else None,
                robot_rotate_deg=status.rotate_deg if status else None,
                robot_state=status.state if status else "Unknown", display_latency_ms=display_ms if sessions else None,
            ))
        if result.error:
            self._warn(result.error)
        self.frames_processed += 1

    def _autonomy_step(self, result: InferenceResult, now: float) -> None:
        """In AUTONOMOUS: forward the policy's action, or hold still / stop on a bad frame."""
        if self.modes.mode is not Mode.AUTONOMOUS:
            return
        age_s = now - result.frame.acquired_s
        if age_s > self.config.stale_frame_s:
            self.modes.autonomy_fault(f"{STALE_FRAME_STOP} ({age_s * 1e3:.0f} ms old)")
            return
        # Every frame is checked (not only those the policy answers): the model must keep seeing the wire.
        bad = [p for p, pred in result.predictions.items()
               if not pred.valid or pred.eos_confidence < self.config.min_confidence]
        if result.error or bad:
            self.bad_predictions += 1
            if self.bad_predictions >= self.config.max_bad_predictions:
                detail = result.error or ", ".join(
                    f"{p.upper()} "
                    + (f"invalid ({result.predictions[p].reason or 'no reason given'})" if not result.predictions[p].valid
                       else f"low confidence ({result.predictions[p].eos_confidence:.2f})")
                    for p in bad)
                self.modes.autonomy_fault(f"autonomy stopped: prediction {detail}")
            elif result.policy_ran:
                # Hold still on this frame and let the policy answer the same step again on a better frame.
                with contextlib.suppress(queue.Full):
                    self.inference_channels.commands.put_nowait(PolicyPoke())
            return
        self.bad_predictions = 0
        if not result.policy_ran:
            return  # the policy answers once per simulator step; this frame shows the same step
        if result.policy_note or result.policy_action is None:
            self.modes.autonomy_fault(f"autonomy stopped: {result.policy_note or 'no policy action'}")
            return
        with self.modes.holding(Mode.AUTONOMOUS) as driving:
            if driving:  # autonomy may have ended while this frame was checked
                self._send_move(result.policy_action, "policy", result.frame.frame_id, result.frame.step_index)

    def _status_loop(self) -> None:
        status_q = self.channels.status
        queues = (self.channels.events, self.inference_channels.events)
        while not self._stopping.is_set():
            for q in queues:
                while True:
                    try:
                        event = q.get_nowait()
                    except queue.Empty:
                        break
                    except (EOFError, OSError):
                        return
                    self._handle_event(event)
            try:
                statuses = [status_q.get(timeout=0.02)]
                while True:  # take everything waiting: the GUI must never lag behind the robot
                    try:
                        statuses.append(status_q.get_nowait())
                    except queue.Empty:
                        break
            except queue.Empty:
                continue
            except (EOFError, OSError):
                return
            for status in statuses:
                self._handle_status(status)

    def _handle_status(self, status: ControlStatus) -> None:
        previous = self.latest_status
        self.latest_status = status
        self.status_history.append(status)
        if status.applied_source != "none":
            self.moves_applied[status.applied_source] += 1
            if self.recorder is not None:
                self.recorder.record_tick(self.frames_processed, status)
        if not status.connected and (previous is None or previous.connected):
            self.modes.fault(f"robot lost: {status.state}{' ' + status.alarm if status.alarm else ''}")
            self._warn(f"robot not connected ({status.state})")
        if status.alarm and (previous is None or previous.alarm != status.alarm):
            self.modes.fault(f"robot alarm {status.alarm}")
            self._warn(f"robot alarm {status.alarm}")
        if status.warning:
            self._warn(status.warning)
        if status.episode_done and (previous is None or not previous.episode_done):
            outcome = "target reached" if status.episode_success else "episode ended"
            self.modes.fault(f"simulator: {outcome}")

    def _handle_event(self, event) -> None:
        if isinstance(event, StopAck):
            self.stop_acks.append(event)
            self.stop_latency_ms.append((event.seen_s - event.event_set_s) * 1e3)
            return
        if not isinstance(event, WorkerEvent):
            return
        if event.kind == "ready":
            self.workers_ready[event.worker] = True
            if event.worker == "inference":
                self.policy_available = "policy" in event.message
        elif event.kind == "error":
            self._worker_failed(event.message)
        elif event.kind == "source_ended":
            self.source_note = event.message
            self.modes.fault(event.message)
            self._warn(event.message)
        elif event.kind == "warning":
            self._warn(event.message)
        elif event.kind == "info":
            self.source_note = event.message if event.message.startswith("source") else self.source_note
            self._warn(event.message) if event.message.startswith("new episode") else None

    def _worker_failed(self, message: str) -> None:
        if self.worker_dead is None:
            self.worker_dead = message
        self.press_stop(message)
        self._warn(message)

    def _supervisor_loop(self) -> None:
        last_widgets = 0.0
        while not self._stopping.wait(0.05):
            for name, proc in (("control process", self.control_proc), ("inference worker", self.inference_proc)):
                if proc is not None and not proc.is_alive() and not self._stopping.is_set():
                    self._worker_failed(f"{name} died (exit code {proc.exitcode}): robot stopped")
            if self.modes.mode is Mode.AUTONOMOUS:
                age = None if self.last_result_s is None else time.monotonic() - self.last_result_s
                if age is None or age > self.config.stale_frame_s:
                    self.modes.autonomy_fault(f"{STALE_FRAME_STOP} (no frame processed "
                                              f"{'yet' if age is None else f'for {age * 1e3:.0f} ms'})")
                if not self._robot_connected():
                    self.modes.autonomy_fault("autonomy stopped: robot lost")
            now = time.monotonic()
            if now - last_widgets >= 0.25:
                last_widgets = now
                self._refresh_status_widgets()

    # -------------------------------------------------------------------------------------- joystick
    def _start_joystick(self, name: str) -> None:
        from console.joystick_bridge import start_bridge

        self.joystick, thread = start_bridge(name, self)  # raises OSError with a clear message if absent
        self._threads.append(thread)
        self._warn(f"joystick: {self.joystick.device_name} (hold the dead-man button to drive)")

    # -------------------------------------------------------------------------------------- browsers
    def _on_connect(self, client) -> None:
        session = ClientSession(client=client, authenticated=self.config.passcode is None)
        with self.lock:
            self.sessions[client.client_id] = session
        from console import gui

        gui.build(self, session)
        if session.authenticated:
            self._grant_control_if_free(session)
        self._refresh_mode_widgets()

    def attention_overlay_changed(self) -> None:
        """Ask the worker for attention maps on every frame only while some browser shows them."""
        wanted = any(s.authenticated and s.overlay.show_attention for s in list(self.sessions.values()))
        if wanted != getattr(self, "_attention_wanted", False):
            self._attention_wanted = wanted
            with contextlib.suppress(queue.Full):
                self.inference_channels.commands.put_nowait(AttentionWanted(wanted))

    def _on_disconnect(self, client) -> None:
        with self.lock:
            self.sessions.pop(client.client_id, None)
            was_controller = self.controller_id == client.client_id
            if was_controller:
                self.controller_id = None
        self.attention_overlay_changed()
        if was_controller:
            self.modes.fault("controlling browser disconnected")
            self._warn("the controlling browser disconnected: motion stopped")
        self._refresh_mode_widgets()

    def _grant_control_if_free(self, session: ClientSession) -> None:
        with self.lock:
            if self.controller_id is None and session.authenticated:
                self.controller_id = session.client.client_id

    def take_control(self, session: ClientSession) -> bool:
        with self.lock:
            if not session.authenticated:
                return False
            if self.controller_id is not None and self.controller_id in self.sessions:
                return self.controller_id == session.client.client_id
            self.controller_id = session.client.client_id
        self._refresh_mode_widgets()
        return True

    def release_control(self, session: ClientSession) -> None:
        with self.lock:
            if self.controller_id != session.client.client_id:
                return
            self.controller_id = None
        self.modes.fault("control released")
        self._refresh_mode_widgets()

    def may_control(self, session: ClientSession) -> bool:
        """Only the authenticated browser that holds control may change anything."""
        return session.authenticated and self.controller_id == session.client.client_id

    def may_stop(self, session: ClientSession) -> bool:
        """STOP works from any authenticated browser, also a watching one: stopping is always safe."""
        return session.authenticated

    def _show_frames(self, session: ClientSession, frame: EncodedFrame, info: str) -> None:
        from console import gui

        gui.show_frames(self, session, frame, info)

    def _frame_info(self, result: InferenceResult) -> str:
        frame = result.frame
        parts = [f"frame {frame.frame_id}"]
        if frame.sim_time_s is not None:
            parts.append(f"sim {frame.sim_time_s:.1f} s")
        parts.append(f"target **{self.target.upper()}**")
        if frame.distance_to_target_mm is not None:
            parts.append(f"tip → target {frame.distance_to_target_mm:.1f} mm")
        confidence = " · ".join(f"{p.upper()} {'ok' if pred.valid else 'INVALID'} {pred.eos_confidence:.2f}"
                                for p, pred in result.predictions.items())
        if confidence:
            parts.append(f"prediction {confidence}")
        if result.error:
            parts.append(f"**{result.error}**")
        return " · ".join(parts)

    def _refresh_mode_widgets(self) -> None:
        from console import gui

        for session in list(self.sessions.values()):
            with contextlib.suppress(Exception):
                gui.refresh_mode(self, session)

    def _refresh_status_widgets(self) -> None:
        from console import gui

        for session in list(self.sessions.values()):
            with contextlib.suppress(Exception):
                gui.refresh_status(self, session)

    # ------------------------------------------------------------------------------- status summary
    def status_snapshot(self) -> dict:
        """The numbers on the status panel (also used by tests and the benchmark)."""
        status = self.latest_status
        result = self.latest_result
        return {
            "mode": self.modes.mode.value,
            "mode_reason": self.modes.reason,
            "robot_connected": bool(status and status.connected),
            "robot_state": status.state if status else "Unknown",
            "advance_mm": status.advance_mm if status else None,
            "rotate_deg": status.rotate_deg if status else None,
            "control_rate_hz": status.rate_hz if status else 0.0,
            "stopped_latch": bool(status and status.stopped),
            "fps": self.fps,
            "frames_processed": self.frames_processed,
            "frames_dropped": self.frames_dropped,
            "model_latency_ms": result.model_latency_ms if result else None,
            "policy_latency_ms": self.last_policy[2] if self.last_policy else None,
            "policy_action": self.last_policy[0] if self.last_policy else None,
            "policy_note": self.last_policy[1] if self.last_policy else None,
            "policy_rule": self.last_policy[5] if self.last_policy else None,
            "distance_to_target_mm": status.distance_to_target_mm if status else None,
            "tip_force_n": status.tip_force_n if status else None,
            "recording": str(self.run_path) if self.run_path else None,
            "frames_recorded": self.recorder.frames_recorded if self.recorder else 0,
            "stop_latency_ms": list(self.stop_latency_ms),
            "display_latency_ms": list(self.display_latency_ms),
            "warnings": [w for _, w in self.warnings],
            "worker_dead": self.worker_dead,
            "target": self.target,
        }

    def request_shutdown(self, why: str = "shutdown requested") -> None:
        """Ask serve_forever / wait_ready to return (safe from a signal handler: one attribute store)."""
        self.shutdown_reason = why

    def serve_forever(self) -> None:
        """Serve until close() or request_shutdown() (SIGTERM/SIGINT), then close everything down."""
        try:
            while self.shutdown_reason is None and not self._stopping.is_set():
                time.sleep(0.1)  # a signal handler runs between these sleeps
        finally:
            self.close()


def replace_config(config: ConsoleConfig, **changes) -> ConsoleConfig:
    return replace(config, **changes)
