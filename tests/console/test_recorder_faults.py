"""Recordings that survive: recorder faults become warnings (a real full disk: a 512 KiB tmpfs; a real slow disk:
a FIFO drained slowly), and a run written in segments loses at most the damaged part of one segment (read back
with Rerun's own reader)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from console.messages import FrameMsg, InferenceResult, PlanePrediction
from console.recorder import FrameRecord, RunRecorder
from console.rrd_reader import _stream_chunks, read_columns
from console.rrd_salvage import message_spans
from console.run_segments import list_runs, run_segments, run_size_bytes

ROOT = Path(__file__).resolve().parents[2]


def _frame(i: int) -> FrameRecord:
    """A frame of two 96 x 96 planes of noise (JPEGs of about 9 kB each: a small disk fills in a few dozen)."""
    rng = np.random.default_rng(i)
    image = rng.integers(0, 255, (96, 96), dtype=np.uint8)  # (H, W)
    curve = np.stack([np.linspace(5, 90, 21), np.linspace(90, 10, 21)], axis=1).astype(np.float32)  # (S, 2)
    prediction = PlanePrediction(curve, curve[::5].copy(), curve[0].copy(), 0.8, True, None, None, 5.0)
    frame = FrameMsg(i, time.monotonic(), {"ap": image, "lat": image[::-1].copy()}, "bca",
                     {"ap": np.array([40.0, 8.0]), "lat": np.array([50.0, 9.0])}, inserted_mm=float(i), step_index=i)
    result = InferenceResult(frame, {"ap": prediction, "lat": prediction}, (0.5, 0.0), 5.0, 0.1, time.monotonic(), 0)
    return FrameRecord(i, time.time(), result, (0.5, 0.0), "policy", float(i), 0.0, "Jog", 20.0)


def _image_frames(path: Path) -> list[int]:
    """The /ap/image frames of one .rrd file, as Rerun's own reader (RrdReader) gives them."""
    return sorted(int(f) for chunk in _stream_chunks(path, None) if chunk.entity_path == "/ap/image"
                  for f in chunk.to_record_batch().column("frame").to_pylist())


# ---------------------------------------------------------------------------------------------- disk full
DISK_FULL_SCRIPT = textwrap.dedent("""
    import faulthandler, json, subprocess, sys, time
    from pathlib import Path
    faulthandler.dump_traceback_later(60, exit=True)  # a hang shows where, before the test's timeout
    sys.path[:0] = [sys.argv[3], sys.argv[4]]
    mount = Path(sys.argv[1])
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mount)], check=True)
    from test_recorder_faults import _frame
    from console.recorder import RunRecorder
    from console.rrd_reader import read_columns
    warnings = []
    path = mount / "runs" / "20260101-120000.rrd"
    recorder = RunRecorder(path, {"robot": "sim"}, flush_every_s=0.1, on_warning=warnings.append)
    sent_before_stop, slowest_s = 0, 0.0
    for i in range(int(sys.argv[2])):
        started = time.monotonic()
        recorder.record_frame(_frame(i))  # must neither raise nor block, full disk or not
        slowest_s = max(slowest_s, time.monotonic() - started)
        if recorder.stopped is None:
            sent_before_stop = i + 1
        time.sleep(0.01)
    recorder.record_warning(0, "after the stop")
    recorder.close()
    problems = []
    frames = read_columns(path, problems)["/ap/image"]["frame"]
    print(json.dumps({"warnings": warnings, "stopped": recorder.stopped, "path": str(path), "frames": frames,
                      "sent_before_stop": sent_before_stop, "finished": recorder.finished, "slowest_s": slowest_s,
                      "problems": problems}))
""")


def _in_own_mount_namespace(script: str | None, *args: str) -> subprocess.CompletedProcess:
    """Run `script` as root of a new user and mount namespace (so it may mount a small tmpfs), or skip."""
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("unshare is not available: no small tmpfs to fill")
    probe = subprocess.run([unshare, "-Urm", "true"], capture_output=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"no user namespaces here ({probe.stderr.decode().strip()}): no small tmpfs to fill")
    command = [sys.executable, *(["-c", script] if script is not None else [])]  # None: args[0] is a script file
    return subprocess.run([unshare, "-Urm", *command, *args], capture_output=True, text=True, timeout=180, cwd=ROOT)


