"""What can still be read from a damaged .rrd file (bad bytes in the middle, or cut off mid-write).

Rerun's Python reader refuses such a file as a whole, or stops at the damage. A .rrd file is a 12-byte header
then messages, each a 16-byte frame (kind, payload length: little-endian u64) and its payload; kind 0 ends the
stream and a footer (Rerun's index of the chunks) follows. The salvage:

1. walks the message frames; where one makes no sense (unknown kind, a length past the
   end) the bytes up to the next place a run of sound frames starts are skipped; a file cut off mid-write
   keeps every message before the cut;
2. asks Rerun's own reader to read header + the sound messages (without the old footer, which indexes the
   damaged file); if it refuses, a bisection over message prefixes finds the first message it cannot decode,
   which is skipped, and so on for a few rounds.

Each skipped byte range is reported. Damage inside an image's bytes goes unnoticed by Rerun (no checksums on
payloads): such a frame reads back with the damaged bytes.
"""

from __future__ import annotations

import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

FILE_HEADER_BYTES = 12  # "RRF2", version, options
MESSAGE_HEADER_BYTES = 16  # kind, payload length
MESSAGE_KINDS = (1, 2, 3)  # SetStoreInfo, ArrowMsg, BlueprintActivationCommand; 0 is the end of the stream
RESYNC_RUN = 3  # a place counts as the start of sound frames when this many follow (or the file ends cleanly)
SKIP_ROUNDS = 8  # messages Rerun cannot decode that are skipped before giving up on the rest


@dataclass
class Salvage:
    """The chunks read back from a damaged file, and what was skipped (byte ranges [start, end))."""

    chunks: list
    skipped: list[tuple[int, int]] = field(default_factory=list)
    cut_at: int | None = None  # the file ends inside a message (cut off mid-write) at this offset
    size: int = 0
    footer_skipped: bool = False  # the stream's end was reached: Rerun's index after it was not used

    def describe(self, path: Path) -> str:
        """One line naming the file and where it was damaged (console/rrd_reader.py prints it)."""
        if not self.skipped and self.cut_at is None:
            return (f"{path}: damaged after its last message (Rerun's index of the chunks, or the end): read "
                    f"without it, every message kept ({len(self.chunks)} chunks)")
        if not self.skipped and self.cut_at is not None:
            return (f"{path}: cut off mid-write; read the first {self.cut_at:,} of {self.size:,} bytes "
                    f"({len(self.chunks)} chunks), the rest is lost")
        ranges = ", ".join(f"{a:,}-{b:,}" for a, b in self.skipped)
        lost = sum(b - a for a, b in self.skipped)
        cut = f"; cut off mid-write at byte {self.cut_at:,}" if self.cut_at is not None else ""
        return (f"{path}: damaged: skipped unreadable bytes {ranges} ({lost:,} of {self.size:,} bytes){cut}; "
                f"kept {len(self.chunks)} chunks from the rest")


def _frame_at(data: bytes, offset: int) -> tuple[int, int] | None:
    """(kind, end of its payload) of a sound message frame at `offset`, else None."""
    if offset + MESSAGE_HEADER_BYTES > len(data):
        return None
    kind, length = struct.unpack_from("<QQ", data, offset)
    end = offset + MESSAGE_HEADER_BYTES + length
    if kind not in (0, *MESSAGE_KINDS) or end > len(data):
        return None
    return kind, end


def _sound_run_starts(data: bytes, offset: int) -> bool:
    """Whether RESYNC_RUN sound frames start at `offset` (fewer when the stream ends cleanly after them)."""
    for _ in range(RESYNC_RUN):
        frame = _frame_at(data, offset)
        if frame is None:
            return False
        kind, offset = frame
        if kind == 0 or offset == len(data):
            return True
    return True


def _resync(data: bytes, start: int) -> int | None:
    """The first offset after `start` where sound frames start again (a kind's 8-byte pattern is searched)."""
    patterns = [struct.pack("<Q", kind) for kind in MESSAGE_KINDS]
    found = {p: data.find(p, start) for p in patterns}
    while True:
        live = {p: at for p, at in found.items() if at >= 0}
        if not live:
            return None
        pattern, at = min(live.items(), key=lambda item: item[1])
        if _sound_run_starts(data, at):
            return at
        found[pattern] = data.find(pattern, at + 1)


def message_spans(data: bytes) -> tuple[list[tuple[int, int]], list[tuple[int, int]], int | None, bool]:
    """(sound messages' byte spans, skipped spans, where a final message was cut off or None, whether the stream's
    end message was reached: the footer follows it)."""
    spans: list[tuple[int, int]] = []
    skipped: list[tuple[int, int]] = []
    offset = FILE_HEADER_BYTES
    cut_at = None
    ended = False
    while offset < len(data):
        frame = _frame_at(data, offset)
        if frame is not None:
            kind, end = frame
            if kind == 0:
                ended = True  # the footer follows
                break
            spans.append((offset, end))
            offset = end
            continue
        following = _resync(data, offset + 1)
        if following is None:
            whole_header = offset + MESSAGE_HEADER_BYTES <= len(data)
            kind = struct.unpack_from("<Q", data, offset)[0] if whole_header else None
            if kind in MESSAGE_KINDS or not whole_header:
                cut_at = offset  # a sound frame header whose payload runs past the end: cut off mid-write
            else:
                skipped.append((offset, len(data)))
            break
        skipped.append((offset, following))
        offset = following
    return spans, skipped, cut_at, ended


def framing_broken(path: Path) -> bool:
    """Whether a message frame of the .rrd `path` makes no sense (Rerun's reader silently stops at such a place,
    logging only "trailing bytes"; a cut-off end is not counted: Rerun reads everything before it)."""
    _spans, skipped, _cut_at, _ended = message_spans(Path(path).read_bytes())
    return bool(skipped)


def salvage(path: Path, read) -> Salvage:
    """The readable part of the damaged .rrd `path`; `read(file) -> chunks` is Rerun's reader (raising when it
    refuses a file)."""
    data = Path(path).read_bytes()
    spans, skipped, cut_at, ended = message_spans(data)
    header = data[:FILE_HEADER_BYTES]
    with tempfile.TemporaryDirectory() as tmp:
        candidate = Path(tmp) / "salvaged.rrd"

        def chunks_of(kept: list[tuple[int, int]]):
            if not kept:
                return []
            candidate.write_bytes(header + b"".join(data[a:b] for a, b in kept))
            try:
                return read(candidate)
            except Exception:  # noqa: BLE001 - Rerun refuses a file with RuntimeError, ValueError ...
                return None

        good_prefix = 0  # spans[:good_prefix] are known to read
        for _round in range(SKIP_ROUNDS + 1):
            chunks = chunks_of(spans)
            if chunks is not None:
                return Salvage(chunks, sorted(skipped), cut_at, len(data), ended)
            lo, hi = good_prefix, len(spans)  # invariant: spans[:lo] reads, spans[:hi] does not
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if chunks_of(spans[:mid]) is not None:
                    lo = mid
                else:
                    hi = mid
            skipped.append(spans[lo])  # the first message Rerun cannot decode
            spans = spans[:lo] + spans[lo + 1:]
            good_prefix = lo
        kept = spans[:good_prefix]
        skipped.append((spans[good_prefix][0] if good_prefix < len(spans) else len(data), len(data)))
        chunks = chunks_of(kept) or []
    return Salvage(chunks, sorted(skipped), cut_at, len(data), ended)
