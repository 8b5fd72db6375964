"""A console recording (runs/*.rrd) exported as a demonstration episode: `splineformer review --export-demos`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.formats.demos import DemoEpisode, DemoStep, write_episode
from console.rrd_reader import any_values, read_columns


def export_demonstrations(rrd_path: Path, out_dir: Path, *, episode: int | None = None, target: str | None = None,
                          include_sources: tuple[str, ...] = ("operator", "policy")) -> Path:
    """Write one recorded run as a demonstration episode (common.formats.demos format) plus its frames as PNG.

    Simulator runs: one step per physics step that an operator or policy command moved (the applied action
    recorded by the control loop, the first frame showing the state before it, the position then).
    Live sources (no step counter): one step per frame that had a command. Images go to
    OUT/images/<episode>/<plane>_<step>.png; `meta.target_px` holds the target site per plane, as
    `splineformer train-policy` needs.
    """
    import cv2

    columns = read_columns(rrd_path)
    planes = sorted({e.strip("/").split("/")[0] for e in columns if e.strip("/").endswith("/image")},
                    key=lambda p: (p != "ap", p))
    if not planes:
        raise ValueError(f"{rrd_path}: no frames recorded (no */image entity)")
    inserted = _scalar_by_frame(columns, "/sim/inserted_mm") or _scalar_by_frame(columns, "/robot/advance_mm")
    rotation = _scalar_by_frame(columns, "/sim/rotation_deg") or _scalar_by_frame(columns, "/robot/rotate_deg")
    force = _scalar_by_frame(columns, "/sim/tip_force_n")
    distance = _scalar_by_frame(columns, "/sim/distance_to_target_mm")
    meta_frames = [int(f) for f in columns.get("/meta/frame", {}).get("frame", [])]
    meta_target = dict(zip(meta_frames, any_values(columns, "/meta/frame", "target"), strict=False))
    meta_step = dict(zip(meta_frames, any_values(columns, "/meta/frame", "step_index"), strict=False))
    images: dict[str, dict[int, bytes]] = {}
    for plane in planes:
        col = columns[f"/{plane}/image"]
        images[plane] = {int(f): bytes(b[0] if isinstance(b, list) and b and isinstance(b[0], list) else b)
                         for f, b in zip(col["frame"], col["EncodedImage:blob"], strict=False)}
    with_images = set.intersection(*(set(images[p]) for p in planes))
    chosen = _steps_to_export(columns, meta_step, with_images, inserted, rotation, include_sources)
    if not chosen:
        raise ValueError(f"{rrd_path}: no recorded step has an operator or policy command to export")
    out_dir = Path(out_dir)
    if episode is None:
        existing = sorted((out_dir / "demonstrations").glob("episode_*.json"))
        episode = int(existing[-1].stem.split("_")[1]) + 1 if existing else 0
    times = _times_by_frame(columns, f"/{planes[0]}/image")
    steps = []
    t0 = None
    for step, (f, action, source) in enumerate(chosen):
        frame_ids = {}
        for plane in planes:
            name = f"images/{episode:05d}/{plane}_{step:04d}.png"
            image = cv2.imdecode(np.frombuffer(images[plane][f], np.uint8), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise ValueError(f"{rrd_path}: frame {f} plane {plane}: cannot decode the recorded JPEG")
            (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(out_dir / name), image)
            frame_ids[plane] = name
        t = times.get(f, float(step))
        t0 = t if t0 is None else t0
        steps.append(DemoStep(time_s=float(t - t0), frame_ids=frame_ids, action=action, inserted_mm=inserted[f],
                              rotation_deg=rotation[f], tip_force_n=force.get(f, 0.0), source=source))
    first, last = chosen[0][0], chosen[-1][0]
    target_px = {}
    for plane in planes:
        col = columns.get(f"/{plane}/target", {})
        points = dict(zip((int(x) for x in col.get("frame", [])), col.get("Points2D:positions", []), strict=False))
        point = points.get(first) or (next(iter(points.values())) if points else None)
        if point:
            xy = point[0] if isinstance(point[0], (list, tuple)) else point
            target_px[plane] = [float(xy[0]), float(xy[1])]
    name = target or (meta_target.get(last) or "bca")
    success = bool(distance) and distance.get(max(distance), float("inf")) <= 4.0
    meta = {"recording": str(rrd_path), "frames": len(chosen), "exported_by": "splineformer review --export-demos"}
    if len(target_px) == len(planes):
        meta["target_px"] = target_px
    demo = DemoEpisode(episode=episode, target=str(name), wire="angled", success=success, steps=steps, meta=meta)
    return write_episode(out_dir, demo)



def _steps_to_export(columns: dict, meta_step: dict[int, int], with_images: set[int], inserted: dict[int, float],
                     rotation: dict[int, float], include_sources: tuple[str, ...]
                     ) -> list[tuple[int, tuple[float, float], str]]:
    """(frame index, action, source) per demonstration step, in frame order (export_demonstrations)."""
    chosen: list[tuple[int, tuple[float, float], str]] = []
    applied_steps = any_values(columns, "/control/applied", "step_index")
    if applied_steps and any(int(k) >= 0 for k in applied_steps) and any(int(k) >= 0 for k in meta_step.values()):
        first_frame_of_step: dict[int, int] = {}
        for f in sorted(meta_step):
            k = int(meta_step[f])
            if k >= 0 and f in with_images and f in inserted and f in rotation:
                first_frame_of_step.setdefault(k, f)
        adv = any_values(columns, "/control/applied", "advance")
        rot = any_values(columns, "/control/applied", "rotate")
        src = any_values(columns, "/control/applied", "source")
        taken = set()
        for k_after, a0, a1, source in zip(applied_steps, adv, rot, src, strict=False):
            k = int(k_after) - 1  # the tick moved the wire from step k to step k + 1
            if k in taken or str(source) not in include_sources or k not in first_frame_of_step:
                continue
            taken.add(k)
            chosen.append((first_frame_of_step[k], (float(a0), float(a1)), str(source)))
        chosen.sort()
    else:
        advance = _scalar_by_frame(columns, "/action/advance")
        rotate = _scalar_by_frame(columns, "/action/rotate")
        source = _text_by_frame(columns, "/action/source")
        for f in sorted(with_images & set(advance)):
            if source.get(f, "none") in include_sources and f in inserted and f in rotation:
                chosen.append((f, (advance[f], rotate[f]), source[f]))
    return chosen


def _times_by_frame(columns: dict, entity: str) -> dict[int, float]:
    """Seconds of the "time" timeline are not read back (nanosecond timestamps); use sim time if present."""
    meta = columns.get("/meta/frame", {})
    values = meta.get("sim_time_s", [])
    return {int(f): float(v[0] if isinstance(v, list) else v) for f, v in zip(meta.get("frame", []), values,
                                                                              strict=False)}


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
