"""How the review web server (console/review_web.py) answers each request: routing, the loopback-name and
passcode-cookie checks, the passcode form, /view/ redirects into the viewer, the recordings (the run in progress
followed as it grows, chunked) and the viewer's own files proxied from the Rerun child under a
Content-Security-Policy that keeps the page on this server."""

from __future__ import annotations

import contextlib
import html
import http.client
import ipaddress
import os
import re
import time
import urllib.parse
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from console.review_web import ReviewWebServer

FOLLOW_POLL_S = 0.25  # how often a growing recording is checked for new bytes
FOLLOW_QUIET_S = 1.0  # a closed run's last bytes: sent once it stopped growing this long
HOST_RE = re.compile(r"^[A-Za-z0-9.\-]+(:\d+)?$|^\[[0-9A-Fa-f:.]+\](:\d+)?$")
VIEWER_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
              "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
              "connect-src 'self'; worker-src 'self' blob:; media-src 'self' blob:")
PROXIED_HEADERS = ("content-type", "content-length", "rerun-final-length", "cache-control", "etag", "last-modified")


def _literal_loopback(hostname: str) -> bool:
    """`hostname` as the browser typed it names this machine (no name lookup: a rebound DNS name is refused)."""
    if hostname == "localhost":
        return True
    with contextlib.suppress(ValueError):
        return ipaddress.ip_address(hostname.strip("[]")).is_loopback
    return False


class ReviewRequestHandler(BaseHTTPRequestHandler):
    """One request to the review web server; `self.server.review` is the ReviewWebServer it belongs to."""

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
        runs = [name] if name else self.review.source.default_names()
        if not runs:
            return self._plain(404, "no recording yet")
        segments = [self.review.source.segment_names(run) for run in runs]
        names = [segment for run_segments in segments for segment in run_segments]
        if not all(segments) or any(self.review.source.path(n) is None for n in names):
            return self._plain(404, f"{name}: no such recording")
        origin = self._origin()  # one URL per segment file: the viewer merges a run's segments (one recording id)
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
