"""`splineformer console` and `splineformer review` as real processes: signals shut the console down cleanly,
`review` launches the Rerun viewer on the run and refuses what is not a recording in one line (`review --web`:
test_review_web.py, test_review_browser.py).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from console.cli import main as cli_main
from console.ports import free_local_port
from console.rrd_reader import read_columns

SPLINEFORMER = Path(sys.executable).with_name("splineformer")


def _wait_for_line(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    raise AssertionError(f"{text!r} never printed (exit {proc.poll()}):\n{path.read_text(errors='replace')}")


@pytest.mark.parametrize("how", ["SIGTERM to the console", "Ctrl-C (SIGINT to the whole process group)"])
def test_signal_stops_the_console_cleanly_and_saves_the_run(tmp_path, how):
    """The real console (simulator, shipped model): a signal stops the robot, joins the workers, closes the
    recording, prints the `run saved` line, exits 0, and leaves no leaked semaphores behind."""
    if not SPLINEFORMER.exists():
        pytest.skip(f"{SPLINEFORMER} not installed")
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    runs = tmp_path / "runs"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen([str(SPLINEFORMER), "console", "--http-port", str(free_local_port()), "--runs-dir", str(runs)],
                                stdout=stdout, stderr=stderr, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _wait_for_line(out, "console ready", proc, 300)
        time.sleep(1.0)  # a few frames into the recording
        if how.startswith("SIGTERM"):
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal does on Ctrl-C: every process of the console
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stdout_text, stderr_text = out.read_text(), err.read_text()
    assert rc == 0, (rc, stdout_text, stderr_text)
    name = "SIGTERM" if how.startswith("SIGTERM") else "SIGINT"
    assert f"console stopped ({name} received)" in stdout_text
    saved = [line for line in stdout_text.splitlines() if line.startswith("run saved: splineformer review ")]
    assert saved, stdout_text
    assert "leaked" not in stderr_text and "resource_tracker" not in stderr_text, stderr_text
    assert "Traceback" not in stderr_text, stderr_text
    path = Path(saved[0].rsplit(" ", 1)[1])
    assert path.parent == runs and path.exists()
    # The Past-runs web viewer was served on loopback and went with the console.
    (viewer,) = [line for line in stdout_text.splitlines() if line.startswith("Rerun web viewer: http://127.0.0.1:")]
    viewer_port = int(viewer.split()[3].rstrip("/").rsplit(":", 1)[1])
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", viewer_port), timeout=3):
        pass
    columns = read_columns(path)  # Rerun's own reader: the file was closed properly
    assert len(columns["/ap/image"]["frame"]) >= 1 and len(columns["/lat/image"]["frame"]) >= 1
    assert "/config" in columns
    # Every worker is gone: nothing of this console's process group is left running (the resource tracker
    # may need a moment to see its parent gone).
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        raise AssertionError("a process of the console outlived it")


def _small_recording(path: Path) -> Path:
    """A real recording of three frames, written by the console's own recorder."""
    from console.messages import FrameMsg, InferenceResult, PlanePrediction
    from console.recorder import FrameRecord, RunRecorder

    recorder = RunRecorder(path, {"robot": "sim"})
    image = np.full((64, 64), 128, np.uint8)  # (H, W)
    curve = np.stack([np.linspace(5, 50, 20), np.linspace(60, 10, 20)], axis=1).astype(np.float32)  # (S, 2)
    for i in range(3):
        frame = FrameMsg(i, time.monotonic(), {"ap": image, "lat": image}, "bca", {"ap": np.array([30.0, 5.0])})
        prediction = PlanePrediction(curve, curve[::5].copy(), curve[0].copy(), 0.9, True, None, None, 5.0)
        result = InferenceResult(frame, {"ap": prediction, "lat": prediction}, None, 5.0, 0.0, time.monotonic(), 0)
        recorder.record_frame(FrameRecord(i, time.time(), result, (0.0, 0.0), "none", None, None, "Idle", None))
    recorder.close()
    return path


def test_review_opens_the_rerun_viewer_on_the_run(tmp_path, monkeypatch, capsys):
    """The command review runs is the venv's Rerun viewer on the file; that very binary verifies the file."""
    from console.cli import console as cli_console

    path = _small_recording(tmp_path / "run.rrd")
    launched = []
    monkeypatch.setenv("DISPLAY", ":0")  # the native viewer needs a display (without one: test_review_web)
    monkeypatch.setattr(cli_console.subprocess, "call", lambda command: launched.append(command) or 0)
    assert cli_main(["review", str(path)]) == 0
    (command,) = launched
    assert command == [str(Path(sys.executable).with_name("rerun")), str(path)]
    assert capsys.readouterr().out.strip() == " ".join(command)  # the command is printed before it runs
    verified = subprocess.run([command[0], "rrd", "verify", command[1]], capture_output=True, text=True, timeout=120)
    assert verified.returncode == 0 and "1 file verified without error" in verified.stdout + verified.stderr, verified


def test_a_recording_cut_off_mid_write_keeps_every_message_before_the_cut(tmp_path, capsys):
    from console.rrd_reader import _read_chunks, read_columns

    full = _small_recording(tmp_path / "full.rrd")
    data = full.read_bytes()
    whole = read_columns(full)
    cut = tmp_path / "cut.rrd"
    counts = []
    for end in range(4000, len(data), 1500):
        cut.write_bytes(data[:end])
        counts.append(len(_read_chunks(cut)))
        if "/ap/image" in read_columns(cut):
            assert read_columns(cut)["/ap/image"]["frame"] == whole["/ap/image"]["frame"] == [0, 1, 2]
    assert counts[0] >= 1 and counts == sorted(counts) and counts[-1] == len(_read_chunks(full))
    assert counts[0] < counts[-1]  # the early cuts lost what came after them, and only that
    assert f"{cut}: cut off mid-write" in capsys.readouterr().err


def test_review_refuses_what_is_not_a_recording_in_one_line(tmp_path):
    good = _small_recording(tmp_path / "good.rrd")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"this is not a recording" * 20)
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    truncated = tmp_path / "truncated.rrd"
    truncated.write_bytes(good.read_bytes()[:100])  # cut inside the first message: nothing complete to keep
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    cases = [
        (["review", str(tmp_path / "missing.rrd")], "recording not found"),
        (["review", str(text)], "not a Rerun recording (.rrd)"),
        (["review", str(garbage)], "not a Rerun recording (the file does not start with RRF2)"),
        (["review", str(empty)], "not a Rerun recording"),
        (["review", str(garbage), "--export-demos", str(tmp_path / "demos")], "not a Rerun recording"),
        (["review", str(truncated), "--export-demos", str(tmp_path / "demos")], "unreadable Rerun recording"),
    ]
    for argv, expected in cases:
        result = subprocess.run([sys.executable, "-m", "console.cli", *argv], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, (argv, result.stdout, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("splineformer review: error: ") and expected in lines[0], (
            argv, result.stderr)
    assert not (tmp_path / "demos").exists()
