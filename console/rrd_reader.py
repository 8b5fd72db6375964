"""Reading a console recording (runs/*.rrd, console/recorder.py) back: per-entity columns, by frame.

A run is one or more segment files (console/run_segments.py), read in order as one. Rerun's own reader does the
reading; a file damaged in the middle or cut off mid-write gives what can still be read (console/rrd_salvage.py),
with a warning naming the file and the damaged bytes, and a file that is not a recording says so in one line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from console.rrd_salvage import framing_broken, salvage
from console.run_segments import is_part, run_segments

RRD_MAGIC = b"RRF2"  # the first four bytes of every .rrd file Rerun writes


def read_run_chunks(path: Path, problems: list[str] | None = None) -> list:
    """The chunks of every segment of the run `path` (its first segment; a later segment alone is read alone),
    in recording order. A damaged segment gives what can be read of it; one that gives nothing is skipped, unless
    no segment gives anything (ValueError, the first one's reason). Each problem is printed to stderr as a
    warning line and appended to `problems`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found")
    segments = [path] if is_part(path) else run_segments(path)
    chunks: list = []
    first_error: ValueError | None = None
    for segment in segments:
        try:
            chunks.extend(_read_chunks(segment, problems=problems))
        except ValueError as error:
            first_error = first_error or error
            if len(segments) > 1:
                _warn(f"{error}; the run's other segments are read", problems)
    if not chunks and first_error is not None:
        raise first_error
    return chunks


def _warn(text: str, problems: list[str] | None) -> None:
    print(f"warning: {text}", file=sys.stderr)
    if problems is not None:
        problems.append(text)


def _read_chunks(path: Path, limit: int | None = None, problems: list[str] | None = None) -> list:
    """The chunks of one .rrd file (the first `limit` of them); a file that is not one raises ValueError saying
    so. A damaged file gives what can still be read of it (console/rrd_salvage.py), with a warning."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found")
    with path.open("rb") as file:
        head = file.read(len(RRD_MAGIC))
    if head != RRD_MAGIC:
        raise ValueError(f"{path}: not a Rerun recording (the file does not start with {RRD_MAGIC.decode()})")
    try:
        chunks = _stream_chunks(path, limit)
    except Exception as error:  # noqa: BLE001 - Rerun refuses a damaged file with RuntimeError, ValueError ...
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
    else:
        if limit is not None or not framing_broken(path):
            return chunks
        reason = "a message frame is damaged"  # Rerun's reader stops there without saying so
    rescued = salvage(path, lambda candidate: _stream_chunks(candidate, limit))
    if not rescued.chunks:
        raise ValueError(f"{path}: unreadable Rerun recording ({reason})")
    _warn(rescued.describe(path), problems)
    return rescued.chunks


def _stream_chunks(path: Path, limit: int | None) -> list:
    """Rerun's own reader; RuntimeError for a file it refuses."""
    import itertools
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a run still being written (or cut off by a crash) has no footer
        return list(itertools.islice(RrdReader(path).stream(), limit))


def check_recording(path: Path) -> None:
    """Raise FileNotFoundError / ValueError (one clear line) unless `path` starts like a .rrd file.

    Only the header is checked: the viewer also shows a run cut off mid-write, which Rerun's Python reader
    refuses as a whole (the export reads what can be read: console/rrd_salvage.py).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found (recordings are in runs/ by default)")
    with path.open("rb") as file:
        head = file.read(64)
    if not head.startswith(RRD_MAGIC):
        raise ValueError(f"{path}: not a Rerun recording (the file does not start with {RRD_MAGIC.decode()})")
    if len(head) < 64:
        raise ValueError(f"{path}: empty Rerun recording ({len(head)} bytes: nothing was logged)")


def read_columns(path: Path, problems: list[str] | None = None) -> dict[str, dict[str, list]]:
    """entity path -> {"frame": [...], component column: [...]} for every temporal chunk of a run (all its
    segments: read_run_chunks, which reports damage into `problems`).

    Static entities (the config, once per segment) are returned with an empty "frame" list.
    """
    chunks = read_run_chunks(path, problems)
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


def any_values(columns: dict, entity: str, field: str) -> list:
    """The values of one field of an AnyValues entity (read_columns), one per logged row."""
    col = columns.get(entity, {})
    return [v[0] if isinstance(v, list) and len(v) == 1 else v for v in col.get(field, [])]


CONTAINER_KINDS = {1: "Tabs", 2: "Horizontal", 3: "Vertical", 4: "Grid"}  # Rerun's ContainerKind


def read_blueprint(path: Path) -> dict | None:
    """The layout stored in a .rrd (console/blueprint.py) as the viewer will read it, or None without one.

    A tree from the viewport's root container: a container is {"kind": "Horizontal" | "Vertical" | "Tabs" |
    "Grid", "name", "contents": [...]}, a view {"kind": Rerun's view class ("2D", "TimeSeries", "TextLog",
    "Tensor", ...), "name", "origin", "query": its entity queries}. The newest blueprint wins: each segment of a run
    holds the layout of its time, so the last segment that can be read and has one is read."""
    import uuid
    import warnings

    from rerun.chunk import RrdReader

    path = Path(path)
    segments = [path] if is_part(path) else run_segments(path)
    for segment in reversed(segments or [path]):
        try:
            reader = RrdReader(segment)
            stores = reader.blueprints()
        except RuntimeError:
            continue
        if stores:
            break
    else:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        by_store = [list(reader.stream(store=store)) for store in stores]

    def sent_ns(chunks: list) -> int:  # when a blueprint was sent: its rows' newest log_time
        times = [c.to_record_batch().column("log_time").cast("int64").to_pylist() for c in chunks
                 if "log_time" in c.to_record_batch().schema.names]
        return max((t for ts in times for t in ts if t is not None), default=0)

    chunks = max(by_store, key=sent_ns)
    parts: dict[str, dict] = {}  # "view/<id>" or "container/<id>" -> its latest values
    root = None
    for chunk in chunks:
        batch = chunk.to_record_batch()
        names = batch.schema.names
        entity = chunk.entity_path.strip("/")
        if entity == "viewport":
            root_id = _latest(batch, "ViewportBlueprint:root_container")
            root = f"container/{uuid.UUID(bytes=bytes(root_id))}" if root_id else root
        elif entity.startswith("view/") and entity.endswith("/ViewContents"):
            parts.setdefault(entity.rsplit("/", 1)[0], {})["query"] = _latest(batch, "ViewContents:query", whole=True)
        elif entity.startswith("view/"):
            part = parts.setdefault(entity, {})
            for key, column in (("kind", "ViewBlueprint:class_identifier"), ("name", "ViewBlueprint:display_name"),
                                ("origin", "ViewBlueprint:space_origin")):
                part[key] = _latest(batch, column) if column in names else part.get(key)
        elif entity.startswith("container/"):
            part = parts.setdefault(entity, {})
            kind = _latest(batch, "ContainerBlueprint:container_kind")
            part["kind"] = CONTAINER_KINDS.get(kind, kind)
            part["name"] = _latest(batch, "ContainerBlueprint:display_name")
            part["contents"] = _latest(batch, "ContainerBlueprint:contents", whole=True)

    def tree(key: str) -> dict:
        part = dict(parts.get(key, {}))
        if key.startswith("container/"):
            part["contents"] = [tree(child) for child in part.get("contents", [])]
        else:
            part.setdefault("query", [])
        return part

    return tree(root) if root else None


def _latest(batch, column: str, whole: bool = False):
    """The newest row's value of `column` in a record batch (None / [] when absent); a one-element list is
    unwrapped unless `whole` (a list component such as a view's queries)."""
    names = batch.schema.names
    values = batch.column(names.index(column)).to_pylist() if column in names else []
    value = values[-1] if values else None
    if whole:
        return list(value or [])
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def blueprint_views(layout: dict | None) -> list[dict]:
    """Every view of a read_blueprint() tree, in layout order."""
    if not layout:
        return []
    if "query" in layout:
        return [layout]
    return [view for part in layout.get("contents", []) for view in blueprint_views(part)]
