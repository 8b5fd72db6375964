"""Statistics of a CVAT annotation file: frames, tasks, points per polyline, spline fit error, failures."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.formats.cvat import read_cvat
from model.shape.bspline import MAX_CONTROL_POINTS, SplineFitError, fit_polyline


@dataclass
class DatasetStats:
    path: str
    frames: int
    tasks: dict[str, int]
    points_per_polyline: dict[str, float]
    fit_error_px: dict[str, float]
    control_points: dict[str, float]
    failed: list[dict[str, str]] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "path": self.path,
            "frames": self.frames,
            "fitted": self.frames - len(self.failed),
            "tasks": self.tasks,
            "points_per_polyline": self.points_per_polyline,
            "fit_error_px": self.fit_error_px,
            "control_points": self.control_points,
            "failed": self.failed,
        }


def _summary(values: np.ndarray, keys: tuple[str, ...]) -> dict[str, float]:
    if values.size == 0:
        return {key: float("nan") for key in keys}
    functions = {
        "mean": np.mean,
        "median": np.median,
        "p95": lambda v: np.percentile(v, 95),
        "min": np.min,
        "max": np.max,
    }
    return {key: float(functions[key](values)) for key in keys}


def compute_stats(
    path: str | Path,
    *,
    label: str = "guidewire",
    tip: str = "first",
    max_control_points: int = MAX_CONTROL_POINTS,
    progress: bool = False,
) -> DatasetStats:
    annotations = read_cvat(path, label=label, tip=tip)
    errors, controls, failed = [], [], []
    iterator = annotations
    if progress:
        from tqdm import tqdm

        iterator = tqdm(annotations, desc="fitting", unit="frame", leave=False)
    for annotation in iterator:
        try:
            fit = fit_polyline(
                annotation.points_px,
                max_control_points=max_control_points,
                image_size_px=(annotation.width, annotation.height),
                frame=annotation.name,
            )
        except SplineFitError as error:
            failed.append({"frame": annotation.name, "reason": str(error)})
            continue
        errors.append(fit.fit_error_px)
        controls.append(fit.control_points)
    points = np.array([len(a.points_px) for a in annotations], dtype=float)
    return DatasetStats(
        path=str(path),
        frames=len(annotations),
        tasks=dict(sorted(Counter(a.task or "?" for a in annotations).items())),
        points_per_polyline=_summary(points, ("min", "median", "max")),
        fit_error_px=_summary(np.array(errors), ("mean", "median", "p95", "max")),
        control_points=_summary(np.array(controls, dtype=float), ("median", "max")),
        failed=failed,
    )


def format_stats(stats: DatasetStats) -> str:
    lines = [
        f"annotations      {stats.path}",
        f"frames           {stats.frames} ({stats.frames - len(stats.failed)} fitted, {len(stats.failed)} failed)",
        f"tasks            {len(stats.tasks)}",
    ]
    lines += [f"  {name:<28} {count} frames" for name, count in stats.tasks.items()]
    p, e, c = stats.points_per_polyline, stats.fit_error_px, stats.control_points
    lines += [
        f"points/polyline  min {p['min']:.0f}  median {p['median']:.0f}  max {p['max']:.0f}",
        f"fit error (px)   mean {e['mean']:.3f}  p95 {e['p95']:.3f}  max {e['max']:.3f}",
        f"control points   median {c['median']:.0f}  max {c['max']:.0f}",
    ]
    lines += [f"FAILED {f['frame']}: {f['reason']}" for f in stats.failed]
    return "\n".join(lines)
