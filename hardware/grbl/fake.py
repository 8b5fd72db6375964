"""A fake GRBL 1.1 board on a pseudo-terminal, for tests and for trying the CLI without hardware.

The board itself (what it answers, how jogs run) is hardware/grbl/fake_board.py; this module is the wire:
a pty whose slave path a serial client opens, a thread that reads what the client sends, a thread that runs
the board in time, and disconnect (closing the master). Every byte received is recorded so tests can assert
exactly what the driver sent.

    python -m hardware.grbl.fake        # prints the pty path; then `splineformer robot status --port PATH`
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import os
import select
import sys
import threading
import time
import tty

from hardware.grbl.fake_board import FACTORY_SETTINGS, FakeGrblBoard, configured_settings
from hardware.grbl.protocol import REALTIME_BYTES


class FakeGrbl(FakeGrblBoard):
    """GRBL 1.1 on a pty. `port` is the path a serial client opens: the pty's slave, or `link` (a symlink to
    it that stays the same across `unplug()` / `replug()`, like /dev/ttyACM0 for a USB board). Use as a
    context manager. The other arguments are the board's (`FakeGrblBoard`)."""

    def __init__(
        self,
        settings: dict[int, float] | None = None,
        *,
        responder: str = "grbl",
        status_mask: int | None = None,
        tick_s: float = 0.004,
        link: str | os.PathLike | None = None,
    ):
        super().__init__(settings, responder=responder, status_mask=status_mask, tick_s=tick_s)
        self.link = None if link is None else os.fspath(link)
        self.received = bytearray()  # every byte the client sent, in order
        self.sent = bytearray()  # every byte this board sent
        self._wake = threading.Event()
        self._closed = False
        self._generation = 0  # bumped by every unplug: the reader of an old pty leaves
        self._open_pty()
        self._threads = [threading.Thread(target=self._work_loop, name="fake-grbl-cpu", daemon=True)]
        self._threads[0].start()

    def _open_pty(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        flags = fcntl.fcntl(self.master_fd, fcntl.F_GETFL)
        fcntl.fcntl(self.master_fd, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.slave_path = os.ttyname(self._slave_fd)
        if self.link is not None:
            if os.path.lexists(self.link):
                os.remove(self.link)
            os.symlink(self.slave_path, self.link)
        self.port = self.link or self.slave_path
        self._connected = True
        self._reader = threading.Thread(
            target=self._read_loop, args=(self.master_fd, self._generation), name="fake-grbl-rx", daemon=True
        )
        self._reader.start()

    # ----------------------------------------------------------------- test helpers
    def __enter__(self) -> FakeGrbl:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def received_lines(self) -> list[str]:
        """The line commands received (realtime bytes removed), in order."""
        with self._lock:
            data = bytes(byte for byte in self.received if byte not in REALTIME_BYTES)
        return [line.strip("\r") for line in data.decode("ascii", "replace").split("\n") if line.strip("\r")]

    def received_realtime(self) -> bytes:
        with self._lock:
            return bytes(byte for byte in self.received if byte in REALTIME_BYTES)

    def clear_received(self) -> None:
        with self._lock:
            self.received.clear()

    def push(self, text: str | bytes) -> None:
        """Send raw text unprompted (garbled lines, unsolicited messages)."""
        self._write(text.encode("ascii") if isinstance(text, str) else text)

    def disconnect(self) -> None:
        """The cable is pulled: close the master side; the client sees the port die."""
        with self._lock:
            self._connected = False
            self._generation += 1
            try:
                os.close(self.master_fd)
            except OSError:
                pass

    def unplug(self) -> None:
        """The USB cable is pulled: the port dies and its device node (`link`, if any) disappears."""
        self.disconnect()
        self._reader.join(timeout=2.0)
        with contextlib.suppress(OSError):
            os.close(self._slave_fd)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.link)

    def replug(self, *, power_cycled: bool = True) -> None:
        """The cable is plugged back in: a new pty behind the same `link`. A USB-powered board lost power
        meanwhile (`power_cycled`): it comes back at MPos 0 (Idle, or Alarm with homing), G54 kept."""
        with self._lock:
            if self._connected:
                raise RuntimeError("replug() needs unplug() first")
            if power_cycled:
                self._power_up()
            self._open_pty()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.disconnect()
        self._wake.set()
        for thread in [*self._threads, self._reader]:
            thread.join(timeout=2.0)
        try:
            os.close(self._slave_fd)
        except OSError:
            pass
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                if os.path.islink(self.link):
                    os.remove(self.link)

    # ----------------------------------------------------------------- I/O
    def _write(self, data: bytes) -> None:
        with self._lock:
            if not self._connected:
                return
            self.sent.extend(data)
            try:
                os.write(self.master_fd, data)
            except BlockingIOError:
                pass  # nobody is reading: a real serial line drops the bytes too
            except OSError:
                self._connected = False

    def _read_loop(self, fd: int, generation: int) -> None:
        while not self._closed and self._connected and self._generation == generation:
            try:
                ready, _, _ = select.select([fd], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                data = os.read(fd, 1024)
            except BlockingIOError:
                continue
            except OSError as error:
                if error.errno == errno.EIO:  # no client has the slave open; keep waiting
                    time.sleep(0.05)
                    continue
                return
            if not data:
                continue
            with self._lock:
                if self._generation != generation:
                    return
                self.received.extend(data)
                self._receive(data)
            self._wake.set()

    def _work_loop(self) -> None:
        last = time.monotonic()
        while not self._closed:
            with self._lock:
                busy = bool(self._planner) or bool(self._rx)
            self._wake.wait(self.tick_s if busy else 0.05)
            self._wake.clear()
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                self._tick(min(dt, 0.05))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hardware.grbl.fake", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--factory", action="store_true", help="start with GRBL factory settings (unconfigured)"
    )
    parser.add_argument("--homing", action="store_true", help="homing enabled: boots in Alarm until $X or $H")
    args = parser.parse_args(argv)
    settings = dict(FACTORY_SETTINGS) if args.factory else configured_settings()
    if args.homing:
        settings[22] = 1
    with FakeGrbl(settings) as fake:
        print(fake.port, flush=True)
        print(f"fake GRBL 1.1h on {fake.port}; Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