def test_a_full_disk_stops_the_recording_with_a_warning_and_keeps_what_was_written(tmp_path):
    """A real full disk (a 512 KiB tmpfs): the recorder says so once, in the console's words, stops writing, and
    every call afterwards still returns at once; the file reads back up to the fault."""
    mount = tmp_path / "small_disk"
    mount.mkdir()
    result = _in_own_mount_namespace(DISK_FULL_SCRIPT, str(mount), "150", str(ROOT), str(Path(__file__).parent))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    expected = f"recording stopped: disk full ({report['path']})"
    assert report["stopped"] == expected
    assert report["warnings"].count(expected) == 1, report["warnings"]
    assert report["finished"] and report["slowest_s"] < 0.5
    assert 0 < report["sent_before_stop"] < 150  # the disk did fill up during the run
    frames = report["frames"]  # what reached the disk reads back: the first frames, in order, none missing
    assert frames and frames == list(range(len(frames))) and len(frames) <= report["sent_before_stop"], frames
    assert "No space left" not in result.stdout


CONSOLE_DISK_FULL_SCRIPT = textwrap.dedent("""
    import json, subprocess, sys, time
    from pathlib import Path
    sys.path[:0] = [sys.argv[2], sys.argv[3]]
    from console_standins import TOY_FACTORIES
    from console.app import ConsoleApp, ConsoleConfig

    def main():
        runs = Path(sys.argv[1])
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(runs)], check=True)
        app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=runs, control_factories=TOY_FACTORIES))
        app.start()
        try:
            app.modes.request_teleop()  # the operator drives while the disk fills
            app.wait_ready(60)
            deadline = time.monotonic() + 60
            while app.recorder.stopped is None and time.monotonic() < deadline:
                time.sleep(0.1)
            frames_at_stop = app.frames_processed
            time.sleep(2.0)
            print(json.dumps({"stopped": app.recorder.stopped, "run": str(app.run_path),
                              "warnings": [text for _stamp, text in app.warnings], "mode": app.modes.mode.value,
                              "reason": app.modes.reason,
                              "frames_after_stop": app.frames_processed - frames_at_stop}), flush=True)
        finally:
            app.close()

    if __name__ == "__main__":  # the workers are spawned: they import this file again
        main()
""")


def test_the_console_shows_a_full_disk_and_keeps_running(tmp_path):
    """The console recording onto a full disk (a 1 MiB tmpfs as runs/): the operator's warnings say so, frames
    keep flowing, motion stops (IDLE, not the STOP latch: the operator may go on unrecorded)."""
    runs = tmp_path / "runs"
    runs.mkdir()
    script = tmp_path / "console_disk_full.py"
    script.write_text(CONSOLE_DISK_FULL_SCRIPT)
    result = _in_own_mount_namespace(None, str(script), str(runs), str(ROOT), str(Path(__file__).parent))
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads([line for line in result.stdout.splitlines() if line.startswith("{")][-1])
    expected = f"recording stopped: disk full ({report['run']})"
    assert report["stopped"] == expected and expected in report["warnings"], report
    assert report["frames_after_stop"] > 5 and report["mode"] == "IDLE", report
    assert report["reason"] == f"{expected}: motion stopped", report


# ---------------------------------------------------------------------------------------------- slow disk
def test_a_slow_disk_drops_and_reports_frames_instead_of_blocking(tmp_path):
    """The recording goes to a FIFO that a reader drains at 40 kB/s: recording a frame never waits for it; what
    the writer cannot keep up with is dropped, counted and reported; what was kept reads back whole."""
    fifo = tmp_path / "runs" / "20260101-120000.rrd"
    fifo.parent.mkdir()
    os.mkfifo(fifo)
    received = bytearray()
    fast = threading.Event()

    def drain() -> None:
        with fifo.open("rb") as pipe:
            while chunk := pipe.read(4096):
                received.extend(chunk)
                if not fast.is_set():
                    time.sleep(0.1)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    warnings: list[str] = []
    recorder = RunRecorder(fifo, {"robot": "sim"}, flush_every_s=0.1, flush_wait_s=0.5, queue_size=8, segment_s=None,
                           on_warning=warnings.append)
    slowest_s = 0.0
    sent = 0
    deadline = time.monotonic() + 20.0  # frames keep coming until both warnings were given (a loaded machine)
    while sent < 120 or (time.monotonic() < deadline and not (
            any(w.startswith("recorder falling behind") for w in warnings)
            and any("the disk is slow" in w for w in warnings))):
        started = time.monotonic()
        recorder.record_frame(_frame(sent))
        slowest_s = max(slowest_s, time.monotonic() - started)
        sent += 1
        time.sleep(0.005)
    assert slowest_s < 0.25, slowest_s  # the frame path never waited on the disk
    fast.set()
    recorder.close()
    reader.join(timeout=30)
    assert recorder.frames_dropped > 0 and recorder.frames_recorded + recorder.frames_dropped == sent
    assert any(w.startswith("recorder falling behind (slow disk?):") and "frames" in w for w in warnings), warnings
    assert any("the disk is slow" in w for w in warnings), warnings
    copy = tmp_path / "received.rrd"
    copy.write_bytes(bytes(received))
    frames = read_columns(copy)["/ap/image"]["frame"]
    assert len(frames) == recorder.frames_recorded and frames == sorted(set(frames)), frames


