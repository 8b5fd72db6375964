"""Rerun's web viewer as a child process: `rerun --serve-web` from the rerun-sdk wheel on 127.0.0.1, which the
review web server (console/review_web.py) proxies. The child gets its own process group (Ctrl-C reaches only us,
and we end it) and SIGTERM when the thread that started it ends (PR_SET_PDEATHSIG on Linux), so it never outlives
this process."""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from console.ports import free_local_port

CHILD_START_S = 20.0


def rerun_binary() -> str:
    """The real `rerun` executable of the rerun-sdk wheel (its `bin/rerun` is a Python wrapper that would leave
    the viewer running when it is ended), else the wrapper next to this Python, else the one on PATH."""
    with contextlib.suppress(ImportError):
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    found = shutil.which("rerun")
    if not found:
        raise OSError("the Rerun viewer (`rerun`, from the rerun-sdk package) is not installed")
    return found


def _die_with_parent() -> None:
    """In the child before exec: its own process group (Ctrl-C goes to us, we end it), and SIGTERM when we die."""
    os.setpgid(0, 0)
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


_PRCTL = None
if sys.platform.startswith("linux"):
    with contextlib.suppress(OSError, AttributeError):
        _PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it


class RerunWebViewerProcess:
    """`rerun --serve-web` on 127.0.0.1, serving only the web viewer's files (given a URL to open, Rerun starts
    no gRPC server). Started from a long-lived thread (the child gets SIGTERM when that thread ends)."""

    def __init__(self, open_url: str = "http://127.0.0.1/") -> None:
        self.open_url = open_url
        self.port: int | None = None
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self, timeout_s: float = CHILD_START_S) -> int:
        binary = rerun_binary()
        last = "did not start"
        for _attempt in range(3):  # a free port can be taken between choosing and binding it
            port = free_local_port()
            self._log = tempfile.TemporaryFile()
            command = [binary, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(port), self.open_url]
            self.proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log,
                                         preexec_fn=_die_with_parent, close_fds=True)  # noqa: PLW1509
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and self.proc.poll() is None:
                with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    self.port = port
                    return port
                time.sleep(0.1)
            last = self._last_line() or f"exit status {self.proc.poll()}"
            self.stop()
        raise OSError(f"the Rerun web viewer did not start: {last}")

    def _last_line(self) -> str:
        if self._log is None:
            return ""
        with contextlib.suppress(OSError, ValueError):
            self._log.seek(0)
            lines = [ln for ln in self._log.read().decode(errors="replace").splitlines() if ln.strip()]
            return re.sub(r"\x1b\[[0-9;]*m", "", lines[-1]) if lines else ""
        return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
        if self._log is not None:
            with contextlib.suppress(OSError):
                self._log.close()
            self._log = None

