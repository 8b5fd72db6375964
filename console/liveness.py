"""Liveness: the limits the supervisor holds the workers' heartbeats to (console.signals.Heartbeat, stamped by
each worker's main loop), TELEOP's hold on a stale frame, and the controlling browser's keepalive pings.

Limits, from the longest gaps between beats measured on the shared 2-core development machine (load average
7-11, real simulator and shipped models; see docs/design.md "Liveness"):
- control process 1.5 s (longest gap seen 0.47 s; 0.89 s with the console itself under `nice -n 10`, and
  false latches at 0.8 s once the page drew 20 frames/s on the loaded machine). The latch tells the operator; it
  cannot reach a robot whose owner hangs, and need not: a hung simulator does not move, and GRBL runs out of what
  the driver keeps queued (at most 1 mm / 6 deg) within tens of ms (the fault suite measures it). A new simulator
  episode (~4.5 s of MuJoCo and renderer setup in the loop, the robot IDLE) announces itself with
  `Heartbeat.pause`.
- inference worker 3 s (longest gap seen 0.85 s; 1.85 s niced): a hung model already holds the robot still
  through the stale-frame rules (0.5 s, autonomy and TELEOP), so the latch may wait out a slow model forward
  rather than stop a working console.
"""
from __future__ import annotations

import contextlib
import queue
import threading
import time
import weakref
from typing import TYPE_CHECKING

from console.messages import CancelMoves, HaltRobot
from console.modes import Mode

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.messages import InferenceResult

CONTROL_PROCESS = "control process"
INFERENCE_WORKER = "inference worker"
WORKER_LIMITS_S = {CONTROL_PROCESS: 1.5, INFERENCE_WORKER: 3.0}
NEW_EPISODE_PAUSE_S = 30.0  # a new simulator episode blocks the control loop this long at most
_lost_connections: weakref.WeakSet = weakref.WeakSet()  # controllers' connections already cut as lost
_stalled_connections: weakref.WeakSet = weakref.WeakSet()  # controllers' connections whose pings wait: motion stopped


class WorkerWatch:
    """The supervisor's check of both workers' heartbeats: which are hung now, and which just came back."""

    def __init__(self, limits_s: dict[str, float] | None = None) -> None:
        self.limits_s = dict(WORKER_LIMITS_S if limits_s is None else limits_s)
        self.ages_s: dict[str, float | None] = {}  # at the last check
        self.hung: dict[str, str] = {}  # worker -> the message its hang latched STOP with

    def check(self, heartbeats: dict, alive: dict[str, bool], now: float | None = None) -> tuple[list[str], list[str]]:
        """(messages of workers that just hung, messages of hung workers that beat again). A worker not
        alive is left to the death check (its heartbeat still counts for `responding`)."""
        now = time.monotonic() if now is None else now
        hung, back = [], []
        for name, heartbeat in heartbeats.items():
            age = None if heartbeat is None else heartbeat.age_s(now)
            self.ages_s[name] = age
            if age is None or not alive.get(name, False):
                continue
            limit = self.limits_s[name]
            if age > limit and name not in self.hung:
                self.hung[name] = f"{name} not responding for {age:.1f} s: robot stopped"
                hung.append(self.hung[name])
            elif age <= limit and name in self.hung:
                back.append(self.hung.pop(name))
        return hung, back

    def responding(self, name: str) -> bool:
        """False while `name` is hung or dead (its heartbeat older than its limit)."""
        age = self.ages_s.get(name)
        return name not in self.hung and (age is None or age <= self.limits_s[name])


def watch_workers(app: ConsoleApp) -> None:
    """Supervisor step: a hung worker latches STOP with its name (as a dead one does); when it beats again,
    the operator may reset the stop (the latch itself stays until then)."""
    hung, back = app.worker_watch.check(app.workers.heartbeats(), app.workers.alive())
    for message in hung:
        app._worker_failed(message)
    for message in back:
        if app.worker_dead == message:
            app.worker_dead = None
        app._warn(message.split(" not responding")[0] + " responding again: press Reset stop when safe")


