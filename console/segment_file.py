"""One recording segment on disk, written by Rerun through a pipe that this process drains onto the disk.

    rerun.RecordingStream.save(FIFO) --pipe--> drain thread --write--> runs/<run>[.partNNN].rrd

Why not Rerun's own file sink: when a write fails (a full disk) it only logs the reason, and in rerun-sdk 0.41
the stream then hangs forever in flush/disconnect/drop and at interpreter exit (measured on a full 512 KiB tmpfs).
Through the pipe Rerun never sees the error: the drain thread keeps reading (and discards what it cannot write),
so Rerun can always finish, and the error reaches Python with its errno. The bytes on disk are exactly what
Rerun's file sink would have written (header, messages, footer).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
import threading
from pathlib import Path

DRAIN_READ_BYTES = 1 << 20
RESERVE_BYTES = 4 << 20  # disk space held back for the bytes still on their way when the disk fills (~10 s of run)
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def reserve_path(run: Path) -> Path:
    """The reserve file of the run `run` (its first segment): hidden, beside it."""
    run = Path(run)
    return run.with_name(f".{run.stem}.reserve")


class DiskReserve:
    """A file of RESERVE_BYTES next to the run, given back when the disk fills: what Rerun still has buffered at
    that moment (up to a flush interval of frames) then lands on the disk instead of being lost. None where the
    space is not there to hold back."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.held = False
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.posix_fallocate(fd, 0, RESERVE_BYTES)
                self.held = True
            finally:
                os.close(fd)
        except OSError:
            self.release()

    def release(self) -> bool:
        """Give the space back; True if there was any to give."""
        was_held, self.held = self.held, False
        with contextlib.suppress(OSError):
            self.path.unlink()
        return was_held


class SegmentFile:
    """The segment file `path` (created now; OSError if it cannot be) and the pipe Rerun writes it through.
    With a `reserve`, a full disk is still reported as the error, but what follows is written into the reserve's
    space (until that is full too)."""

    def __init__(self, path: Path, reserve: DiskReserve | None = None) -> None:
        self.path = Path(path)
        self.reserve = reserve
        self.error: OSError | None = None  # the first write error
        self._dead = False  # nothing more can be written: what follows is discarded
        self.bytes_written = 0
        self._file = open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed by the drain thread
        self._dir = tempfile.mkdtemp(prefix="splineformer-rrd-")
        self.pipe_path = Path(self._dir) / "segment.rrd"
        try:
            os.mkfifo(self.pipe_path)
        except OSError:
            self._file.close()
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        self._thread = threading.Thread(target=self._drain, name="recorder-disk", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        """Copy the pipe onto the disk until Rerun closes its end (its open meets this one)."""
        try:
            with open(self.pipe_path, "rb", buffering=0) as pipe:
                self._remove_pipe_name()  # both ends are open: a crash leaves nothing behind in /tmp
                while chunk := pipe.read(DRAIN_READ_BYTES):
                    if not self._dead:
                        self._write(chunk)
        except OSError as error:  # the pipe itself (never seen): the segment ends here
            self.error = self.error or error
        finally:
            with contextlib.suppress(OSError):
                self._file.close()

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                written = self._file.write(view)
            except OSError as error:
                self.error = self.error or error
                if error.errno in DISK_FULL and self.reserve is not None and self.reserve.release():
                    continue  # the reserve's space is free now: the same bytes again
                self._dead = True
                with contextlib.suppress(OSError):
                    self._file.close()
                return
            self.bytes_written += written
            view = view[written:]

    def finish(self, timeout_s: float) -> bool:
        """After Rerun closed the stream (disconnect): wait for the last bytes to reach the disk; False if they
        did not within `timeout_s` (a stalled disk). Also ends the drain when Rerun never opened the pipe."""
        self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            self._unblock()
            self._thread.join(timeout=0.5)
        done = not self._thread.is_alive()
        if done:
            self._remove_pipe_name()
        return done

    def _remove_pipe_name(self) -> None:
        shutil.rmtree(self._dir, ignore_errors=True)

    def _unblock(self) -> None:
        """A drain still waiting for Rerun to open the pipe gets an end of file."""
        with contextlib.suppress(OSError):
            os.close(os.open(self.pipe_path, os.O_WRONLY | os.O_NONBLOCK))
