"""The control loop's rules (moves used once, stale moves dropped, STOP latch) and worker failure handling.

The loop runs in a thread here with the toy plant; the app-level tests start the real worker processes
(spawn) with the toy plant / model / policy so they stay fast.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from console_standins import TOY_FACTORIES, ToyPlant, grbl_control_loop, wait_for

from console.app import ConsoleApp, ConsoleConfig
from console.autonomy import STALE_FRAME_STOP
from console.cli import main as cli_main
from console.control.channels import make_channels
from console.control.config import ControlConfig
from console.control.loop import ControlLoop
from console.messages import CancelMoves, ControlStatus, MoveRequest, ResetStop, StopAck
from console.modes import Mode


class LoopHarness:
    def __init__(self, rate_hz=50.0, max_command_age_s=0.3):
        self.channels = make_channels()
        config = ControlConfig(rate_hz=rate_hz, max_command_age_s=max_command_age_s, plant_factory=ToyPlant)
        self.loop = ControlLoop(config, self.channels)
        self.thread = threading.Thread(target=self.loop.run, daemon=True)
        self.statuses: list[ControlStatus] = []
        self.events = []

    def __enter__(self):
        self.thread.start()
        wait_for(lambda: self.loop.plant is not None, 5, "the plant")
        return self

    def __exit__(self, *exc):
        self.channels.shutdown.set()
        self.thread.join(timeout=5)
        for q in (self.channels.commands, self.channels.status, self.channels.events, self.channels.frames):
            q.cancel_join_thread()  # frames nobody read must not block the interpreter's exit

    def pump(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                self.statuses.append(self.channels.status.get(timeout=0.01))
            except Exception:  # noqa: BLE001 - queue.Empty
                pass
            while not self.channels.events.empty():
                self.events.append(self.channels.events.get())

    def move(self, action, age_s=0.0, source="operator"):
        self.channels.commands.put(MoveRequest(action, source, time.monotonic() - age_s))

    def right_after_a_tick(self):
        """Return just after a status arrives: the loop reads its commands again only at the next tick."""
        count = len(self.statuses)
        while len(self.statuses) == count:
            self.statuses.append(self.channels.status.get(timeout=5))


def test_a_move_is_used_once_and_stale_moves_are_dropped():
    with LoopHarness() as h:
        h.pump(0.1)
        h.move((0.5, 0.0))
        h.pump(0.3)
        assert h.loop.plant.inserted_mm == pytest.approx(1.0)  # one step of 0.5 * 2 mm, not one per tick
        h.move((1.0, 0.0), age_s=5.0)  # too old: the watchdog drops it
        h.pump(0.3)
        assert h.loop.plant.inserted_mm == pytest.approx(1.0)
        assert sum(s.applied_source == "operator" for s in h.statuses) == 1


def test_a_move_cancelled_for_its_source_is_never_applied():
    """Autonomy ends with the policy's last move still waiting: the cancel that follows it drops it."""
    # Ticks 0.5 s apart (moves live 2 s): both items arrive before the next tick reads its commands.
    with LoopHarness(rate_hz=2.0, max_command_age_s=2.0) as h:
        h.right_after_a_tick()
        h.move((1.0, 0.0), source="policy")
        h.channels.commands.put(CancelMoves(("policy",)))
        h.pump(1.2)
        assert h.loop.plant.inserted_mm == 0.0
        assert all(s.applied_source == "none" for s in h.statuses)
        h.right_after_a_tick()
        h.move((0.5, 0.0))  # the operator's move is not the policy's: it stays
        h.channels.commands.put(CancelMoves(("policy",)))
        h.pump(1.2)
        assert h.loop.plant.inserted_mm == pytest.approx(1.0)
        assert [s.applied_source for s in h.statuses if s.applied_source != "none"] == ["operator"]