def test_an_item_that_fails_to_log_is_reported_and_the_recording_goes_on(tmp_path):
    warnings: list[str] = []
    path = tmp_path / "run.rrd"
    recorder = RunRecorder(path, {"robot": "sim"}, on_warning=warnings.append)
    recorder.record_frame(_frame(0))
    recorder.record_frame(FrameRecord(1, time.time(), None, (0.0, 0.0), "none", None, None, "Idle", None))  # no result
    recorder.record_frame(_frame(2))
    recorder.close()
    assert recorder.errors == 1 and recorder.stopped is None
    assert len(warnings) == 1 and warnings[0].startswith("recorder: frame not recorded: "), warnings
    assert read_columns(path)["/ap/image"]["frame"] == [0, 2]


# ------------------------------------------------------------------------------------------------ segments
def _segmented_run(tmp_path: Path, frames: int = 36, segment_s: float = 0.4) -> tuple[RunRecorder, dict]:
    """A run of several short segments; returns the recorder and {segment: its frames} (Rerun's reader)."""
    runs = tmp_path / "runs"
    recorder = RunRecorder(runs / "20260101-120000.rrd", {"robot": "sim"}, flush_every_s=0.1, segment_s=segment_s)
    for i in range(frames):
        recorder.record_frame(_frame(i))
        time.sleep(0.04)
    recorder.close()
    return recorder, {segment: _image_frames(segment) for segment in recorder.segments}


def test_a_run_is_written_in_segments_and_read_back_as_one(tmp_path):
    recorder, by_segment = _segmented_run(tmp_path)
    segments = recorder.segments
    assert len(segments) >= 3 and segments == run_segments(recorder.path)
    assert [p.name for p in segments[:3]] == ["20260101-120000.rrd", "20260101-120000.part001.rrd",
                                              "20260101-120000.part002.rrd"]
    assert all(by_segment[p] for p in segments)  # every segment is a whole recording of its own frames
    assert sorted(f for frames in by_segment.values() for f in frames) == list(range(36))
    assert read_columns(recorder.path)["/ap/image"]["frame"] == list(range(36))
    assert read_columns(segments[1])["/ap/image"]["frame"] == by_segment[segments[1]]  # a segment alone: itself
    columns = read_columns(recorder.path)
    assert len(columns["/config"]["TextDocument:text"]) == len(segments)  # each segment carries the config
    assert list_runs(tmp_path / "runs") == [recorder.path]  # the run is listed once
    assert run_size_bytes(recorder.path) == sum(p.stat().st_size for p in segments)


@pytest.mark.parametrize("where", ["message frame", "compressed payload"])
def test_64_corrupt_bytes_in_one_segment_lose_at_most_that_part(tmp_path, capsys, where):
    """64 random bytes over the middle of one segment: every frame of the other segments reads back with Rerun's
    own reader, the damaged segment keeps at least what Rerun can read before the damage (here: all but the
    damaged message), and the warning names the file and the bytes skipped."""
    recorder, by_segment = _segmented_run(tmp_path)
    damaged = recorder.segments[1]
    data = bytearray(damaged.read_bytes())
    spans = message_spans(bytes(data))[0]
    middle = spans[len(spans) // 3: 2 * len(spans) // 3]
    rng = np.random.default_rng(7)
    rerun_alone = None
    for start, end in middle:
        trial = bytearray(data)
        at = start if where == "message frame" else (start + end) // 2
        trial[at:at + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        damaged.write_bytes(bytes(trial))
        try:
            rerun_alone = _image_frames(damaged)  # Rerun's reader on the damaged file by itself
        except RuntimeError:
            rerun_alone = None  # it refuses the whole file
        if where == "message frame" or rerun_alone is None:
            break  # (a payload hit that Rerun does not notice, e.g. inside a JPEG, is tried elsewhere)
    else:
        pytest.fail("no compressed payload in the middle of the segment to damage")
    capsys.readouterr()
    problems: list[str] = []
    frames = read_columns(recorder.path, problems)["/ap/image"]["frame"]
    for segment, expected in by_segment.items():
        if segment != damaged:
            assert _image_frames(segment) == expected  # Rerun's own reader, the other files untouched
            assert set(expected) <= set(frames)
    kept = sorted(set(frames) & set(by_segment[damaged]))
    assert set(rerun_alone or []) <= set(kept)
    assert len(kept) >= len(by_segment[damaged]) - 2, (kept, by_segment[damaged])  # only the damaged part is lost
    (problem,) = problems
    assert problem.startswith(f"{damaged}: damaged: skipped unreadable bytes "), problem
    assert f"warning: {problem}" in capsys.readouterr().err
