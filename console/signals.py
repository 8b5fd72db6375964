"""Cross-process flags that never hang when the other process dies.

`multiprocessing.Event.set()` blocks forever when a process died while waiting on that Event (its
condition variable counts the dead sleeper), which would freeze the STOP button. These flags are plain
shared memory (no locks): setting one is a single store, reading one is a single load. A WakeFlag (the
STOP flag, the inference worker's frame request) also writes a byte into a pipe so the one waiting thread
wakes at once instead of polling. A Heartbeat is a worker's "still running" time stamp (console.liveness).
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
import traceback
from collections.abc import Callable

from console.messages import WorkerEvent

POLL_S = 0.002  # how often a waiting SharedFlag looks again


class SharedFlag:
    """A set/clear flag in shared memory; `wait()` polls every 2 ms."""

    def __init__(self, ctx) -> None:
        self._value = ctx.RawValue("b", 0)

    def is_set(self) -> bool:
        return bool(self._value.value)

    def set(self) -> None:
        self._value.value = 1

    def clear(self) -> None:
        self._value.value = 0

    def wait(self, timeout: float | None = None, poll_s: float = POLL_S) -> bool:
        """True as soon as the flag is set (seen within `poll_s`), False after `timeout` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._value.value:
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                time.sleep(min(poll_s, remaining))
            else:
                time.sleep(poll_s)
        return True


class WakeFlag(SharedFlag):
    """A SharedFlag whose `set()` also writes a byte into a pipe, so the one process waiting on it wakes at
    once instead of polling. Setting never blocks (the pipe is non-blocking; a full or dead pipe is ignored).
    """

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self._reader, self._writer = ctx.Pipe(duplex=False)
        self._writer_ready = False

    def set(self) -> None:
        self._value.value = 1
        if not self._writer_ready:
            with contextlib.suppress(OSError, ValueError):
                os.set_blocking(self._writer.fileno(), False)  # a full or dead pipe must never block the setter
            self._writer_ready = True
        with contextlib.suppress(OSError, ValueError):
            self._writer.send_bytes(b"s")

    def wait(self, timeout: float | None = None) -> bool:
        if self._value.value:
            return True
        try:
            if self._reader.poll(timeout):
                while self._reader.poll(0):
                    self._reader.recv_bytes()
        except (EOFError, OSError):
            return super().wait(timeout)  # the setting side is gone: poll the flag
        return bool(self._value.value)


class StopSignal(WakeFlag):
    """The STOP latch shared by the GUI and the control process, with the time it was set.

    `set()` (GUI) stores the time, then the flag, then nudges the pipe; `wait()` (control process) sleeps on
    the pipe, so a STOP is seen within microseconds, and falls back to the flag if the pipe is gone.
    """

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.set_time = ctx.RawValue("d", 0.0)  # monotonic time of the last set()

    def set(self) -> None:
        self.set_time.value = time.monotonic()
        super().set()


class Heartbeat:
    """A monotonic time stamp in shared memory (no lock: one store, one load).

    Written by ONE worker's main loop on every iteration, never by a side thread, so that a loop that hangs
    (stuck in a call, or the process frozen) shows as an ageing stamp. Also keeps the longest gap seen
    between two beats (the number the limits are chosen from)."""

    def __init__(self, ctx) -> None:
        self._stamp_s = ctx.RawValue("d", 0.0)
        self._longest_gap_s = ctx.RawValue("d", 0.0)

    def beat(self) -> None:
        now = time.monotonic()
        last = self._stamp_s.value
        if 0.0 < last < now and now - last > self._longest_gap_s.value:
            self._longest_gap_s.value = now - last
        self._stamp_s.value = now

    def pause(self, seconds: float) -> None:
        """Before a step known to block the loop (a new simulator episode): the beat counts as fresh for
        `seconds` more. The next beat() ends the pause."""
        self._stamp_s.value = time.monotonic() + seconds

    def age_s(self, now: float | None = None) -> float | None:
        """Seconds since the last beat (0 during a pause), None before the first one."""
        stamp = self._stamp_s.value
        if stamp <= 0.0:
            return None
        return max(0.0, (time.monotonic() if now is None else now) - stamp)

    @property
    def longest_gap_s(self) -> float:
        return float(self._longest_gap_s.value)


def leave_on_signals(shutdown: SharedFlag) -> None:
    """In a worker process: SIGTERM sets `shutdown` (the loop ends the clean way: robot stopped, port
    closed); SIGINT is ignored, since Ctrl-C in a terminal reaches every process of the console and the
    GUI process shuts the workers down in order."""
    signal.signal(signal.SIGTERM, lambda _signum, _frame: shutdown.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# A worker's copies of these queues drop what is unsent when it exits: frames and results are newest-only
# anyway, and a worker whose GUI died (killed, crashed) hung in exit on a full frames pipe, orphaned. Its events
# (the "error" that says why it died) still flush.
LATEST_ONLY_QUEUES = ("frames", "display_frames", "results", "status")


def run_worker(run: Callable[[], None], channels, source: str, failure: str) -> None:
    """The body of a worker process (spawn): `run()` until shutdown. SIGTERM ends it the clean way; any
    failure is reported on `channels.events` as `WorkerEvent(source, "error", "<failure>: <why>")` before
    the process exits with status 1, so the GUI learns why the worker died."""
    leave_on_signals(channels.shutdown)
    for name in LATEST_ONLY_QUEUES:  # never wait at exit to flush these to a GUI that may be gone
        queue = getattr(channels, name, None)
        if queue is not None:
            queue.cancel_join_thread()
    try:
        run()
    except BaseException as error:  # noqa: BLE001 - reported, then the process exits
        detail = "".join(traceback.format_exception_only(type(error), error)).strip()
        with contextlib.suppress(Exception):
            channels.events.put(WorkerEvent(source, "error", f"{failure}: {detail}"), timeout=1.0)
        if os.environ.get("SPLINEFORMER_DEBUG"):
            traceback.print_exc()
        raise SystemExit(1) from None