def test_stop_latches_until_event_cleared_and_reset_sent():
    with LoopHarness() as h:
        h.pump(0.1)
        h.channels.stop_time.value = time.monotonic()
        h.channels.stop_event.set()
        h.pump(0.2)
        assert any(isinstance(e, StopAck) for e in h.events)
        ack = next(e for e in h.events if isinstance(e, StopAck))
        assert ack.event_set_s <= ack.seen_s <= ack.robot_stopped_s
        for _ in range(5):
            h.move((1.0, 0.0))
            h.pump(0.05)
        assert h.loop.plant.inserted_mm == 0.0
        h.channels.commands.put(ResetStop())  # the Event is still set: the latch holds
        h.pump(0.1)
        h.move((1.0, 0.0))
        h.pump(0.1)
        assert h.loop.plant.inserted_mm == 0.0 and h.statuses[-1].stopped
        h.channels.stop_event.clear()
        h.channels.commands.put(ResetStop())
        h.pump(0.1)
        h.move((1.0, 0.0))
        h.pump(0.1)
        assert h.loop.plant.inserted_mm == pytest.approx(2.0)
        assert not h.statuses[-1].stopped


@pytest.fixture
def toy_console(tmp_path):
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path / "runs", control_factories=TOY_FACTORIES))
    app.start()
    assert app.wait_ready(60)
    yield app
    app.close()


def test_dead_control_process_stops_and_says_so(toy_console):
    app = toy_console
    app.modes.request_teleop()
    app.workers.control_proc.kill()
    wait_for(lambda: app.worker_dead is not None, 10, "the console to notice")
    assert "control process died" in app.worker_dead
    assert app.modes.mode is Mode.STOPPED
    assert app.reset_stop().accepted is False  # not while a worker is dead
    assert any("control process" in w for _, w in app.warnings)


def test_dead_inference_worker_stops_the_robot(toy_console):
    app = toy_console
    app.modes.request_teleop()
    app.workers.inference_proc.kill()
    wait_for(lambda: app.worker_dead is not None, 10, "the console to notice")
    assert app.channels.stop_event.is_set()  # the robot is told to stop
    wait_for(lambda: app.latest_status is not None and app.latest_status.stopped, 5, "the loop to latch")
    assert app.modes.mode is Mode.STOPPED


def test_autonomy_refused_without_fresh_frames_and_overridden_by_jog(toy_console):
    """The inference worker frozen (SIGSTOP): AUTONOMOUS is refused ("no fresh frame") and the robot never
    moves; with frames flowing again it is accepted, drives, and an operator jog takes over at once."""
    app = toy_console
    pid = app.workers.inference_proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        wait_for(lambda: not app.autonomy_ready()[0], 5, "the newest frame to go stale")
        refused = app.request_autonomy()
        assert not refused.accepted and refused.reason == "refused AUTONOMOUS: no fresh frame", refused.reason
        assert app.modes.mode is Mode.IDLE
        time.sleep(0.2)
        assert not any(s.applied_source == "policy" for s in list(app.status_history))
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_for(lambda: app.request_autonomy().accepted, 10, "autonomy accepted on fresh frames")
    wait_for(lambda: app.latest_status.advance_mm > 2.0, 10, "the policy to advance the toy wire")
    assert app.operator_move((0.0, 0.5), "jog button")
    assert app.modes.mode is Mode.TELEOP and "override" in app.modes.reason


def test_autonomy_stops_when_frames_stop_and_the_policy_moves_no_more(toy_console):
    """The inference worker hangs (SIGSTOP): within the stale-frame limit autonomy drops to IDLE, no policy
    move is applied after it, and once frames flow again autonomy can be engaged again."""
    app = toy_console
    stops = []
    app.modes.add_listener(lambda t: stops.append((time.monotonic(), t.reason))
                           if t.accepted and t.previous is Mode.AUTONOMOUS else None)
    assert app.request_autonomy().accepted
    wait_for(lambda: any(s.applied_source == "policy" for s in list(app.status_history)), 10, "the policy driving")
    hung_s = time.monotonic()
    os.kill(app.workers.inference_proc.pid, signal.SIGSTOP)
    try:
        wait_for(lambda: app.modes.mode is Mode.IDLE, 5, "autonomy to stop")
        stopped_s, reason = stops[-1]
        assert reason.startswith(STALE_FRAME_STOP), reason
        assert stopped_s - hung_s < app.config.stale_frame_s + 0.5
        wait_for(lambda: sum(s.tick_started_s > stopped_s for s in list(app.status_history)) >= 10, 5, "ticks")
        assert all(s.applied_source == "none" for s in list(app.status_history) if s.tick_started_s > stopped_s)
        assert not app.request_autonomy().accepted  # still no fresh frame: refused
    finally:
        os.kill(app.workers.inference_proc.pid, signal.SIGCONT)
    wait_for(lambda: app.request_autonomy().accepted and app.modes.mode is Mode.AUTONOMOUS, 10, "autonomy again")


