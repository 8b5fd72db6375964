"""Rerun recording of every console run (runs/<timestamp>.rrd) and its export as demonstrations.

Entities (per plane P, e.g. "ap", "lat"):
    config                       TextDocument, static: the console's configuration, once
    P/image                      the frame, JPEG-compressed
    P/spline                     LineStrips2D: the predicted dense curve (px)
    P/control_points             Points2D: the B-spline control points (px)
    P/tip                        Points2D: the predicted tip (px)
    P/target                     Points2D: the target site, when known
    P/attention/encoder          Image (coarse, uint8): encoder attention, on the frames the worker made maps for
    P/attention/cross            Tensor (n, h, w) uint8: decoder cross-attention per token, same frames
                                 (every 5th frame, every frame while a browser shows the overlay)
    P/eos_confidence             Scalars
    action/advance, action/rotate   Scalars: the command sent after this frame (normalised)
    action/source                TextLog: "operator", "policy" or "none"
    policy/advance, policy/rotate   Scalars: what the policy proposed (also in teleop)
    robot/advance_mm, robot/rotate_deg   Scalars; robot/state TextLog
    sim/distance_to_target_mm, sim/tip_force_n, sim/inserted_mm, sim/rotation_deg   Scalars (simulator)
    latency/model_ms, latency/policy_ms, latency/frame_to_display_ms   Scalars
    mode                         TextLog: every mode change with its reason
    warnings                     TextLog (level WARN)
Timelines: "frame" (the console's processed-frame counter, from 0) and "time" (wall clock).
A thread flushes the file every `flush_every_s`, so a crash loses at most about that much.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from console.messages import InferenceResult

APPLICATION_ID = "splineformer-console"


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
    """Writes one .rrd file from a background thread; `record_*` calls only enqueue."""

    def __init__(self, path: Path, config: dict, *, jpeg_quality: int = 80, attention_every: int = 5,
                 flush_every_s: float = 1.0) -> None:
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = int(jpeg_quality)
        self.attention_every = max(1, int(attention_every))
        self.flush_every_s = float(flush_every_s)
        self.frames_recorded = 0
        self.warnings_recorded = 0
        self.error: str | None = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.path.stem)
        self.rec.save(str(self.path))
        self.rec.log("config", rr.TextDocument(json.dumps(config, indent=2, default=str)), static=True)
        self._queue: queue.Queue = queue.Queue(maxsize=256)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # --- enqueue (any thread) ------------------------------------------------------------------------
    def record_frame(self, record: FrameRecord) -> None:
        self._put(("frame", record))

    def record_mode(self, frame_index: int, text: str) -> None:
        self._put(("mode", frame_index, time.time(), text))

    def record_warning(self, frame_index: int, text: str) -> None:
        self._put(("warning", frame_index, time.time(), text))

    def _put(self, item) -> None:
        if self._closed.is_set():
            return
        try:
            self._queue.put(item, timeout=0.5)  # only blocks if the disk stalls; frames are never dropped silently
        except queue.Full:
            self.error = "recorder queue full: the disk is too slow, items dropped"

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
            if item is not None:
                try:
                    self._write(item)
                except Exception as error:  # noqa: BLE001 - a bad item must not end the recording
                    self.error = f"recorder: {error}"
            if time.monotonic() - last_flush >= self.flush_every_s:
                with contextlib.suppress(Exception):
                    self.rec.flush(timeout_sec=2.0)
                last_flush = time.monotonic()
        with contextlib.suppress(Exception):
            self.rec.flush(timeout_sec=5.0)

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
        for plane, image in frame.images.items():
            log(f"{plane}/image", rr.Image(image).compress(jpeg_quality=self.jpeg_quality))
            prediction = result.predictions.get(plane)
            if prediction is not None:
                colour = (60, 220, 60) if prediction.valid else (160, 160, 160)
                log(f"{plane}/spline", rr.LineStrips2D([prediction.curve_px], colors=[colour]))
                log(f"{plane}/control_points", rr.Points2D(prediction.control_points_px, colors=[(255, 220, 0)],
                                                           radii=2.0))
                log(f"{plane}/tip", rr.Points2D([prediction.tip_px], colors=[(255, 40, 40)], radii=4.0))
                log(f"{plane}/eos_confidence", rr.Scalars(prediction.eos_confidence))
                if prediction.encoder_attention is not None or prediction.cross_attention is not None:
                    if prediction.encoder_attention is not None:
                        log(f"{plane}/attention/encoder", rr.Image(prediction.encoder_attention))
                    if prediction.cross_attention is not None:
                        log(f"{plane}/attention/cross", rr.Tensor(prediction.cross_attention,
                                                                  dim_names=("token", "y", "x")))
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
                                       sim_time_s=float(frame.sim_time_s or 0.0)))
        self.frames_recorded += 1

    def close(self) -> None:
        """Write what is queued, flush and close the file."""
        self._closed.set()
        self._thread.join(timeout=10.0)
        with contextlib.suppress(Exception):
            self.rec.flush(timeout_sec=5.0)
        with contextlib.suppress(Exception):
            self.rec.disconnect()


# ------------------------------------------------------------------------------------------ reading back


def read_columns(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> {"frame": [...], component column: [...]} for every temporal chunk of a .rrd file.

    Static entities (the config) are returned with an empty "frame" list.
    """
    import warnings

    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a run still being written has no footer yet
        reader = RrdReader(path)
        chunks = list(reader.stream())
    out: dict[str, dict[str, list]] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        entity = chunk.entity_path
        columns = out.setdefault(entity, {"frame": []})
        names = batch.schema.names
        if "frame" in names:
            columns["frame"].extend(batch.column(names.index("frame")).to_pylist())
        for name in names:
            if name in ("frame", "time", "log_time", "rerun.controls.RowId"):
                continue
            columns.setdefault(name, []).extend(batch.column(names.index(name)).to_pylist())
    for columns in out.values():  # chunks may arrive out of order: sort rows by frame
        frames = columns["frame"]
        if frames and any(b < a for a, b in zip(frames, frames[1:], strict=False)):
            order = np.argsort(np.asarray(frames), kind="stable")
            for key, values in columns.items():
                if len(values) == len(order):
                    columns[key] = [values[i] for i in order]
    return out


