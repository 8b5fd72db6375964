"""Recordings in Rerun's web viewer, served to a browser: `splineformer review RUN.rrd --web` and the console's
"Past runs" links.

    browser --HTTP--> ReviewWebServer (this process; the console's host, e.g. 127.0.0.1)
                        /                   the viewer's page, re_viewer.js, re_viewer_bg.wasm ... : proxied
                                            from a `rerun --serve-web` child bound to 127.0.0.1 (the web viewer
                                            from the rerun-sdk wheel, nothing downloaded)
                        /view/NAME          opens NAME in the viewer (a redirect to /?url=.../rrd/NAME)
                        /rrd/NAME           the .rrd file itself; the run still being recorded is sent as it grows
                                            (the response stays open and follows the file until it is closed), so
                                            the viewer shows the run in progress live
                        /unlock             the passcode form (only with a passcode)

Everything comes from one origin, so one cookie guards it: with a passcode every request needs the cookie that
the unlock form (or a console link carrying the server's key, shown only to unlocked browsers) sets, except the
recording itself, which Rerun's viewer fetches without cookies: its /rrd/ URL (made by /view/ for a browser with
the cookie) carries a token that opens that one file. Without a passcode the server is on loopback and answers
only requests addressed to a loopback name. The viewer page gets a Content-Security-Policy that keeps it on this
server (Rerun's page otherwise asks the internet for fonts, a release check and usage statistics). The child is
ended with the server, and gets SIGTERM if this process dies first.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import hmac
import html
import http.client
import ipaddress
import os
import re
import secrets
import shutil
import signal
import socket
import socketserver
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from console.ports import free_local_port

WRONG_PASSCODE_DELAY_S = 0.5  # as the console's (console/sessions.py): slows guessing down
FOLLOW_POLL_S = 0.25  # how often a growing recording is checked for new bytes
FOLLOW_QUIET_S = 1.0  # a closed run's last bytes: sent once it stopped growing this long
CHILD_START_S = 20.0
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*\.rrd$")  # what /view/ and /rrd/ accept as a recording name
HOST_RE = re.compile(r"^[A-Za-z0-9.\-]+(:\d+)?$|^\[[0-9A-Fa-f:.]+\](:\d+)?$")
VIEWER_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
              "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
              "connect-src 'self'; worker-src 'self' blob:; media-src 'self' blob:")
PROXIED_HEADERS = ("content-type", "content-length", "rerun-final-length", "cache-control", "etag", "last-modified")


# ---------------------------------------------------------------------------------------- what is served
@dataclass
class RecordingFiles:
    """Recordings named on the command line (`review A.rrd B.rrd --web`): served by file name."""

    paths: list[Path]
    files: dict[str, Path] = field(init=False)

    def __post_init__(self) -> None:
        self.files = {}
        for i, path in enumerate(self.paths):
            name = path.name if NAME_RE.match(path.name) else f"run{i}.rrd"
            if name in self.files:
                name = f"{i}-{name}"
            self.files[name] = Path(path)

    def path(self, name: str) -> Path | None:
        return self.files.get(name)

    def default_names(self) -> list[str]:
        return list(self.files)

    def is_live(self, _path: Path) -> bool:
        return False


@dataclass
class RunsFolder:
    """The console's runs folder: every runs/*.rrd by name; `live()` lists the recordings still being written
    (the current one first)."""

    runs_dir: Path
    live: Callable[[], list[Path]] = list

    def path(self, name: str) -> Path | None:
        if not NAME_RE.match(name):
            return None
        path = Path(self.runs_dir) / name
        return path if path.is_file() else None

    def default_names(self) -> list[str]:
        live = self.live()
        if live:
            return [Path(live[0]).name]
        runs = Path(self.runs_dir)
        files = sorted(runs.glob("*.rrd"), key=lambda p: p.stat().st_mtime) if runs.is_dir() else []
        return [files[-1].name] if files else []

    def is_live(self, path: Path) -> bool:
        resolved = Path(path).resolve()
        return any(Path(p).resolve() == resolved for p in self.live())


# ------------------------------------------------------------------------------------ the Rerun child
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


# --------------------------------------------------------------------------------------- the HTTP side
def _literal_loopback(hostname: str) -> bool:
    """`hostname` as the browser typed it names this machine (no name lookup: a rebound DNS name is refused)."""
    if hostname == "localhost":
        return True
    with contextlib.suppress(ValueError):
        return ipaddress.ip_address(hostname.strip("[]")).is_loopback
    return False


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
                return server_class((self.host, port), _Handler)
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


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 120  # seconds a socket read or write may wait (an idle kept-alive connection, a stalled browser)

    def version_string(self) -> str:
        return "splineformer-review"

    @property
    def review(self) -> ReviewWebServer:
        return self.server.review  # type: ignore[attr-defined]

    def log_message(self, format, *args) -> None:  # noqa: A002 - quiet: the console prints its own lines
        pass

    # --- routing --------------------------------------------------------------------------------------
    def do_HEAD(self) -> None:  # noqa: N802
        self.do_GET(head=True)

    def do_GET(self, head: bool = False) -> None:  # noqa: N802
        url = urllib.parse.urlsplit(self.path)
        query = urllib.parse.parse_qs(url.query)
        if not self._host_ok():
            return self._plain(421, "this server answers to 127.0.0.1 / localhost only")
        if url.path == "/unlock":
            return self._unlock_form(query.get("next", ["/view/"])[0])
        authorized = self._cookie_ok()
        set_cookie = False
        if not authorized and url.path.startswith("/view/") and self.review.key_ok(query.get("key", [None])[0]):
            authorized = set_cookie = True  # a console link: the browser already entered the passcode there
        if not authorized and url.path.startswith("/rrd/"):
            # The viewer fetches the file without cookies: its URL carries a token good for that file only.
            name = urllib.parse.unquote(url.path[len("/rrd/"):])
            authorized = self.review.recording_token_ok(name, query.get("t", [None])[0])
        if not authorized:
            if url.path == "/" or url.path.startswith("/view/"):
                target = url.path if url.path.startswith("/view/") else "/view/"
                return self._redirect("/unlock?next=" + urllib.parse.quote(target))
            return self._plain(403, "locked: enter the passcode first (open /unlock)")
        if url.path.startswith("/view/"):
            return self._view(urllib.parse.unquote(url.path[len("/view/"):]), set_cookie)
        if url.path.startswith("/rrd/"):
            return self._recording(urllib.parse.unquote(url.path[len("/rrd/"):]), head)
        if url.path == "/" and not url.query:
            return self._redirect("/view/")
        return self._proxy(head)

    def do_POST(self) -> None:  # noqa: N802
        url = urllib.parse.urlsplit(self.path)
        if not self._host_ok():
            return self._plain(421, "this server answers to 127.0.0.1 / localhost only")
        if url.path != "/unlock" or self.review.passcode is None:
            return self._plain(404, "not found")
        length = min(int(self.headers.get("Content-Length") or 0), 4096)
        form = urllib.parse.parse_qs(self.rfile.read(length).decode(errors="replace"))
        target = form.get("next", ["/view/"])[0]
        if not target.startswith("/view/"):
            target = "/view/"
        if self.review.passcode_ok(form.get("passcode", [""])[0]):
            return self._redirect(target, set_cookie=True)
        return self._unlock_form(target, wrong=True)

    # --- checks ------------------------------------------------------------------------------------------
    def _host_ok(self) -> bool:
        """Without a passcode the server is on loopback: only a browser that typed a loopback address gets in
        (a web page whose own name was rebound to 127.0.0.1 does not)."""
        if self.review.passcode is not None:
            return True
        host = self.headers.get("Host", "")
        hostname = urllib.parse.urlsplit(f"//{host}").hostname or ""
        return _literal_loopback(hostname)

    def _cookie_ok(self) -> bool:
        if self.review.passcode is None:
            return True
        for part in (self.headers.get("Cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == self.review.cookie_name and self.review.key_ok(value):
                return True
        return False

    def _origin(self) -> str:
        host = self.headers.get("Host") or f"127.0.0.1:{self.review.port}"
        if not HOST_RE.match(host):
            host = f"127.0.0.1:{self.review.port}"
        return f"http://{host}"

    # --- answers -----------------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _plain(self, status: int, text: str) -> None:
        self._send(status, (text + "\n").encode(), "text/plain; charset=utf-8")

    def _cookie_header(self) -> str:
        return f"{self.review.cookie_name}={self.review.key}; Path=/; HttpOnly; SameSite=Strict"

    def _redirect(self, location: str, set_cookie: bool = False) -> None:
        headers = {"Location": location}
        if set_cookie:
            headers["Set-Cookie"] = self._cookie_header()
        self._send(303, b"", "text/plain", headers)

    def _unlock_form(self, target: str, wrong: bool = False) -> None:
        if self.review.passcode is None:
            return self._redirect(target if target.startswith("/view/") else "/view/")
        note = "<p style='color:#e03131'><b>Wrong passcode.</b></p>" if wrong else ""
        page = (
            "<!doctype html><html><head><meta charset='utf-8'><title>SplineFormer review: locked</title></head>"
            "<body style='font-family:sans-serif;background:#141414;color:#ddd;padding:2em'>"
            "<h3>SplineFormer review</h3><p>Enter the passcode to open the recordings.</p>" + note +
            "<form method='post' action='/unlock'>"
            f"<input type='hidden' name='next' value='{html.escape(target, quote=True)}'>"
            "<input type='password' name='passcode' autofocus aria-label='Passcode'> "
            "<button type='submit'>Unlock</button></form></body></html>"
        )
        self._send(401 if wrong else 200, page.encode(), "text/html; charset=utf-8")

    def _view(self, name: str, set_cookie: bool) -> None:
        names = [name] if name else self.review.source.default_names()
        if not names:
            return self._plain(404, "no recording yet")
        if any(self.review.source.path(n) is None for n in names):
            return self._plain(404, f"{name}: no such recording")
        origin = self._origin()
        query = [("url", f"{origin}{self.review.recording_path(n)}") for n in names]
        query += [("persist", "0"), ("hide_welcome_screen", "1")]  # open with the recording's own layout
        self._redirect("/?" + urllib.parse.urlencode(query), set_cookie=set_cookie)

    def _recording(self, name: str, head: bool) -> None:
        path = self.review.source.path(name)
        if path is None:
            return self._plain(404, f"{name}: no such recording")
        live = self.review.source.is_live(path)
        try:
            file = path.open("rb")
        except OSError as error:
            return self._plain(404, f"{name}: {error.strerror}")
        with file:
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Cache-Control", "no-store")
            if not live:
                size = os.fstat(file.fileno()).st_size
                self.send_header("Content-Length", str(size))
                self.end_headers()
                if not head:
                    with contextlib.suppress(OSError):
                        self.wfile.flush()
                        self.review.bytes_sent[path.name] += self.connection.sendfile(file, 0, size)
                return
            self.send_header("Transfer-Encoding", "chunked")
            self.end_headers()
            if head:
                self.wfile.write(b"0\r\n\r\n")
                return
            with contextlib.suppress(OSError):
                self._follow(file, path)

    def _follow(self, file, path: Path) -> None:
        """Send the growing file as it grows, until it is no longer recorded and has stopped growing."""
        review = self.review
        quiet_since = None
        while True:
            data = file.read(1 << 20)
            if data:
                self.wfile.write(b"%x\r\n" % len(data) + data + b"\r\n")
                self.wfile.flush()
                review.bytes_sent[path.name] += len(data)
                quiet_since = None
                continue
            if review.closing.is_set():
                break
            if not review.source.is_live(path):
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > FOLLOW_QUIET_S:
                    break
            time.sleep(FOLLOW_POLL_S)
        self.wfile.write(b"0\r\n\r\n")
        self.wfile.flush()

    def _proxy(self, head: bool) -> None:
        """The viewer's own files, from the Rerun child on 127.0.0.1."""
        child = self.review.child
        if child.port is None or not child.alive():
            return self._plain(502, "the Rerun web viewer is not running")
        upstream = http.client.HTTPConnection("127.0.0.1", child.port, timeout=30)
        try:
            upstream.request("HEAD" if head else "GET", self.path, headers={"Accept": self.headers.get("Accept", "*/*")})
            response = upstream.getresponse()
            self.send_response(response.status)
            length = response.getheader("Content-Length")
            for name in PROXIED_HEADERS:
                value = response.getheader(name)
                if value is not None:
                    self.send_header(name, value)
            if (response.getheader("Content-Type") or "").startswith("text/html"):
                self.send_header("Content-Security-Policy", VIEWER_CSP)
            if length is None:
                self.send_header("Transfer-Encoding", "chunked")
            self.end_headers()
            if head:
                if length is None:
                    self.wfile.write(b"0\r\n\r\n")
                return
            while chunk := response.read1(1 << 16):
                self.wfile.write(chunk if length is not None else b"%x\r\n" % len(chunk) + chunk + b"\r\n")
            if length is None:
                self.wfile.write(b"0\r\n\r\n")
            self.wfile.flush()
        except OSError:
            self.close_connection = True
        finally:
            upstream.close()
