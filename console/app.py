"""The operator console: a viser web app in front of the control process and the inference worker.

    browser(s) <-viser-> GUI process (this module: mode machine, overlays, status, recorder)
                            |  STOP: shared flag (checked by the control process's watcher and every tick)
                            |  moves: bounded command queue  (operator jogs, policy actions)
                            v
                  control process (robot + safety; for the simulator also the env, which renders frames)
                            |  frames: bounded queue, stale ones dropped   (every frame also to the GUI on its
                            v                                               own latest-only queue: live view)
                  inference worker (shape model on every plane + policy)  --results-->  GUI process

GUI callbacks only enqueue. One browser holds control, the others watch (console.sessions). If a worker
dies the robot is stopped and the console says so. ConsoleApp puts the parts together and holds what the
workers last reported; its threads are console.result_feed (inference results), console.status_feed
(robot status, worker events), console.supervisor (dead workers, autonomy between frames, status widgets),
console.live_feed (every live frame to the browsers, at the source's rate, apart from the model) and the
mode-events thread here.
"""

from __future__ import annotations

import contextlib
import gc
import queue
import threading
import time
from collections import Counter, deque
from pathlib import Path

from common.roadmap import Roadmap, RoadmapError, frame_sizes_px, roadmap_from_simulator
from console import result_feed, robot_faults, status_feed, supervisor
from console.autonomy import AutonomyGuard, PolicyAnswer
from console.config import TARGETS, ConsoleConfig
from console.gui.client import build_client_gui
from console.gui.main_view import canvas_px
from console.gui.mode_panel import refresh_mode
from console.gui.status_panel import refresh_status
from console.inference_worker import AttentionWanted, PolicyDriving, PolicyPoke, PolicyTarget, SetRoadmap
from console.joystick_bridge import start_bridge
from console.live_feed import LiveFeed
from console.liveness import CONTROL_PROCESS, StaleFrameHold, WorkerWatch, teleop_frame_hold
from console.marks import MarksBook, click_on_plane, describe, undo_last_waypoint
from console.messages import (
    CancelMoves,
    ControlStatus,
    HaltRobot,
    InferenceResult,
    MoveRequest,
    NewEpisode,
    ResetStop,
    RobotAction,
)
from console.modes import Mode, ModeMachine, Transition
from console.recorder import RunRecorder, run_path
from console.review_web import ReviewWebServer, RunsFolder
from console.sessions import BrowserSessions, ClientSession
from console.status_snapshot import status_snapshot
from console.timings import FrameTimings
from console.web_access import AccessPolicy, serving, tls_context
from console.workers import WorkerProcesses


