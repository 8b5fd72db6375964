"""The complete part of a .rrd file that was cut off mid-write (disk full, power lost, a copy interrupted).

Rerun's Python reader refuses such a file as a whole, although every message before the cut is intact.
A .rrd file is a 12-byte header ("RRF2", version, options) followed by messages, each a 16-byte frame
(kind and payload length, little-endian u64) and its payload. Walking those frames finds where the last
complete message ends; what is read from that prefix is still checked by Rerun's own reader.
"""

from __future__ import annotations

import struct
from typing import BinaryIO

FILE_HEADER_BYTES = 12
MESSAGE_HEADER_BYTES = 16


def complete_prefix_bytes(file: BinaryIO) -> int:
    """Length of the longest prefix of the open .rrd `file` that ends after a whole message (0: not even one).
    Reads only the message headers (seeking over the payloads), so a long run is not loaded."""
    size = file.seek(0, 2)
    end = offset = FILE_HEADER_BYTES
    while offset + MESSAGE_HEADER_BYTES <= size:
        file.seek(offset)
        _kind, length = struct.unpack("<QQ", file.read(MESSAGE_HEADER_BYTES))
        offset += MESSAGE_HEADER_BYTES + length
        if offset > size:
            break
        end = offset
    return end if end > FILE_HEADER_BYTES else 0
