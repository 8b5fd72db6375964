"""Rerun recording of every console run (runs/<timestamp>.rrd); read back by console/rrd_reader.py,
exported as demonstrations by console/demo_export.py.

Entities (per plane P, e.g. "ap", "lat"):
    config                       TextDocument, static: the console's configuration, once
    P/image                      the frame, JPEG-compressed (quality 80)
    P/spline                     LineStrips2D: the predicted dense curve (px; every 2nd point and the last)
    P/control_points             Points2D: the B-spline control points (px)
    P/tip                        Points2D: the predicted tip (px)
    P/target                     Points2D: the target site, when known
    P/attention/encoder          Image (64 x 64 uint8): encoder attention, at most once per `attention_every_s`
    P/attention/cross            Tensor (n, 32, 32) uint8: decoder cross-attention per predicted token, same frames
                                 (tokens 1.. come from the 16 x 16 patch grid, so 32 px keeps all of them;
                                 token 0, the tip CNN's heatmap, is finer but keeps its peak)
    P/eos_confidence             Scalars
    action/advance, action/rotate   Scalars: the command sent after this frame (normalised)
    action/source                TextLog: "operator", "policy" or "none"
    control/applied              AnyValues per control tick that moved the robot: advance, rotate (normalised),
                                 source, step_index (simulator physics steps after the tick), advance_mm, rotate_deg
                                 (also on a "tick" timeline)
    policy/advance, policy/rotate   Scalars: what the policy proposed (also in teleop)
    robot/advance_mm, robot/rotate_deg   Scalars; robot/state TextLog
    sim/distance_to_target_mm, sim/tip_force_n, sim/inserted_mm, sim/rotation_deg   Scalars (simulator)
    latency/model_ms, latency/policy_ms, latency/frame_to_display_ms   Scalars
    mode                         TextLog: every mode change with its reason
    warnings                     TextLog (level WARN)
Timelines: "frame" (the console's processed-frame counter, from 0) and "time" (wall clock).
The file also holds the viewer's layout (console/blueprint.py), sent with the first frame, for its planes.
A thread flushes the file every `flush_every_s`, so a crash loses at most about that much; Rerun's batcher
collects each entity's rows for that long too (one chunk per entity per second: little per-chunk overhead).
Segments: a new file every `segment_s` (runs/<timestamp>.part001.rrd ..., console/run_segments.py), the same
recording id, each with the config and the layout, so damage to one file costs at most that segment.
Faults never reach the caller: `record_*` only enqueue into a bounded queue (full: the item is dropped, counted
and reported), and a write that fails is reported through `on_warning`; a full disk stops the recording. Rerun
writes each segment through a pipe that console/segment_file.py drains onto the disk, so a write error arrives
here with its errno and Rerun's stream can always be closed (its own file sink hangs after a full disk).
Size, policy driving on the simulator: about 21 kB per frame (19 MB per minute at 15 frames/s), 80 % JPEGs.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import queue
import shutil
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from console.blueprint import DEFAULT_PLANES, review_blueprint
from console.messages import InferenceResult
from console.run_segments import segment_path
from console.segment_file import DiskReserve, SegmentFile, reserve_path

APPLICATION_ID = "splineformer-console"
DROP_WARN_EVERY_S = 10.0  # a recorder falling behind is reported at once, then at most this often
FLUSH_WAIT_S = 5.0  # a flush waiting longer than this: the disk is slow (reported; the queue drops meanwhile)
CLOSE_WAIT_S = 5.0
PROBE_BYTES = 64 << 10  # the probe that tells a full disk from another write failure
LOW_SPACE_BYTES = 1 << 20


@dataclass(frozen=True)
class FrameRecord:
    """Everything recorded for one processed frame."""

    index: int  # the console's processed-frame counter
    wall_time_s: float
    result: InferenceResult
    action: tuple[float, float]
    action_source: str
    robot_advance_mm: float | None
    robot_rotate_deg: float | None
    robot_state: str
    display_latency_ms: float | None


def run_path(runs_dir: Path, now: datetime | None = None) -> Path:
    """runs/<UTC timestamp>.rrd, never overwriting an existing file."""
    now = now or datetime.now(timezone.utc)
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    stem = now.strftime("%Y%m%d-%H%M%S")
    path = runs_dir / f"{stem}.rrd"
    n = 1
    while path.exists():
        path = runs_dir / f"{stem}-{n}.rrd"
        n += 1
    return path


class RunRecorder:
    """Writes one run as .rrd segment files from a background thread; `record_*` calls only enqueue, never block
    and never raise. Problems are counted and reported through `on_warning` (the console shows them)."""

    def __init__(self, path: Path, config: dict, *, jpeg_quality: int = 80, attention_every_s: float = 1.0,
                 attention_size_px: int = 32, flush_every_s: float = 1.0, segment_s: float | None = 60.0,
                 queue_size: int = 256, flush_wait_s: float = FLUSH_WAIT_S,
                 on_warning: Callable[[str], None] | None = None) -> None:
        import rerun as rr

        self.rr = rr
        self.path = Path(path)  # the run: its first segment
        self.config = config
        self.jpeg_quality = int(jpeg_quality)
        self.attention_every_s = float(attention_every_s)
        self.attention_size_px = int(attention_size_px)
        self._attention_logged_s = -1e18  # wall time of the last frame whose attention maps were recorded
        self.flush_every_s = float(flush_every_s)
        self.flush_wait_s = float(flush_wait_s)  # a flush waiting longer: the disk is slow
        self.segment_s = float(segment_s) if segment_s and segment_s > 0 else None  # None: one file
        self.on_warning = on_warning
        self.frames_recorded = 0
        self.warnings_recorded = 0
        self.items_dropped: Counter = Counter()  # kind ("frame", "tick", ...) -> items dropped (the queue was full)
        self.errors = 0  # items that failed to log, and writes that failed
        self.error: str | None = None  # the newest problem, in words
        self.stopped: str | None = None  # why recording stopped early (disk full ...); None while it records
        self.finished = False  # nothing more will be written: close() flushed the last segment, or it stopped
        self.segments: list[Path] = []
        self.rec = None  # the current segment's rerun.RecordingStream
        self._file: SegmentFile | None = None  # the current segment on disk (Rerun writes it through a pipe)
        self._segment_started_s = 0.0
        self._sink_failures = 0
        self._planes: tuple[str, ...] | None = None  # the planes the blueprint laid out (sent with the first frame)
        self._drop_warned_s = -1e18
        self._reserve: DiskReserve | None = None  # disk space held back for a full disk (console.segment_file)
        self._queue: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._closed = threading.Event()
        try:
            self._open_segment()
        except Exception as error:  # noqa: BLE001 - an unwritable runs folder must not stop the console
            self._sink_failed(error)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def frames_dropped(self) -> int:
        return self.items_dropped["frame"]

    @property
    def segment_path(self) -> Path:
        """The segment being written (the run's first segment before any)."""
        return self.segments[-1] if self.segments else self.path

    # --- enqueue (any thread) ------------------------------------------------------------------------
    def record_frame(self, record: FrameRecord) -> None:
        self._put(("frame", record))

    def record_tick(self, frame_index: int, status) -> None:
        """A control tick that moved the robot (ControlStatus): what was applied, from which source."""
        self._put(("tick", frame_index, time.time(), status))

    def record_mode(self, frame_index: int, text: str) -> None:
        self._put(("mode", frame_index, time.time(), text))

    def record_warning(self, frame_index: int, text: str) -> None:
        self._put(("warning", frame_index, time.time(), text))

    def record_marks(self, frame_index: int, roadmap, why: str) -> None:
        """The operator's marks after a change (common.roadmap.Roadmap): drawn per plane, and as JSON."""
        self._put(("marks", frame_index, time.time(), roadmap, why))

    def _put(self, item) -> None:
        if self._closed.is_set() or self.stopped:
            return
        try:
            self._queue.put_nowait(item)  # never waits: the GUI and the frame path must not stall on the disk
        except queue.Full:
            self.items_dropped[item[0]] += 1
            now = time.monotonic()
            if now - self._drop_warned_s >= DROP_WARN_EVERY_S:
                self._drop_warned_s = now
                dropped = sum(self.items_dropped.values())
                self._report(f"recorder falling behind (slow disk?): {self.frames_dropped} frames "
                             f"({dropped} items) not recorded so far ({self.segment_path})")

    def _report(self, text: str) -> None:
        self.error = text
        if self.on_warning is not None:
            with contextlib.suppress(Exception):
                self.on_warning(text)

    # --- the writer thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                item = None
            if item is None and self._closed.is_set():
                break
            if self.stopped:
                continue  # nothing more is written; the queue is drained so close() does not wait
            if item is not None:
                due = self.segment_s is not None and time.monotonic() - self._segment_started_s >= self.segment_s
                if self.rec is None or due:
                    self._next_segment()
                if self.stopped:
                    continue
                try:
                    self._write(item)
                except Exception as error:  # noqa: BLE001 - a bad item must not end the recording
                    self.errors += 1
                    self._report(f"recorder: {item[0]} not recorded: {error}")
            if time.monotonic() - last_flush >= self.flush_every_s:
                self._flush(self.flush_wait_s)
                last_flush = time.monotonic()
        self._finish_segment()

    def _open_segment(self) -> None:
        """Start the next segment file: a stream of the same recording with the config (and the layout)."""
        rr = self.rr
        path = segment_path(self.path, len(self.segments))
        self.segments.append(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._segment_started_s = time.monotonic()
        if self._reserve is None:
            self._reserve = DiskReserve(reserve_path(self.path))
        self._file = SegmentFile(path, self._reserve)
        batcher = rr.ChunkBatcherConfig(flush_tick=self.flush_every_s, flush_num_bytes=4 << 20)
        try:
            self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.path.stem, batcher_config=batcher)
            self.rec.save(str(self._file.pipe_path))
        except Exception:
            self._drop_stream()
            raise
        self.rec.log("config", rr.TextDocument(json.dumps(self.config, indent=2, default=str)), static=True)
        if self._planes is not None:
            self.rec.send_blueprint(review_blueprint(self._planes))

    def _finish_segment(self) -> None:
        """Flush and close the current segment file (its footer is written)."""
        if self.rec is None:
            return
        self._flush(CLOSE_WAIT_S)  # a dead sink: _sink_failed drops the stream
        if self.rec is None:
            return
        file = self._file
        self._drop_stream()
        if file is not None and file.error is not None:
            self._sink_failed(file.error)

    def _drop_stream(self) -> None:
        """End the current stream (Rerun writes its end into the pipe, which is always drained) and its file."""
        rec, file, self.rec, self._file = self.rec, self._file, None, None
        if rec is not None:
            with contextlib.suppress(Exception):
                rec.disconnect()
        if file is not None and not file.finish(CLOSE_WAIT_S):
            self._report(f"recorder: {file.path} is still being written after {CLOSE_WAIT_S:g} s (a stalled disk?)")

    def _next_segment(self) -> None:
        self._finish_segment()
        if self.stopped:
            return
        try:
            self._open_segment()
        except Exception as error:  # noqa: BLE001
            self._sink_failed(error)

    def _flush(self, timeout_s: float) -> None:
        if self.rec is None:
            return
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as error:  # noqa: BLE001
            if self._file is not None and self._file.error is not None:
                pass  # reported below, with its errno
            elif "timed out" in str(error).lower():  # a slow disk: the queue fills and drops meanwhile
                self._report(f"recorder: the disk is slow: {self.segment_path} is behind by more than {timeout_s:g} s")
            else:  # Rerun's writer has stopped
                self._sink_failed(error)
        if self._file is not None and self._file.error is not None:
            self._sink_failed(self._file.error)

    def _sink_failed(self, error: Exception) -> None:
        """Rerun's file writer stopped (or a file could not be opened): a full disk stops the recording; any
        other failure gets one new segment (opened with the next item), and stops the recording if that fails."""
        self.errors += 1
        self._sink_failures += 1
        path = self.segment_path
        disk_full, why = write_failure(path.parent, error)
        if disk_full:
            return self._stop(f"recording stopped: disk full ({path})")
        if self._sink_failures > 1:
            return self._stop(f"recording stopped: cannot write {path} ({why})")
        self._report(f"recorder: writing {path} failed ({why}); going on in a new segment")
        self._drop_stream()

    def _stop(self, text: str) -> None:
        if self.stopped:
            return
        self.stopped = text
        self._drop_stream()
        self.finished = True  # nothing more will be written: a browser following the file gets its end
        self._report(text)

    def _times(self, index: int, wall_s: float) -> None:
        self.rec.set_time("frame", sequence=int(index))
        self.rec.set_time("time", timestamp=float(wall_s))

    def _write(self, item) -> None:
        rr = self.rr
        kind = item[0]
        if kind == "mode":
            _, index, wall, text = item
            self._times(index, wall)
            self.rec.log("mode", rr.TextLog(text, level="INFO"))
            return
        if kind == "tick":
            _, index, wall, status = item
            self._times(index, wall)
            self.rec.set_time("tick", sequence=int(status.tick))
            self.rec.log("control/applied", rr.AnyValues(
                advance=float(status.applied_action[0]), rotate=float(status.applied_action[1]),
                source=str(status.applied_source), step_index=int(-1 if status.step_index is None else status.step_index),
                advance_mm=float("nan") if status.advance_mm is None else float(status.advance_mm),
                rotate_deg=float("nan") if status.rotate_deg is None else float(status.rotate_deg)))
            self.rec.reset_time()
            return
        if kind == "marks":
            _, index, wall, roadmap, why = item
            self._times(index, wall)
            self._write_marks(roadmap, why)
            return
        if kind == "warning":
            _, index, wall, text = item
            self._times(index, wall)
            self.rec.log("warnings", rr.TextLog(text, level="WARN"))
            self.warnings_recorded += 1
            return
        record: FrameRecord = item[1]
        result = record.result
        self._times(record.index, record.wall_time_s)
        log = self.rec.log
        frame = result.frame
        planes = tuple(frame.images) or DEFAULT_PLANES
        if planes != self._planes:  # the first frame (or a source with other planes): lay out the planes it has
            self._planes = planes
            self.rec.send_blueprint(review_blueprint(planes))  # the viewer's layout, kept in the .rrd
        has_maps = any(p.encoder_attention is not None or p.cross_attention is not None
                       for p in result.predictions.values())
        # 0.8: the worker makes maps about once per attention_every_s for the recording; never skip one of those.
        attention_due = has_maps and record.wall_time_s - self._attention_logged_s >= 0.8 * self.attention_every_s
        if attention_due:
            self._attention_logged_s = record.wall_time_s
        for plane, image in frame.images.items():
            log(f"{plane}/image", rr.EncodedImage(contents=jpeg_bytes(image, self.jpeg_quality), media_type="image/jpeg"))
            prediction = result.predictions.get(plane)
            if prediction is not None:
                colour = (60, 220, 60) if prediction.valid else (160, 160, 160)
                log(f"{plane}/spline", rr.LineStrips2D([thin_curve(prediction.curve_px)], colors=[colour]))
                log(f"{plane}/control_points", rr.Points2D(prediction.control_points_px, colors=[(255, 220, 0)],
                                                           radii=2.0))
                log(f"{plane}/tip", rr.Points2D([prediction.tip_px], colors=[(255, 40, 40)], radii=4.0))
                log(f"{plane}/eos_confidence", rr.Scalars(prediction.eos_confidence))
                if attention_due and prediction.encoder_attention is not None:
                    log(f"{plane}/attention/encoder", rr.Image(prediction.encoder_attention))
                if attention_due and prediction.cross_attention is not None:
                    log(f"{plane}/attention/cross", rr.Tensor(
                        shrink_maps(prediction.cross_attention, self.attention_size_px), dim_names=("token", "y", "x")))
            target = frame.target_px.get(plane)
            if target is not None:
                log(f"{plane}/target", rr.Points2D([target], colors=[(0, 230, 255)], radii=6.0))
        log("action/advance", rr.Scalars(record.action[0]))
        log("action/rotate", rr.Scalars(record.action[1]))
        log("action/source", rr.TextLog(record.action_source))
        if result.policy_action is not None:
            log("policy/advance", rr.Scalars(result.policy_action[0]))
            log("policy/rotate", rr.Scalars(result.policy_action[1]))
        if record.robot_advance_mm is not None:
            log("robot/advance_mm", rr.Scalars(record.robot_advance_mm))
        if record.robot_rotate_deg is not None:
            log("robot/rotate_deg", rr.Scalars(record.robot_rotate_deg))
        log("robot/state", rr.TextLog(record.robot_state))
        for name in ("distance_to_target_mm", "tip_force_n", "inserted_mm", "rotation_deg"):
            value = getattr(frame, name)
            if value is not None:
                log(f"sim/{name}", rr.Scalars(float(value)))
        log("latency/model_ms", rr.Scalars(result.model_latency_ms))
        log("latency/policy_ms", rr.Scalars(result.policy_latency_ms))
        if record.display_latency_ms is not None:
            log("latency/frame_to_display_ms", rr.Scalars(record.display_latency_ms))
        log("meta/frame", rr.AnyValues(frame_id=int(frame.frame_id), target=str(frame.target or ""),
                                       sim_time_s=float(frame.sim_time_s or 0.0),
                                       step_index=int(-1 if frame.step_index is None else frame.step_index)))
        self.frames_recorded += 1

    def _write_marks(self, roadmap, why: str) -> None:
        rr = self.rr
        for plane in sorted({*self._planes, *roadmap.views}):
            self.rec.log(f"{plane}/marks", rr.Clear(recursive=True))
            marks = roadmap.views.get(plane)
            if marks is None:
                continue
            if marks.target_px is not None:
                self.rec.log(f"{plane}/marks/target", rr.Points2D([marks.target_px], colors=[(0, 230, 255)], radii=6.0))
            if len(marks.route_px) >= 2:
                self.rec.log(f"{plane}/marks/route", rr.LineStrips2D([marks.route_px], colors=[(0, 160, 200)]))
            if marks.route_px and roadmap.origin != "simulator":
                self.rec.log(f"{plane}/marks/waypoints", rr.Points2D(marks.route_px, colors=[(0, 200, 255)], radii=3.0))
        self.rec.log("marks", rr.TextLog(f"{why} | {json.dumps(roadmap.to_json())}", level="INFO"))

    def close(self) -> None:
        """Write what is queued, flush and close the last segment (errors are reported, never raised)."""
        self._closed.set()
        self._thread.join(timeout=CLOSE_WAIT_S * 2)
        if self._thread.is_alive():
            self._report(f"recorder: {self.segment_path} was still being written at close; its end may be missing")
        if self._reserve is not None:
            self._reserve.release()
        self.finished = True


def write_failure(directory: Path, error: Exception) -> tuple[bool, str]:
    """(disk full?, why in words) for a failed write: from the errno of an OSError (console/segment_file.py);
    for an error without one (Rerun's writer stopped: it logs its reason only) a small probe file in the same
    folder finds out, and "disk full" also when almost no space is left."""
    errno_code = getattr(error, "errno", None)
    if errno_code in (errno.ENOSPC, errno.EDQUOT):
        return True, "no space left on device"
    if isinstance(error, OSError) and errno_code is not None:
        return False, error.strerror or str(error)
    try:
        handle, probe = tempfile.mkstemp(dir=directory, prefix=".write-probe-")
    except OSError as probe_error:
        return probe_error.errno in (errno.ENOSPC, errno.EDQUOT), probe_error.strerror or str(probe_error)
    try:
        os.write(handle, b"\0" * PROBE_BYTES)
        os.fsync(handle)
    except OSError as probe_error:
        return probe_error.errno in (errno.ENOSPC, errno.EDQUOT), probe_error.strerror or str(probe_error)
    finally:
        os.close(handle)
        with contextlib.suppress(OSError):
            os.unlink(probe)
    with contextlib.suppress(OSError):
        if shutil.disk_usage(directory).free < LOW_SPACE_BYTES:
            return True, "no space left on device"
    return False, str(error).splitlines()[0] if str(error) else type(error).__name__


def jpeg_bytes(image: np.ndarray, quality: int) -> bytes:
    """(H, W) uint8 -> grey JPEG (OpenCV: several times faster than encoding through Rerun)."""
    import cv2

    ok, data = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for a frame of shape {image.shape}")
    return data.tobytes()


def thin_curve(curve_px: np.ndarray) -> np.ndarray:
    """(S, 2) dense curve -> every 2nd point plus the last (the dense B-spline is smooth at half the points)."""
    if len(curve_px) <= 3:
        return curve_px
    thinned = curve_px[::2]
    return thinned if (len(curve_px) - 1) % 2 == 0 else np.concatenate([thinned, curve_px[-1:]])


def shrink_maps(maps: np.ndarray, size_px: int) -> np.ndarray:
    """(n, h, w) uint8 -> (n, size, size) uint8 (area average) when the maps are larger than `size_px`."""
    import cv2

    if maps.shape[1] <= size_px and maps.shape[2] <= size_px:
        return maps
    return np.stack([cv2.resize(m, (size_px, size_px), interpolation=cv2.INTER_AREA) for m in maps])