def _scalar_by_frame(columns: dict, entity: str) -> dict[int, float]:
    col = columns.get(entity)
    if not col:
        return {}
    values = col.get("Scalars:scalars", [])
    return {int(f): float(v[0] if isinstance(v, list) else v) for f, v in zip(col["frame"], values, strict=False)}


def _text_by_frame(columns: dict, entity: str) -> dict[int, str]:
    col = columns.get(entity)
    if not col:
        return {}
    values = col.get("TextLog:text", [])
    return {int(f): str(v[0] if isinstance(v, list) else v) for f, v in zip(col["frame"], values, strict=False)}


def export_demonstrations(rrd_path: Path, out_dir: Path, *, episode: int | None = None, target: str | None = None,
                          include_sources: tuple[str, ...] = ("operator", "policy")) -> Path:
    """Write one recorded run as a demonstration episode (model.demos format) plus its frames as PNG.

    Steps are the recorded frames whose command came from `include_sources`; the images go to
    OUT/images/<episode>/<plane>_<step>.png (the names the CVAT files of the simulator use), and the
    predicted splines are written as OUT/annotations.xml so `train-policy` and `dataset stats` read it.
    """
    import cv2

    from model.demos import DemoEpisode, DemoStep, write_episode

    columns = read_columns(rrd_path)
    planes = sorted({e.strip("/").split("/")[0] for e in columns if e.strip("/").endswith("/image")},
                    key=lambda p: (p != "ap", p))
    if not planes:
        raise ValueError(f"{rrd_path}: no frames recorded (no */image entity)")
    advance = _scalar_by_frame(columns, "/action/advance")
    rotate = _scalar_by_frame(columns, "/action/rotate")
    source = _text_by_frame(columns, "/action/source")
    inserted = _scalar_by_frame(columns, "/sim/inserted_mm") or _scalar_by_frame(columns, "/robot/advance_mm")
    rotation = _scalar_by_frame(columns, "/sim/rotation_deg") or _scalar_by_frame(columns, "/robot/rotate_deg")
    force = _scalar_by_frame(columns, "/sim/tip_force_n")
    distance = _scalar_by_frame(columns, "/sim/distance_to_target_mm")
    meta_col = columns.get("/meta/frame", {})
    meta_target = {int(f): t[0] if isinstance(t, list) else t
                   for f, t in zip(meta_col.get("frame", []), meta_col.get("target", []), strict=False)}
    images: dict[str, dict[int, bytes]] = {}
    for plane in planes:
        col = columns[f"/{plane}/image"]
        images[plane] = {int(f): bytes(b[0] if isinstance(b, list) and b and isinstance(b[0], list) else b)
                         for f, b in zip(col["frame"], col["EncodedImage:blob"], strict=False)}
    frames = sorted(set.intersection(*(set(images[p]) for p in planes)) & set(advance))
    frames = [f for f in frames if source.get(f, "none") in include_sources and f in inserted and f in rotation]
    if not frames:
        raise ValueError(f"{rrd_path}: no recorded frame has an operator or policy command to export")
    out_dir = Path(out_dir)
    if episode is None:
        existing = sorted((out_dir / "demonstrations").glob("episode_*.json"))
        episode = int(existing[-1].stem.split("_")[1]) + 1 if existing else 0
    steps = []
    t0 = None
    times = _times_by_frame(columns, f"/{planes[0]}/image")
    for step, f in enumerate(frames):
        frame_ids = {}
        for plane in planes:
            name = f"images/{episode:05d}/{plane}_{step:04d}.png"
            blob = np.frombuffer(images[plane][f], np.uint8)
            image = cv2.imdecode(blob, cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise ValueError(f"{rrd_path}: frame {f} plane {plane}: cannot decode the recorded JPEG")
            (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(out_dir / name), image)
            frame_ids[plane] = name
        t = times.get(f, float(step))
        t0 = t if t0 is None else t0
        steps.append(DemoStep(time_s=float(t - t0), frame_ids=frame_ids, action=(advance[f], rotate[f]),
                              inserted_mm=inserted[f], rotation_deg=rotation[f], tip_force_n=force.get(f, 0.0),
                              source=source.get(f, "operator")))
    last = frames[-1]
    chosen = target or (meta_target.get(last) or "bca")
    success = bool(distance) and distance.get(last, float("inf")) <= 4.0
    demo = DemoEpisode(episode=episode, target=str(chosen), wire="angled", success=success, steps=steps,
                       meta={"recording": str(rrd_path), "frames": len(frames)})
    return write_episode(out_dir, demo)


def _times_by_frame(columns: dict, entity: str) -> dict[int, float]:
    """Seconds of the "time" timeline are not read back (nanosecond timestamps); use sim time if present."""
    meta = columns.get("/meta/frame", {})
    values = meta.get("sim_time_s", [])
    return {int(f): float(v[0] if isinstance(v, list) else v) for f, v in zip(meta.get("frame", []), values,
                                                                              strict=False)}
