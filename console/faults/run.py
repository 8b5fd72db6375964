"""One fault, end to end: a fresh console, something moving the robot, the fault, and what followed."""

from __future__ import annotations

import contextlib
import errno
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from console.faults.cases import Fault
from console.faults.net import CuttableProxy
from console.faults.worlds import WORLDS

MOVING_MM = 0.5  # the robot counts as moving once it went this far (simulator: this much normalised action)
OBSERVE_S = 2.5  # after the fault the operator (or the policy) keeps trying this long
SMALL_FS_MB = 48  # the file system of the disk-full fault


@dataclass(frozen=True)
class FaultRow:
    fault: str
    world: str
    still_after_ms: float | None  # None: the fault could not be run
    moved_mm: float | None
    moved_deg: float | None
    shown: str  # the first message that names the fault ('' if none)
    frames_before: int  # frames recorded before the fault
    frames_kept: int | None  # of those, read back from the recording with Rerun's reader
    passed: bool
    note: str = ""


class BrowserProcess:
    """console.faults.browser in a child process: a browser that can be killed outright."""

    def __init__(self, url: str, origin: str, drive: str, flood_hz: float = 0.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "console.faults.browser", url, "--origin", origin, "--drive", drive,
             "--flood", str(flood_hz)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self._expect("ready", 90.0)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def _expect(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if line.startswith(prefix):
                return line
        raise RuntimeError(f"the browser process never said {prefix!r}: {self.proc.stderr.read()[-2000:]}"
                           if self.proc.poll() is not None else f"the browser process never said {prefix!r}")

    def press_stop(self) -> float:
        self.proc.stdin.write("stop\n")
        self.proc.stdin.flush()
        return float(self._expect("pressed", 10.0).split()[1])

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        self._expect("ok", 10.0)

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill()


class SmallFileSystem:
    """A tmpfs of `size_mb` mounted at `path` (needs root); full() fills it to the last byte."""

    def __init__(self, path: Path, size_mb: int) -> None:
        path.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise OSError(f"cannot mount a {size_mb} MB tmpfs at {path}: {done.stderr.strip() or 'not root?'}")
        self.path = path

    def fill(self) -> float:
        t0 = time.monotonic()
        block = b"\0" * (1 << 20)
        with (self.path / "filler.bin").open("wb", buffering=0) as file:
            try:
                while True:
                    file.write(block)
            except OSError as error:
                if error.errno != errno.ENOSPC:
                    raise
        return t0

    def close(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


class Run:
    """What a fault acts on: the world, the controlling browser, the proxy, the pad, the frozen workers."""

    def __init__(self, world, operator=None, proxy=None, pad=None, small_fs=None) -> None:
        self.world = world
        self.operator = operator
        self.proxy = proxy
        self.pad = pad
        self.small_fs = small_fs
        self.frozen: list[int] = []
        self.flood: BrowserProcess | None = None

    def start_flood(self, hz: float) -> None:
        self.flood = BrowserProcess(self.world.url, self.world.origin, "none", flood_hz=hz)

    def fill_disk(self) -> float:
        return self.small_fs.fill()


def _messages(app) -> list[str]:
    texts = [text for _, text in list(app.warnings)]
    return texts + [str(app.modes.reason or ""), str(app.worker_dead or "")]


class MessageLog:
    """Everything the operator was shown (the console keeps only its newest warnings on screen), every 20 ms."""

    def __init__(self, app) -> None:
        self.app = app
        self.seen: list[str] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="message-log", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.wait(0.02):
            for text in _messages(self.app):
                if text and text not in self.seen:
                    self.seen.append(text)

    def close(self) -> list[str]:
        self._done.set()
        self._thread.join(timeout=1.0)
        return self.seen


def recorded_frames(path: Path | None) -> int | None:
    """Frames of the AP plane Rerun's reader gets back from the run (None: nothing readable)."""
    if path is None:
        return None
    from console.rrd_reader import read_columns

    try:
        return len(read_columns(path).get("/ap/image", {}).get("frame", []))
    except Exception:  # noqa: BLE001 - an unreadable run is reported as such
        return None


def bring_wire_into_view(app, timeout_s: float = 120.0) -> None:
    """As an operator does before handing over: jog the wire in (TELEOP) until the shape model sees it on every
    plane (autonomy refuses while it does not: at the access the wire is not yet in the field of view)."""
    deadline = time.monotonic() + timeout_s
    app.modes.request_teleop()
    while time.monotonic() < deadline:
        result = app.latest_result
        if result is not None and result.predictions and all(p.valid for p in result.predictions.values()):
            app.modes.request_idle("the wire is in view")
            return
        app.operator_move((1.0, 0.0), "fault suite: bring the wire into view")
        time.sleep(0.05)
    raise TimeoutError(f"the shape model never saw the wire within {timeout_s:.0f} s of jogging")


def run_fault(fault: Fault, workdir: Path, factories: dict | None = None) -> FaultRow:
    workdir.mkdir(parents=True, exist_ok=True)
    small_fs = pad = world = operator = proxy = None
    run = None
    try:
        runs_dir = workdir / "runs"
        if fault.inject.__name__ == "disk_full":
            small_fs = SmallFileSystem(workdir / "small_fs", SMALL_FS_MB)
            runs_dir = small_fs.path / "runs"
        joystick = None
        if fault.drive == "joystick":
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
            from hardware.virtual_joystick import VirtualPad

            pad, joystick = VirtualPad(), ""
        world = WORLDS[fault.world](runs_dir, factories=factories, joystick=joystick)
        app = world.app
        if fault.inject.__name__ == "network_cut":
            proxy = CuttableProxy(app.port)
        url = f"ws://127.0.0.1:{proxy.port}" if proxy else world.url
        started_s = time.monotonic()
        if fault.drive == "joystick":
            from hardware.virtual_joystick import LEFT_Y, RIGHT_SHOULDER

            app.modes.request_teleop()
            pad.button(RIGHT_SHOULDER)
            pad.axis(LEFT_Y, -1.0)
        else:
            if fault.drive == "autonomy":
                bring_wire_into_view(app)
                started_s = time.monotonic()
            operator = BrowserProcess(url, world.origin, fault.drive)
        run = Run(world, operator, proxy, pad, small_fs)
        deadline = time.monotonic() + 120.0
        asked_s = time.monotonic()
        while world.moved_since(started_s) < MOVING_MM:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the robot never moved ({app.modes.mode.value}: {app.modes.reason}; "
                                   f"warnings: {_messages(app)[-4:]})")
            if operator is not None and time.monotonic() - asked_s > 3.0 and app.modes.mode.value == "IDLE":
                operator.send(fault.drive)  # the console was not ready for the first click
                asked_s = time.monotonic()
            time.sleep(0.05)
        time.sleep(0.5)  # well under way
        frames_before = app.recorder.frames_recorded if app.recorder else 0
        log = MessageLog(app)
        t0 = fault.inject(run)
        time.sleep(OBSERVE_S)
        reaction = world.reaction(t0)
        pattern = re.compile(fault.expect)
        shown = next((m for m in log.close() if pattern.search(m)), "")
    except Exception as error:  # noqa: BLE001 - one fault that cannot run is a failed row, not a crashed suite
        _close(run, world, operator, proxy, pad, small_fs)
        return FaultRow(fault.name, fault.world, None, None, None, "", 0, None, False,
                        f"could not run: {type(error).__name__}: {error}")
    if fault.undo is not None:
        fault.undo(run)
    run_path = world.app.run_path
    _close(run, world, operator, proxy, pad, None)
    kept = recorded_frames(run_path)
    if small_fs is not None:
        small_fs.close()
    still_ok = reaction.still_after_s <= fault.limit_s
    kept_ok = kept is not None and kept >= frames_before
    note = "" if still_ok else f"still only after {reaction.still_after_s * 1e3:.0f} ms (limit {fault.limit_s * 1e3:.0f})"
    return FaultRow(fault.name, fault.world, reaction.still_after_s * 1e3, reaction.moved_mm, reaction.moved_deg,
                    shown[:120], frames_before, kept, still_ok and bool(shown) and kept_ok, note)


def _close(run, world, operator, proxy, pad, small_fs) -> None:
    if run is not None:
        from console.faults.cases import thaw

        thaw(run)
        if run.flood is not None:
            run.flood.close()
    for part in (operator, proxy, world):
        if part is not None:
            with contextlib.suppress(Exception):
                part.close()
    if pad is not None:
        pad.unplug()
    if small_fs is not None:
        small_fs.close()
        shutil.rmtree(small_fs.path, ignore_errors=True)
