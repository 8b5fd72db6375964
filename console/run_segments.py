"""A console run on disk: one or more segment files of the same Rerun recording (console/recorder.py).

    runs/20260101-120000.rrd           the first segment; its name is the run's name everywhere
    runs/20260101-120000.part001.rrd   the next minute, and so on (same recording id: the viewer merges them)

Damage to one file (a bad sector, a copy cut short) then costs at most that segment's unreadable part.
"""

from __future__ import annotations

import glob
import re
from pathlib import Path

PART_RE = re.compile(r"^(?P<run>.+)\.part(?P<index>\d{3,})\.rrd$")


def segment_path(run: Path, index: int) -> Path:
    """The file of segment `index` of the run whose first segment is `run` (index 0: `run` itself)."""
    run = Path(run)
    return run if index == 0 else run.with_name(f"{run.stem}.part{index:03d}.rrd")


def is_part(path: Path) -> bool:
    """Whether `path` is a later segment (not the first, which names the run)."""
    return PART_RE.match(Path(path).name) is not None


def run_of(path: Path) -> Path:
    """The run (first segment) a segment file belongs to; a first segment is its own run."""
    path = Path(path)
    match = PART_RE.match(path.name)
    return path.with_name(match["run"] + ".rrd") if match else path


def run_segments(path: Path) -> list[Path]:
    """The existing segment files of the run `path` belongs to, in recording order."""
    run = run_of(path)
    parts = [p for p in run.parent.glob(glob.escape(run.stem) + ".part*.rrd") if run_of(p) == run]
    parts.sort(key=lambda p: int(PART_RE.match(p.name)["index"]))
    return ([run] if run.is_file() else []) + parts


def list_runs(runs_dir: Path) -> list[Path]:
    """The runs in `runs_dir` (their first segments), the most recently written first."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    newest: dict[Path, float] = {}
    for path in runs_dir.glob("*.rrd"):
        run = run_of(path)
        try:
            newest[run] = max(newest.get(run, 0.0), path.stat().st_mtime)
        except OSError:  # deleted meanwhile
            continue
    return sorted((run for run in newest if run.is_file()), key=lambda run: newest[run], reverse=True)


def run_size_bytes(run: Path) -> int:
    """All segments of a run together."""
    total = 0
    for path in run_segments(run):
        try:
            total += path.stat().st_size
        except OSError:
            continue
    return total