def test_recording_and_export_as_demonstrations(tmp_path):
    from common.formats.demos import read_episodes
    from console.rrd_reader import read_columns

    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path / "runs", control_factories=TOY_FACTORIES))
    app.start()
    try:
        assert app.wait_ready(60)
        app.modes.request_teleop()
        for _ in range(15):
            app.operator_move((0.5, 0.1))
            time.sleep(0.05)
        app.request_autonomy()
        time.sleep(0.5)
    finally:
        app.close()
    columns = read_columns(app.run_path)
    assert len(columns["/ap/image"]["frame"]) == app.frames_processed
    assert json.loads(columns["/config"]["TextDocument:text"][0][0] if isinstance(
        columns["/config"]["TextDocument:text"][0], list) else columns["/config"]["TextDocument:text"][0])[
        "robot"] == "sim"
    out = tmp_path / "demos"
    assert cli_main(["review", str(app.run_path), "--export-demos", str(out)]) == 0
    (episode,) = read_episodes(out)
    assert episode.steps and {s.source for s in episode.steps} <= {"operator", "policy"}
    assert {"operator", "policy"} <= {s.source for s in episode.steps}
    applied = {(round(s.applied_action[0], 6), round(s.applied_action[1], 6), s.applied_source)
               for s in list(app.status_history) if s.applied_source != "none"}
    moved = [s for s in list(app.status_history) if s.applied_source != "none"]
    assert len(moved) // 2 <= len(episode.steps) <= len(moved)  # a step whose frame was dropped is skipped
    for step in episode.steps:
        assert (round(step.action[0], 6), round(step.action[1], 6), step.source) in applied
    inserted = [s.inserted_mm for s in episode.steps]
    assert inserted == sorted(inserted)  # the toy wire only advances: positions before each step grow
    assert set(episode.meta["target_px"]) == {"ap", "lat"}
    first = episode.steps[0]
    assert (out / first.frame_ids["ap"]).exists() and (out / first.frame_ids["lat"]).exists()
    assert all(-1.0 <= a <= 1.0 for s in episode.steps for a in s.action)
    # The export is what `splineformer train-policy` reads: it loads it and trains on every exported step
    # (the image-only kind here: the shape model's predictions of the toy frames would say nothing).
    run = tmp_path / "policy"
    assert cli_main(["train-policy", "--data", str(out), "--kind", "image-bc", "--epochs", "1", "--image-px", "32",
                     "--batch-size", "8", "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["train_steps"] + summary["val_steps"] == len(episode.steps)


def test_cli_errors_are_one_clear_line(tmp_path, capsys):
    assert cli_main(["console", "--host", "0.0.0.0"]) == 2
    assert "--passcode is required" in capsys.readouterr().err
    assert cli_main(["review", str(tmp_path / "nope.rrd")]) == 2
    assert "recording not found" in capsys.readouterr().err
    assert cli_main(["console", "--robot", "grbl"]) == 2
    assert "--serial-port" in capsys.readouterr().err
    assert cli_main(["console", "--source", str(tmp_path / "missing.mp4")]) == 2
    assert "missing.mp4" in capsys.readouterr().err


def test_grbl_robot_behind_the_control_loop_jogs_and_stops():
    """The real GRBL driver + safety layer on a fake GRBL 1.1 board (pseudo-terminal)."""
    from hardware.grbl.fake import FakeGrbl
    from hardware.grbl.protocol import JOG_CANCEL

    with FakeGrbl() as board:
        with grbl_control_loop(board) as (loop, channels):
            for _ in range(10):
                channels.commands.put(MoveRequest((0.5, 0.0), "operator", time.monotonic()))
                time.sleep(0.05)
            wait_for(lambda: board.mpos[0] > 0.5, 10, "the board to move")
            assert any(line.startswith("$J=") for line in board.received_lines())
            board.clear_received()
            channels.stop_event.set()
            wait_for(lambda: JOG_CANCEL in board.received_realtime(), 5, "jog cancel on the wire")
            wait_for(lambda: not board.moving, 5, "the board to stop")
            held = board.mpos[0]
            for _ in range(5):
                channels.commands.put(MoveRequest((1.0, 0.0), "operator", time.monotonic()))
                time.sleep(0.05)
            time.sleep(0.3)
            assert board.mpos[0] == pytest.approx(held, abs=1e-6)  # latched: nothing reaches the board


def test_a_video_source_that_ends_is_reported_not_fatal(tmp_path):
    import cv2
    import numpy as np

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (96, 96))
    for i in range(10):
        frame = np.full((96, 96, 3), 180, np.uint8)
        frame[40 + i:, 47:49] = 30
        writer.write(frame)
    writer.release()
    app = ConsoleApp(ConsoleConfig(source=str(video), http_port=0, runs_dir=tmp_path / "runs",
                                   control_factories=TOY_FACTORIES))
    app.start()
    try:
        assert app.wait_ready(60)
        wait_for(lambda: app.source_note is not None and "ended" in app.source_note, 20, "the end of the video")
        assert app.planes == ("ap",)
        assert 1 <= app.frames_processed <= 10
        assert any("ended" in w for _, w in app.warnings)
        assert app.worker_dead is None and app.workers.inference_proc.is_alive() and app.workers.control_proc.is_alive()
        app.modes.request_teleop()
        # No fresh frame any more: the operator's jog is held (TELEOP's stale-frame rule), the console says why.
        wait_for(lambda: not app.operator_move((0.5, 0.0)), 5, "jogs held on the ended source's last frame")
        assert app.modes.mode is Mode.TELEOP and app.status_snapshot()["frame_hold"].startswith("frame stale (")
    finally:
        app.close()


CRASH_SCRIPT = """
import sys, time
sys.path.insert(0, {standins!r})
from console_standins import TOY_FACTORIES
from console.app import ConsoleApp, ConsoleConfig

if __name__ == "__main__":
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir={runs!r}, control_factories=TOY_FACTORIES))
    app.start()
    app.wait_ready(60)
    print("RUN", app.run_path, flush=True)
    while True:
        print("FRAMES", app.recorder.frames_recorded, flush=True)
        time.sleep(0.1)
"""


def test_a_crash_loses_at_most_about_a_second_of_recording(tmp_path):
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from console.rrd_reader import read_columns

    script = tmp_path / "crash.py"
    script.write_text(CRASH_SCRIPT.format(standins=str(Path(__file__).parent), runs=str(tmp_path / "runs")))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    run, written = None, 0
    try:
        deadline = time.monotonic() + 90
        for line in proc.stdout:
            if line.startswith("RUN"):
                run = Path(line.split(maxsplit=1)[1].strip())
            elif line.startswith("FRAMES"):
                written = int(line.split()[1])
                if written >= 60 or time.monotonic() > deadline:
                    break
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the console and its workers die at once, no clean shutdown
        proc.wait(timeout=10)
    assert run is not None and written >= 60
    frames = read_columns(run)["/ap/image"]["frame"]
    # ~20 frames/s: at most about one second (plus the 0.1 s print period) may be lost.
    assert len(frames) >= written - 25, (len(frames), written)


def test_a_new_episode_starts_a_new_recording(toy_console):
    from console.rrd_reader import read_columns

    app = toy_console
    first = app.run_path
    app.new_episode("lcca")
    assert app.run_path != first and app.target == "lcca"
    wait_for(lambda: app.recorder.frames_recorded > 3, 10, "frames in the new recording")
    app.close()
    assert read_columns(first)["/ap/image"]["frame"] and read_columns(app.run_path)["/ap/image"]["frame"]
