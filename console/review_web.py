"""Recordings in Rerun's web viewer, served to a browser: `splineformer review RUN.rrd --web` and the console's
"Past runs" links.

    browser --HTTP--> ReviewWebServer (this process; the console's host, e.g. 127.0.0.1)
                        /                   the viewer's page, re_viewer.js, re_viewer_bg.wasm ... : proxied
                                            from a `rerun --serve-web` child bound to 127.0.0.1 (the web viewer
                                            from the rerun-sdk wheel, nothing downloaded)
                        /view/NAME          opens the run NAME in the viewer (a redirect to /?url=.../rrd/NAME
                                            &url=.../rrd/NAME.part001.rrd ...: every segment of the run)
                        /rrd/NAME           the .rrd file itself; the run still being recorded is sent as it grows
                                            (the response stays open and follows the file until it is closed), so
                                            the viewer shows the run in progress live (its segment then: a later
                                            segment shows when the run is opened again)
                        /unlock             the passcode form (only with a passcode)

Everything comes from one origin, so one cookie guards it: with a passcode every request needs the cookie that
the unlock form (or a console link carrying the server's key, shown only to unlocked browsers) sets, except the
recording itself, which Rerun's viewer fetches without cookies: its /rrd/ URL (made by /view/ for a browser with
the cookie) carries a token that opens that one file. Without a passcode the server is on loopback and answers
only requests addressed to a loopback name. The viewer page gets a Content-Security-Policy that keeps it on this
server (Rerun's page otherwise asks the internet for fonts, a release check and usage statistics). The child is
ended with the server, and gets SIGTERM if this process dies first.

This module: what is served (RecordingFiles, RunsFolder) and the server itself: start and stop, addresses,
the rules (passcode, the cookie's key, the per-file token). Answering each request: console/review_requests.py;
the Rerun child: console/rerun_web_viewer.py.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import re
import secrets
import socket
import socketserver
import threading
import time
import urllib.parse
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import ThreadingHTTPServer
from pathlib import Path

from console.rerun_web_viewer import RerunWebViewerProcess
from console.review_requests import ReviewRequestHandler
from console.run_segments import is_part, list_runs, run_of, run_segments

WRONG_PASSCODE_DELAY_S = 0.5  # as the console's (console/sessions.py): slows guessing down
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*\.rrd$")  # what /view/ and /rrd/ accept as a recording name


# ---------------------------------------------------------------------------------------- what is served
# A run is one or more segment files (console/run_segments.py): /view/RUN opens every segment (the viewer merges
# them: one recording id), /rrd/ serves each segment file by its name.
@dataclass
class RecordingFiles:
    """Recordings named on the command line (`review A.rrd B.rrd --web`): each run with all its segments, served
    by file name (a later segment named alone is served alone)."""

    paths: list[Path]
    files: dict[str, Path] = field(init=False)
    runs: dict[str, list[str]] = field(init=False)  # run name -> its segments' names, in order

    def __post_init__(self) -> None:
        self.files, self.runs = {}, {}
        for i, path in enumerate(self.paths):
            name = path.name if NAME_RE.match(path.name) else f"run{i}.rrd"
            if name in self.files:
                name = f"{i}-{name}"
            segments = [Path(path)] if is_part(path) else run_segments(path) or [Path(path)]
            names = [name] + [f"{name.removesuffix('.rrd')}.part{n:03d}.rrd" for n in range(1, len(segments))]
            self.runs[name] = names
            self.files.update(zip(names, segments, strict=True))

    def path(self, name: str) -> Path | None:
        return self.files.get(name)

    def segment_names(self, name: str) -> list[str]:
        return self.runs.get(name, [name] if name in self.files else [])

    def default_names(self) -> list[str]:
        return list(self.runs)

    def is_live(self, _path: Path) -> bool:
        return False


@dataclass
class RunsFolder:
    """The console's runs folder: every run in runs/ by name; `live()` lists the runs still being recorded (the
    current one first): of those, the newest segment is the one still growing."""

    runs_dir: Path
    live: Callable[[], list[Path]] = list

    def path(self, name: str) -> Path | None:
        if not NAME_RE.match(name):
            return None
        path = Path(self.runs_dir) / name
        return path if path.is_file() else None

    def segment_names(self, name: str) -> list[str]:
        path = self.path(name)
        if path is None:
            return []
        return [name] if is_part(path) else [p.name for p in run_segments(path)]

    def default_names(self) -> list[str]:
        live = self.live()
        if live:
            return [Path(live[0]).name]
        runs = list_runs(self.runs_dir)
        return [runs[0].name] if runs else []

    def is_live(self, path: Path) -> bool:
        resolved = Path(path).resolve()
        run = run_of(resolved)
        if not any(Path(p).resolve() == run for p in self.live()):
            return False
        segments = run_segments(run)
        return bool(segments) and segments[-1] == resolved


# ------------------------------------------------------------------------------------------ the server
class ReviewWebServer:
    """The browser side of reviewing: the viewer's files from the Rerun child, the recordings from `source`."""

    def __init__(self, source, *, host: str = "127.0.0.1", port: int = 0, passcode: str | None = None,
                 port_search: int = 0) -> None:
        self.source = source
        self.host = host
        self.requested_port = int(port)
        self.port_search = int(port_search)  # try this many ports above `port` when it is taken
        self.passcode = passcode
        self.key = secrets.token_urlsafe(24)  # the cookie's value; console links carry it (unlocked browsers only)
        self.child = RerunWebViewerProcess()
        self.httpd: ThreadingHTTPServer | None = None
        self.port: int | None = None
        self.closing = threading.Event()
        self.bytes_sent: Counter = Counter()  # recording name -> bytes sent to browsers (status, tests)
        self._thread: threading.Thread | None = None

    # --- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> int:
        """Start the Rerun child and the web server; returns the port (OSError when either cannot start)."""
        self.child.start()
        try:
            self.httpd = self._bind()
        except OSError:
            self.child.stop()
            raise
        self.httpd.review = self  # type: ignore[attr-defined]
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="review-web", daemon=True)
        self._thread.start()
        return self.port

    def _bind(self) -> ThreadingHTTPServer:
        last: OSError | None = None
        for offset in range(self.port_search + 1):
            port = self.requested_port + offset if self.requested_port else 0
            try:
                server_class = _IPv6Server if ":" in self.host else _Server
                return server_class((self.host, port), ReviewRequestHandler)
            except OSError as error:
                last = error
                if not self.requested_port:
                    break
        raise OSError(f"cannot listen on {self.host}:{self.requested_port}: {last.strerror if last else '?'}")

    def close(self) -> None:
        """Stop serving (open downloads end), end the Rerun child."""
        self.closing.set()
        if self.httpd is not None:
            with contextlib.suppress(Exception):
                self.httpd.shutdown()
            with contextlib.suppress(Exception):
                self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.child.stop()

    # --- addresses ---------------------------------------------------------------------------------
    def base_url(self, host: str | None = None) -> str:
        """http://HOST:PORT for a browser on this machine (a wildcard address is shown as 127.0.0.1)."""
        host = host or self.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    def view_path(self, name: str | None = None, *, with_key: bool = False) -> str:
        """The path that opens `name` (None: the default recordings) in the viewer; `with_key` lets a browser
        past the passcode (only for browsers that entered it, e.g. unlocked console pages)."""
        path = "/view/" + (urllib.parse.quote(name) if name else "")
        if with_key and self.passcode is not None:
            path += "?key=" + urllib.parse.quote(self.key)
        return path

    # --- rules ----------------------------------------------------------------------------------------
    @property
    def cookie_name(self) -> str:
        return f"splineformer_review_{self.port}"  # cookies ignore ports: one per server on this host

    def key_ok(self, typed: str | None) -> bool:
        return typed is not None and hmac.compare_digest(str(typed).encode(), self.key.encode())

    def recording_path(self, name: str) -> str:
        """/rrd/NAME, with the token the viewer needs to fetch it when there is a passcode (Rerun's web viewer
        fetches recordings without cookies); the token opens this one recording only."""
        path = "/rrd/" + urllib.parse.quote(name)
        return path if self.passcode is None else f"{path}?t={self._recording_token(name)}"

    def _recording_token(self, name: str) -> str:
        return hmac.new(self.key.encode(), name.encode(), hashlib.sha256).hexdigest()[:32]

    def recording_token_ok(self, name: str, typed: str | None) -> bool:
        return self.passcode is None or (
            typed is not None and hmac.compare_digest(str(typed).encode(), self._recording_token(name).encode()))

    def passcode_ok(self, typed: str) -> bool:
        if self.passcode is not None and hmac.compare_digest(str(typed).encode(), self.passcode.encode()):
            return True
        time.sleep(WRONG_PASSCODE_DELAY_S)
        return False


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def server_bind(self) -> None:
        socketserver.TCPServer.server_bind(self)  # HTTPServer's would look the host's name up (slow offline)
        self.server_name, self.server_port = str(self.server_address[0]), int(self.server_address[1])


class _IPv6Server(_Server):
    address_family = socket.AF_INET6