class ConsoleApp:
    """Owns the workers, the mode machine, the recorder and the viser server."""

    def __init__(self, config: ConsoleConfig) -> None:
        import warnings

        # A browser that just left may still get one status update queued: harmless, not worth a warning.
        warnings.filterwarnings("ignore", message="Queued a GuiUpdateMessage on a closed connection")
        self.config = config
        self.modes = ModeMachine()
        self._mode_events: queue.Queue = queue.Queue()  # Transition, shown by the mode-events thread
        self.modes.add_listener(self._on_mode_change)
        self.workers = WorkerProcesses(config)
        self.browsers = BrowserSessions(config.passcode, warn=self._warn)  # refusals and wrong passcodes shown
        self.autonomy = AutonomyGuard(config)
        self.frame_hold = StaleFrameHold(config.stale_frame_s)  # TELEOP holds still on a stale frame
        self.worker_watch = WorkerWatch()  # the workers' heartbeats (console.liveness, checked by the supervisor)
        self.timings = FrameTimings()
        self.live_feed = LiveFeed(self)  # the live frames at the source's rate, apart from the model's path
        self.target = config.target
        self.seed = config.seed  # simulator: the current episode's anatomy
        # The operator's marks (console.marks); with --marks simulator, the simulator's roadmap once it is seen
        self.marks = MarksBook(Roadmap.load(Path(config.roadmap)) if config.roadmap else None)
        self._roadmap_checked = False  # --roadmap checked against the first frame's planes
        # What the workers last reported (written by the feed threads, read by everyone).
        self.latest_status: ControlStatus | None = None
        self.status_history: deque = deque(maxlen=600)  # recent ControlStatus (tests, STOP latency checks)
        self.moves_applied: Counter = Counter()  # control ticks that moved the robot, by source
        self.latest_result: InferenceResult | None = None
        self.last_result_s: float | None = None  # monotonic time the newest result reached the GUI
        self.last_policy: PolicyAnswer | None = None
        self.planes: tuple[str, ...] = ()  # the frames' planes, "ap" first
        self.frames_processed = 0
        self.frames_dropped = 0
        self.workers_ready = {"control": False, "inference": False}
        self.policy_available = False
        self.worker_dead: str | None = None
        self.source_note: str | None = None
        self.warnings: deque = deque(maxlen=8)  # (HH:MM:SS, text), newest last
        self._warnings_lock = threading.Lock()
        self.last_command: tuple[tuple[float, float], str] | None = None  # newest move sent: (action, source)
        self._last_command_lock = threading.Lock()
        self.recorder = None  # console.recorder.RunRecorder with --record
        self._old_recorders: list = []  # recorders of earlier episodes, until they are closed
        self.run_path: Path | None = None
        self.server = None  # viser.ViserServer
        self.access: AccessPolicy | None = None  # who may open the websocket (console.web_access)
        self.review_web = None  # console.review_web.ReviewWebServer: Past runs in Rerun's web viewer
        self.port: int | None = None  # the real HTTP port
        self.joystick = None  # console.joystick_bridge.JoystickBridge with --joystick
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self.shutdown_reason: str | None = None  # set by request_shutdown (a signal): serve_forever returns

    @property
    def channels(self):
        """The control process's console.control.channels.ControlChannels (None until start())."""
        return self.workers.channels

    @property
    def inference_channels(self):
        """The inference worker's console.inference_worker.InferenceChannels (None until start())."""
        return self.workers.inference_channels

    # ----------------------------------------------------------------------------------- lifecycle
    def start(self) -> int:
        """Start the workers, the recorder and the web server; returns the real HTTP port."""
        cfg = self.config
        self.workers.prepare()
        if cfg.record:
            self.run_path = run_path(cfg.runs_dir)
            self.recorder = RunRecorder(self.run_path, cfg.summary(), segment_s=cfg.segment_s,
                                        on_warning=self._recorder_warning)  # recorder faults: console warnings
        self.workers.start()
        self._put(self.inference_channels.commands, PolicyTarget(self.target))
        if cfg.marks_mode == "operator":
            self._put(self.inference_channels.commands, SetRoadmap(self.marks.roadmap))
        self._start_server()
        self._start_review_web()
        gc.collect()
        gc.freeze()  # everything loaded so far (viser, rerun, numpy) is never scanned again: short GC pauses
        for target, args, name in ((result_feed.run, (self,), "results"), (status_feed.run, (self,), "status"),
                                   (supervisor.run, (self,), "supervisor"), (self._mode_event_loop, (), "mode-events"),
                                   (self.live_feed.run, (), "live-frames")):
            thread = threading.Thread(target=target, args=args, name=name, daemon=True)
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

        cfg = self.config
        self.access = AccessPolicy(cfg.host, tuple(cfg.allow_origins), tls_context(cfg.certfile, cfg.keyfile),
                                   on_refused=self._warn)
        with serving(self.access):  # Origin check, keepalive pings, TLS (console.web_access)
            self.server = viser.ViserServer(host=cfg.host, port=int(cfg.http_port), verbose=False,
                                            label="SplineFormer console")
        self.port = int(self.server.get_port())
        self.server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False,
                                        brand_color=(40, 120, 200))
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.server.scene.on_click()(self._on_scene_click)  # marking on the live planes (console.marks)

    def _start_review_web(self) -> None:
        """Rerun's web viewer for the Past runs (and the run in progress), on the console's host and passcode."""
        review = ReviewWebServer(RunsFolder(self.config.runs_dir, live=self.live_runs), host=self.config.host,
                                 port=(self.port or 0) + 1, passcode=self.config.passcode, port_search=20)
        try:
            review.start()
        except OSError as error:
            self._warn(f"reviewing in the browser is unavailable: {error}")
            return
        self.review_web = review

    def live_runs(self) -> list[Path]:
        """The recordings still being written: the current one first, then any whose closing is under way."""
        recorders = [self.recorder, *self._old_recorders]
        return [r.path for r in recorders if r is not None and not r.finished]

    def _start_joystick(self, name: str) -> None:
        self.joystick, thread = start_bridge(name, self)  # raises OSError with a clear message if absent
        self._threads.append(thread)
        self._warn(f"joystick: {self.joystick.device_name} (hold the dead-man button to drive)")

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
        self.workers.stop()
        for thread in self._threads:
            thread.join(timeout=2.0)
        if self.recorder is not None:
            self.recorder.close()
        if self.review_web is not None:
            self.review_web.close()  # after the recording: a browser following it gets its last bytes
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()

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

    # ------------------------------------------------------------------------------------ commands
    def press_stop(self, reason: str = "STOP pressed") -> None:
        """Emergency stop: the shared flag first (the fast path to the robot), then the mode and the display."""
        self.channels.stop_event.set()  # stores the time, wakes the control process's stop watcher
        self.modes.stop(reason)

    def reset_stop(self) -> Transition:
        why = (self.worker_dead or ("" if self._robot_connected() else "robot not connected")
               or robot_faults.origin_needed(self.latest_status))  # after a robot reset: the origin first
        transition = self.modes.reset_stop(allowed=not why, why_not=why)
        if transition.accepted:
            self.channels.stop_event.clear()
            self._put(self.channels.commands, ResetStop())
        return transition

    def robot_action(self, name: str) -> bool:
        """Set origin / Unlock / Reconnect on the real robot ("set_origin", "unlock", "reconnect"), if
        console.robot_faults allows it now; the control process carries it out and reports how it went."""
        why = robot_faults.why_refused(self, name)
        if why:
            self._warn(why)
            return False
        return self._put(self.channels.commands, RobotAction(name))

    def autonomy_ready(self) -> tuple[bool, str]:
        age_s = None if self.last_result_s is None else time.monotonic() - self.last_result_s
        why = self.autonomy.why_not_ready(self.policy_available, self._robot_connected(), self.latest_result, age_s,
                                          self.last_policy, self.latest_status)
        return not why, why

    def request_autonomy(self) -> Transition:
        ready, why = self.autonomy_ready()
        transition = self.modes.request_autonomy(ready=ready, why_not=why)
        if transition.accepted and transition.previous is not Mode.AUTONOMOUS:
            self.autonomy.reset()
            last = self.last_policy
            step = self.latest_result.frame.step_index if self.latest_result else None
            if last is not None and last.action is not None and step is not None and last.step_index == step:
                # The policy already answered the wire as it is now (as `navigate` would): use that answer.
                with self.modes.holding(Mode.AUTONOMOUS) as driving:
                    if driving:
                        self._send_move(last.action, "policy", last.frame_id, step)
            else:
                self._put(self.inference_channels.commands, PolicyPoke())  # answer the wire as it is now
        return transition

    def operator_move(self, action: tuple[float, float], source: str = "jog button") -> bool:
        """An operator jog or joystick deflection: overrides autonomy, then moves if TELEOP."""
        if self.modes.mode is Mode.STOPPED:
            return False
        self.modes.operator_input(source)
        with self.modes.holding(Mode.TELEOP) as may_move:
            may_move = may_move and not teleop_frame_hold(self)  # a stale frame: refused, the robot holds still
            if may_move:
                self._send_move(action, "operator", None)
        return may_move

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
        if self.config.marks_mode == "simulator":  # the new anatomy's own roadmap, once its first frame is seen
            self._put(self.inference_channels.commands, SetRoadmap(None))
        elif self.marks.roadmap.views:
            self.marks_set(Roadmap(), "new anatomy: marks cleared (mark target and route again)")

    def set_target(self, target: str) -> None:
        target = target.lower()
        if target not in TARGETS or target == self.target:
            return
        if self.config.robot == "sim" and self.config.source == "sim":
            self.new_episode(target)  # the simulator's target site moves with it
        else:
            self.target = target
            self._put(self.inference_channels.commands, PolicyTarget(target))

    def _send_move(self, action: tuple[float, float], source: str, frame_id: int | None,
                   step_index: int | None = None) -> None:
        """Enqueue a move for the control loop. Only inside modes.holding(the mode that lets `source` move)."""
        request = MoveRequest((float(action[0]), float(action[1])), source, time.monotonic(), frame_id, step_index)
        with contextlib.suppress(queue.Full):
            self.channels.commands.put_nowait(request)
        with self._last_command_lock:
            self.last_command = (request.action, source)

    def take_last_command(self) -> tuple[tuple[float, float], str] | None:
        """The move sent since the last call (recorded with the next frame), or None."""
        with self._last_command_lock:
            command, self.last_command = self.last_command, None
        return command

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
        return status is not None and status.connected and self.worker_watch.responding(CONTROL_PROCESS)

    def _rotate_recording(self) -> None:
        """One recording per procedure: a new episode starts a new runs/<timestamp>.rrd."""
        if self.recorder is None:
            return
        old = self.recorder
        self.run_path = run_path(self.config.runs_dir)
        self.recorder = RunRecorder(self.run_path, {**self.config.summary(), "seed": self.seed, "target": self.target},
                                    segment_s=self.config.segment_s, on_warning=self._recorder_warning)
        self._old_recorders = [r for r in self._old_recorders if not r.finished] + [old]
        closer = threading.Thread(target=old.close, name="recorder-close", daemon=True)
        closer.start()
        self._threads.append(closer)  # joined by close()
        self._warn(f"new recording: {self.run_path}")

    def _worker_failed(self, message: str) -> None:
        self.press_stop(message)  # first: whoever sees worker_dead set may rely on the stop
        if self.worker_dead is None:
            self.worker_dead = message
        self._warn(message)

    def _recorder_warning(self, text: str) -> None:
        """A recorder's warning (any thread). A recording that stopped stops motion too: the run goes on only
        once the operator chooses to, unrecorded (the control loop itself never waits on the disk)."""
        if text.startswith("recording stopped"):
            self.modes.fault(f"{text}: motion stopped")
        self._warn(text)

    def _warn(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        with self._warnings_lock:
            if self.warnings and self.warnings[-1][1] == text:
                return
            self.warnings.append((stamp, text))
        if self.recorder is not None:
            self.recorder.record_warning(self.frames_processed, text)

    # ---------------------------------------------------------------------------------------- marks
    def frame_marks_seen(self, frame) -> None:
        """Each processed frame (the results thread): --roadmap checked against the first one's planes; with
        --marks simulator the first frame of each anatomy loads the simulator's roadmap as if drawn."""
        self.roadmap_fits(frame)
        if (self.config.marks_mode != "simulator" or frame.episode_seed is None or not frame.target_px
                or frame.episode_seed != self.seed or self.marks.seeded_for == self.seed):
            return
        drawn = roadmap_from_simulator(frame.target_px, frame.route_px, frame_sizes_px(frame.images))
        roadmap = self.marks.replace(drawn, seeded_for=self.seed)
        self._marks_changed(roadmap, f"the simulator's roadmap of anatomy {self.seed} loaded (as if drawn)")

    def _on_scene_click(self, event) -> None:
        """A click on the live planes (viser's scene click): the controlling browser's Marks tool there."""
        session = self.browsers.sessions.get(event.client_id)
        if session is None or session.widgets is None:
            return
        if not self.browsers.may_control(session):
            self.browsers.refused(session, "mark")
            return
        tool = str(session.widgets.mark_tool.value)
        shown = session.shown
        if tool == "off" or shown is None:
            return
        hit = click_on_plane(event.screen_pos, canvas_px(session), shown)
        if hit is None:
            self._marks_note(session, "the click was beside the planes")
            return
        plane, xy = hit
        size = shown.frame_sizes_px[shown.planes.index(plane)]
        roadmap, what = self.marks.click(session.client.client_id, tool, plane, xy, size)
        if roadmap is None:
            self._marks_note(session, what)
        else:
            self._marks_changed(roadmap, what)

    def marks_undo(self, plane: str) -> None:
        self._marks_edit(lambda r: undo_last_waypoint(r, plane), f"last waypoint undone in {plane.upper()}")

    def marks_clear(self, plane: str | None) -> None:
        self._marks_edit(lambda r: r.cleared(plane), f"marks cleared in {plane.upper() if plane else 'every plane'}")

    def marks_save(self, path: str) -> None:
        """Save the marks, with an entry for every plane of the source (the file then fits it again)."""
        roadmap = self.marks.roadmap
        if self.latest_result is not None:
            roadmap = roadmap.with_views(frame_sizes_px(self.latest_result.frame.images))
        try:
            roadmap.save(Path(path))
        except OSError as error:
            self._warn(f"marks not saved: {path}: {error.strerror or error}")
            return
        self._warn(f"marks saved to {path}")

    def marks_load(self, path: str) -> None:
        try:
            roadmap = Roadmap.load(Path(path))
        except RoadmapError as error:
            self._warn(f"marks not loaded: {error}")
            return
        frame = self.latest_result.frame if self.latest_result is not None else None
        why = None if frame is None else roadmap.mismatch(frame_sizes_px(frame.images), path)
        if why:
            self._warn(f"marks not loaded: {why}")
            return
        self.marks_set(roadmap, f"marks loaded from {path}")

    def roadmap_fits(self, frame) -> None:
        """--roadmap: on the first frame, marks that do not fit the source's planes are dropped, with the reason."""
        if self._roadmap_checked or not self.config.roadmap:
            return
        self._roadmap_checked = True
        why = self.marks.roadmap.mismatch(frame_sizes_px(frame.images), self.config.roadmap)
        if why:
            self.marks_set(Roadmap(), f"marks not loaded: {why}")
            self._warn(f"marks not loaded: {why}")

    def marks_set(self, roadmap: Roadmap, what: str) -> None:
        """Replace the marks as a whole (as Load does, without a file)."""
        self._marks_changed(self.marks.replace(roadmap), what)

    def _marks_edit(self, change, what: str) -> None:
        try:
            roadmap = self.marks.edit(change)
        except RoadmapError as error:
            self._warn(str(error))
            return
        self._marks_changed(roadmap, what)

    def _marks_changed(self, roadmap: Roadmap, what: str) -> None:
        """Every change: to the policy, the recording, every browser's panel and overlay."""
        self._put(self.inference_channels.commands, SetRoadmap(roadmap))
        if self.recorder is not None:
            self.recorder.record_marks(self.frames_processed, roadmap, what)
        for session in self.browsers.all():
            self._marks_note(session, what)
        self.live_feed.redraw()

    def _marks_note(self, session: ClientSession, what: str) -> None:
        if session.widgets is None:
            return
        with contextlib.suppress(Exception):
            session.widgets.marks_note.content = f"{what}.\n\n{describe(self.marks.roadmap, self.planes or ('ap', 'lat'))}"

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
        self.refresh_mode_widgets()

    # -------------------------------------------------------------------------------------- browsers
    def _on_connect(self, client) -> None:
        session = self.browsers.add(client)
        build_client_gui(self, session)
        if session.authenticated:
            self.browsers.grant_if_free(session)
        self.refresh_mode_widgets()

    def _on_disconnect(self, client) -> None:
        was_controller = self.browsers.remove(client)
        self.live_feed.stats.forget_client(client.client_id)
        self.attention_overlay_changed()
        if was_controller:
            self.modes.fault("controlling browser disconnected")
            self._put(self.channels.commands, HaltRobot("controlling browser disconnected"))  # a real stop
            self._warn("the controlling browser disconnected: motion stopped")
        self.refresh_mode_widgets()

    def take_control(self, session: ClientSession) -> bool:
        """Control for this browser if nobody holds it; True when it holds control (now or already)."""
        if self.browsers.take(session):
            self.refresh_mode_widgets()
            return True
        return self.browsers.may_control(session)

    def release_control(self, session: ClientSession) -> None:
        if self.browsers.release(session):
            self.modes.fault("control released")
            self.refresh_mode_widgets()

    def attention_overlay_changed(self) -> None:
        """Ask the worker for attention maps on every frame only while some browser shows them."""
        wanted = self.browsers.attention_change()
        if wanted is not None:
            with contextlib.suppress(queue.Full):
                self.inference_channels.commands.put_nowait(AttentionWanted(wanted))

    def refresh_mode_widgets(self) -> None:
        for session in self.browsers.all():
            with contextlib.suppress(Exception):
                refresh_mode(self, session)

    def refresh_status_widgets(self) -> None:
        for session in self.browsers.all():
            with contextlib.suppress(Exception):
                refresh_status(self, session)

    def status_snapshot(self) -> dict:
        """The numbers on the status panel (also used by tests and the benchmark)."""
        return status_snapshot(self)
