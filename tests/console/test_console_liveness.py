"""Liveness (issue #20 part 2): TELEOP holds still on a stale frame; a hung worker (SIGSTOP) latches STOP with
its name; the controlling browser lost (clean close or a silent network cut) stops motion and halts the robot.

Real worker processes (spawn) with the toy plant / model / policy, the real viser server and websockets; the
network cut is a TCP proxy between a raw websocket client and the console that stops forwarding while keeping
both sockets open. The GRBL halt runs the real driver on the fake board (pseudo-terminal).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from console_standins import TOY_FACTORIES, ToyPlant, grbl_control_loop, wait_for

from console.app import ConsoleApp, ConsoleConfig
from console.control.channels import make_channels
from console.control.config import ControlConfig
from console.control.loop import ControlLoop
from console.faults.net import CuttableProxy
from console.liveness import CONTROL_PROCESS, INFERENCE_WORKER, WORKER_LIMITS_S
from console.messages import HaltRobot, MoveRequest
from console.modes import Mode
from console.viser_wire import ViserWireClient

CHECK_MARGIN_S = 0.3  # the supervisor checks every 50 ms; the rest is scheduling on a loaded machine


@pytest.fixture
def toy_console(tmp_path):
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path / "runs", control_factories=TOY_FACTORIES,
                                   record=False))
    app.start()
    assert app.wait_ready(60)
    yield app
    app.close()


def applied_after(app, source: str, after_s: float) -> list:
    return [s for s in list(app.status_history) if s.applied_source == source and s.tick_started_s > after_s]


# --------------------------------------------------------------------------------------- TELEOP stale frame


def test_teleop_refuses_jogs_on_a_stale_frame_warns_once_and_accepts_them_when_frames_return(toy_console):
    app = toy_console
    app.modes.request_teleop()
    assert app.operator_move((0.5, 0.0))
    pid = app.workers.inference_proc.pid
    os.kill(pid, signal.SIGSTOP)
    frozen_s = time.monotonic()
    try:
        refused_s = None
        while time.monotonic() - frozen_s < 3.0:
            if not app.operator_move((0.5, 0.0)):
                refused_s = time.monotonic()
                break
            time.sleep(0.02)
        assert refused_s is not None and refused_s - frozen_s < app.config.stale_frame_s + 0.2
        assert app.modes.mode is Mode.TELEOP  # the operator keeps TELEOP; only the moves are held
        for _ in range(10):  # the operator keeps jogging: every one is refused
            assert not app.operator_move((0.5, 0.0))
            time.sleep(0.03)
        note = app.status_snapshot()["frame_hold"]
        assert note is not None and note.startswith("frame stale (") and note.endswith("s): holding still")
        stale_warnings = [w for _, w in app.warnings if w.startswith("frame stale (")]
        assert len(stale_warnings) == 1, stale_warnings
        assert applied_after(app, "operator", refused_s + 0.06) == []  # nothing moved once held (one tick's grace)
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_for(lambda: app.operator_move((0.5, 0.0)), 5, "jogs accepted again on fresh frames")
    wait_for(lambda: applied_after(app, "operator", time.monotonic() - 1.0), 5, "the jog to move the robot")
    assert app.status_snapshot()["frame_hold"] is None
    assert app.worker_dead is None  # a short freeze holds the robot still; it does not latch STOP


# ------------------------------------------------------------------------------------------ hung workers


@pytest.mark.parametrize("worker", [CONTROL_PROCESS, INFERENCE_WORKER])
def test_a_hung_worker_latches_stop_with_its_name_and_refuses_reset_while_hung(toy_console, worker):
    app = toy_console
    app.modes.request_teleop()
    proc = app.workers.control_proc if worker == CONTROL_PROCESS else app.workers.inference_proc
    limit_s = WORKER_LIMITS_S[worker]
    os.kill(proc.pid, signal.SIGSTOP)
    frozen_s = time.monotonic()
    try:
        wait_for(lambda: app.modes.mode is Mode.STOPPED, limit_s + 2.0, "STOP latched")
        latched_s = time.monotonic()
        assert limit_s - 0.2 < latched_s - frozen_s < limit_s + CHECK_MARGIN_S  # not before the limit
        assert app.worker_dead.startswith(f"{worker} not responding for ")
        assert app.worker_dead.endswith("s: robot stopped") and app.modes.reason == app.worker_dead
        assert app.channels.stop_event.is_set()  # the control process latches on it when it runs again
        assert any(w.startswith(f"{worker} not responding") for _, w in app.warnings)
        assert app.reset_stop().accepted is False
        snapshot = app.status_snapshot()
        assert snapshot[{CONTROL_PROCESS: "control_responding", INFERENCE_WORKER: "inference_responding"}[worker]] is False
        if worker == CONTROL_PROCESS:
            assert snapshot["robot_connected"] is False  # the status no longer says "connected"
        assert proc.is_alive()  # hung, not dead: only the heartbeat shows it
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    wait_for(lambda: app.worker_dead is None, 5, "the worker to answer again")
    assert any(w == f"{worker} responding again: press Reset stop when safe" for _, w in app.warnings)
    assert app.modes.mode is Mode.STOPPED  # still latched until the operator acts
    wait_for(lambda: app.reset_stop().accepted, 5, "reset allowed once it responds")
    assert app.modes.mode is Mode.IDLE


# --------------------------------------------------------------------------------------- HaltRobot message


class CountingStopPlant(ToyPlant):
    def __init__(self, config) -> None:
        super().__init__(config)
        self.stops_now = 0

    def stop_now(self) -> bool:
        self.stops_now += 1
        return False


def test_halt_robot_stops_the_plant_drops_the_pending_move_and_does_not_latch():
    channels = make_channels()
    loop = ControlLoop(ControlConfig(rate_hz=2.0, max_command_age_s=2.0, plant_factory=CountingStopPlant), channels)
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: loop.tick >= 1, 5, "a first tick")
        ticked = loop.tick
        wait_for(lambda: loop.tick > ticked, 5, "the next tick")  # now ~0.5 s until the loop reads commands again
        channels.commands.put(MoveRequest((1.0, 0.0), "operator", time.monotonic()))
        channels.commands.put(HaltRobot("test"))
        wait_for(lambda: loop.halts == 1, 5, "the halt")
        assert loop.plant.stops_now == 1 and loop.plant.inserted_mm == 0.0  # the pending move was dropped
        assert not loop.latched
        channels.commands.put(MoveRequest((0.5, 0.0), "operator", time.monotonic()))
        wait_for(lambda: loop.plant.inserted_mm == pytest.approx(1.0), 5, "a later move")  # not latched
    finally:
        channels.shutdown.set()
        thread.join(timeout=5)
        for q in (channels.commands, channels.status, channels.events, channels.frames):
            q.cancel_join_thread()


def test_halt_robot_sends_grbl_jog_cancel_mid_jog():
    from hardware.grbl.fake import FakeGrbl
    from hardware.grbl.protocol import JOG_CANCEL

    with FakeGrbl() as board:
        with grbl_control_loop(board) as (loop, channels):
            for _ in range(6):
                channels.commands.put(MoveRequest((1.0, 0.0), "operator", time.monotonic()))
                time.sleep(0.05)
            wait_for(lambda: board.moving, 5, "the board to jog")
            board.clear_received()
            channels.commands.put(HaltRobot("test"))
            wait_for(lambda: JOG_CANCEL in board.received_realtime(), 5, "jog cancel on the wire")
            wait_for(lambda: loop.halts == 1, 5, "the halt to end (GrblPlant.stop_now waits for GRBL to leave Jog)")
            assert not board.moving and not loop.latched


# ------------------------------------------------------------------------------------ the browser is lost


def raw_viser_client(port: int) -> ViserWireClient:
    """A browser stand-in through `port`; its reader thread keeps reading (pongs go out by themselves)."""
    return ViserWireClient(f"ws://127.0.0.1:{port}")


def mode_changes(app) -> list:
    changes = []
    app.modes.add_listener(lambda t: changes.append((time.monotonic(), t)) if t.accepted else None)
    return changes


@pytest.mark.parametrize("moving", [Mode.AUTONOMOUS, Mode.TELEOP])
def test_a_silent_network_cut_of_the_controlling_browser_stops_motion_and_halts_the_robot_within_1_s(toy_console,
                                                                                                      moving):
    app = toy_console
    source = "policy" if moving is Mode.AUTONOMOUS else "operator"
    proxy = CuttableProxy(app.port)
    ws = raw_viser_client(proxy.port)
    jogging = threading.Event()

    def jog() -> None:  # the operator's browser holds a jog button (its messages stop with the cut)
        while jogging.is_set():
            app.operator_move((0.3, 0.0))
            time.sleep(0.05)

    try:
        wait_for(lambda: app.browsers.controller_id is not None, 10, "the raw client to hold control")
        changes = mode_changes(app)
        if moving is Mode.AUTONOMOUS:
            assert app.request_autonomy().accepted
        else:
            app.modes.request_teleop()
            jogging.set()
            threading.Thread(target=jog, daemon=True).start()
        wait_for(lambda: applied_after(app, source, 0.0), 10, "the robot moving")
        time.sleep(1.0)  # several keepalive pings answered through the proxy: the link is healthy
        assert app.modes.mode is moving
        halts_before = app.latest_status.halts
        cut_s = proxy.cut()
        jogging.clear()
        wait_for(lambda: app.modes.mode is not moving, 5, "motion to stop")
        left_s, left = next((s, t) for s, t in changes if t.previous is moving)
        assert left.mode is Mode.IDLE and "controlling browser lost" in left.reason, left.reason
        wait_for(lambda: app.latest_status.halts > halts_before, 5, "the halt to reach the control loop")
        halted_s = app.latest_status.halted_s
        print(f"{moving.value}: cut -> IDLE {left_s - cut_s:.3f} s, cut -> robot halted {halted_s - cut_s:.3f} s")
        assert left_s - cut_s < 1.0 and halted_s - cut_s < 1.0
        time.sleep(0.3)
        assert applied_after(app, source, halted_s) == []  # still since the halt
        assert app.modes.mode is Mode.IDLE and not app.latest_status.stopped  # a halt, not the STOP latch
        wait_for(lambda: app.browsers.controller_id is None, 5, "the lost browser's session to end")
    finally:
        jogging.clear()
        proxy.close()
        ws.close()


def test_a_clean_disconnect_of_the_controlling_browser_in_teleop_halts_the_robot(toy_console):
    app = toy_console
    ws = raw_viser_client(app.port)
    wait_for(lambda: app.browsers.controller_id is not None, 10, "the raw client to hold control")
    app.modes.request_teleop()
    assert app.operator_move((0.5, 0.0))
    wait_for(lambda: app.latest_status is not None, 5, "a status")
    halts_before = app.latest_status.halts
    closed_s = time.monotonic()
    ws.close()
    wait_for(lambda: app.modes.mode is Mode.IDLE, 5, "TELEOP to end")
    assert "controlling browser disconnected" in app.modes.reason
    wait_for(lambda: app.latest_status.halts > halts_before, 5, "the halt to reach the control loop")
    assert app.latest_status.halted_s - closed_s < 1.0
    halted_s = app.latest_status.halted_s
    time.sleep(0.3)
    assert app.modes.mode is Mode.IDLE and applied_after(app, "operator", halted_s) == []
    assert not app.latest_status.stopped  # a halt, not the STOP latch