class StaleFrameHold:
    """TELEOP: the operator's moves go out only while the newest processed frame is fresh, by autonomy's rule
    (processed less than `stale_frame_s` ago, and it was less than `stale_frame_s` old when it arrived)."""

    def __init__(self, stale_frame_s: float) -> None:
        self.stale_frame_s = float(stale_frame_s)
        self.note: str | None = None  # "frame stale (X.X s): holding still" while holding
        self._lock = threading.Lock()

    def why_stale(self, result: InferenceResult | None, last_result_s: float | None, now: float) -> str:
        """'' when the newest frame is fresh, else what the operator is told."""
        if result is None or last_result_s is None:
            return "frame stale (no frame processed yet): holding still"
        arrived_age_s = last_result_s - result.frame.acquired_s
        if now - last_result_s > self.stale_frame_s or arrived_age_s > self.stale_frame_s:
            return f"frame stale ({now - result.frame.acquired_s:.1f} s): holding still"
        return ""

    def update(self, why: str) -> bool:
        """Record this check; True when a hold starts now (warn once, cancel pending moves)."""
        with self._lock:
            starts = bool(why) and self.note is None
            self.note = why or None
            return starts


def teleop_frame_hold(app: ConsoleApp) -> bool:
    """Call inside modes.holding(Mode.TELEOP), before an operator move: True when the move must be refused
    (stale frame). The first refusal of a hold cancels any pending operator move and warns once."""
    why = app.frame_hold.why_stale(app.latest_result, app.last_result_s, time.monotonic())
    if app.frame_hold.update(why):
        _start_hold(app, why)
    return bool(why)


def watch_teleop_frames(app: ConsoleApp) -> None:
    """Supervisor step: a frame going stale in TELEOP holds the robot at once, even with no jog coming in."""
    with app.modes.holding(Mode.TELEOP) as teleop:
        if teleop:
            teleop_frame_hold(app)
        else:
            app.frame_hold.update("")


def _start_hold(app: ConsoleApp, why: str) -> None:
    if app.channels is not None:  # inside the mode lock: after any move sent while the frame was fresh
        with contextlib.suppress(queue.Full):
            app.channels.commands.put_nowait(CancelMoves(("operator",)))
            app.channels.commands.put_nowait(HaltRobot(why))  # what GRBL still has queued stops too
    app._warn(why)


def _controller_connection(app: ConsoleApp):
    """(the controlling browser's websockets ServerConnection, viser's event loop), or (None, None).

    viser 1.1.1 keeps them as WebsockServer._live_connections / _background_event_loop (no public API)."""
    controller_id = app.browsers.controller_id
    websock = getattr(app.server, "_websock_server", None)
    if controller_id is None or websock is None:
        return None, None
    connection = getattr(websock, "_live_connections", {}).get(controller_id)
    return connection, getattr(websock, "_background_event_loop", None)


def unanswered_ping_s(connection, now: float | None = None) -> float | None:
    """Seconds the oldest ping without a pong has waited (None: none waiting); inf once the connection is no
    longer open (websockets' own keepalive gave up: it then waits up to its close timeout for the TCP close)."""
    from websockets.protocol import State

    if connection.state is not State.OPEN:
        return float("inf")
    now = time.monotonic() if now is None else now  # the event loop's clock is time.monotonic()
    stamps = [stamp for _future, stamp in list(connection.pending_pings.values())]
    return now - min(stamps) if stamps else None


def watch_controller(app: ConsoleApp) -> None:
    """Supervisor step: the controlling browser's keepalive pings (console.web_access) go unanswered for
    PING_TIMEOUT_S (a silent network cut, a frozen machine, or a busy one): motion stops and the robot halts at
    once; the browser keeps its page and control, and the operator engages again once it answers. Unanswered for
    DROP_AFTER_S (or closed), the connection is cut, so that viser's disconnect callbacks run now, not after the
    close handshake times out."""
    from console.web_access import DROP_AFTER_S, PING_TIMEOUT_S

    connection, loop = _controller_connection(app)
    if connection is None or connection in _lost_connections:
        return
    try:
        waited_s = unanswered_ping_s(connection)
    except (AttributeError, RuntimeError):  # a websockets without pending_pings: the keepalive alone decides
        return
    if waited_s is None or waited_s <= PING_TIMEOUT_S:
        if connection in _stalled_connections:
            _stalled_connections.discard(connection)
            app._warn("the controlling browser answers again: engage TELEOP or AUTONOMOUS to move")
        return
    if connection not in _stalled_connections:
        _stalled_connections.add(connection)
        # Closed: the event viser's disconnect callback reports too, with the same words whichever runs first.
        reason = ("controlling browser disconnected" if waited_s == float("inf")
                  else f"controlling browser lost (no answer for {waited_s:.1f} s)")
        app.modes.fault(reason)
        app._put(app.channels.commands, HaltRobot(reason))
        app._warn(f"the {reason}: motion stopped")
    if waited_s <= DROP_AFTER_S:
        return
    _lost_connections.add(connection)
    transport = getattr(connection, "transport", None)
    if loop is not None and transport is not None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: the server is going away anyway
            loop.call_soon_threadsafe(transport.abort)
