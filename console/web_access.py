"""Who may open the console's websocket (its own origin, `--allow-origin`), keepalive pings, optional TLS.

viser 1.1.1 accepts a websocket from any `Origin` and has no ping or TLS options. It opens its server by calling
`websockets.asyncio.server.serve(ws_handler, host, port, ..., process_request=viser_http_server)` from its own
thread while `viser.ViserServer(...)` is being constructed. `serving(policy)` replaces that function for the
duration of the construction only (under a lock), and only for viser's call, by one that adds:

- an Origin check before viser's own HTTP handler (which still serves the page): a websocket upgrade whose
  `Origin` is neither the console's own (scheme://host:port as served; on a loopback host also `localhost`,
  `127.0.0.1` and `[::1]`) nor one given with `--allow-origin` gets HTTP 403 and is logged. Without an `Origin`
  (a browser always sends one; scripts and tests need not) the upgrade is accepted only on a loopback host.
  The `Host` header is never trusted (a DNS-rebinding page controls it);
- keepalive pings every PING_INTERVAL_S; a pong PING_TIMEOUT_S late stops motion (console.liveness), one
  DROP_AFTER_S late closes the connection (websockets, and console.liveness for the controlling browser)
  (a peer that is gone is cut off CLOSE_TIMEOUT_S later, not after websockets' 10 s), and viser's disconnect
  callbacks run: about 2.8 s after a browser's network died (motion stopped after 0.5-0.75 s);
- `ssl=` the context from `--certfile/--keyfile` (then the page and the websocket are https/wss only).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import ssl
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

PING_INTERVAL_S = 0.25  # keepalive ping period on every browser websocket
PING_TIMEOUT_S = 0.5  # a pong later than this stops motion (console.liveness): the browser may be gone
DROP_AFTER_S = 2.0  # a pong later than this closes the connection: the browser is gone (a busy machine's browser
# can miss 0.5 s now and then, e.g. while it loads a second page; it then only stops motion and keeps its page)
CLOSE_TIMEOUT_S = 0.5  # a peer that does not answer the closing handshake (or TLS shutdown) is cut off after this
WILDCARD_HOSTS = ("", "0.0.0.0", "::")  # listening on every address: the origin may name any of them
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")

_patch_lock = threading.Lock()  # one patched construction at a time


def normalise_origin(origin: str) -> str:
    """`scheme://host:port` in lower case with the default port made explicit; ValueError if it is no origin."""
    parts = urlsplit(origin.strip())
    if parts.scheme.lower() not in ("http", "https") or not parts.hostname:
        raise ValueError(f"{origin!r} is not an origin (expected http://host:port or https://host:port)")
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username:
        raise ValueError(f"{origin!r} is not an origin: only scheme://host:port, no path, query or user")
    try:
        port = parts.port or (443 if parts.scheme.lower() == "https" else 80)
    except ValueError:
        raise ValueError(f"{origin!r} is not an origin: bad port") from None
    host = parts.hostname.lower()
    return f"{parts.scheme.lower()}://{f'[{host}]' if ':' in host else host}:{port}"


def tls_context(certfile: str | Path | None, keyfile: str | Path | None) -> ssl.SSLContext | None:
    """A server TLS context from PEM files (both or neither); ValueError naming the file that cannot be used."""
    if certfile is None and keyfile is None:
        return None
    if certfile is None or keyfile is None:
        raise ValueError("--certfile and --keyfile go together: give both or neither")
    for label, path in (("--certfile", certfile), ("--keyfile", keyfile)):
        try:
            Path(path).read_bytes()
        except OSError as error:
            raise ValueError(f"{label} {path}: cannot be read ({error.strerror or error})") from None
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(str(certfile), str(keyfile))
    except (ssl.SSLError, OSError) as error:
        raise ValueError(f"--certfile {certfile} / --keyfile {keyfile}: not a usable certificate and key "
                         f"({error})") from None
    return context


def _bare_ip(address: str) -> str:
    """An IPv4-mapped IPv6 address as plain IPv4; others unchanged."""
    with contextlib.suppress(ValueError):
        mapped = ipaddress.ip_address(address)
        if isinstance(mapped, ipaddress.IPv6Address) and mapped.ipv4_mapped is not None:
            return str(mapped.ipv4_mapped)
    return address


@dataclass
class AccessPolicy:
    """The rule for websocket upgrades, and the options viser's server is started with."""

    host: str  # the address the console listens on (--host)
    allowed_origins: tuple[str, ...] = ()  # --allow-origin, any form normalise_origin accepts
    ssl_context: ssl.SSLContext | None = None
    on_refused: Callable[[str], None] | None = None  # told every refusal (the console's warnings)
    refused: list[str] = field(default_factory=list)  # every refusal, newest last (tests, diagnostics)
    served: list[dict] = field(default_factory=list)  # the options each wrapped serve() call was given

    def __post_init__(self) -> None:
        self.allowed_origins = tuple(normalise_origin(o) for o in self.allowed_origins)
        from console.config import is_loopback

        self.loopback = is_loopback(self.host)

    @property
    def scheme(self) -> str:
        return "https" if self.ssl_context is not None else "http"

    def own_hosts(self, local_ip: str | None) -> set[str]:
        """The host names a browser may have typed to reach this console (lower case, IPv6 without brackets)."""
        hosts = {self.host.strip("[]").lower()} - set(WILDCARD_HOSTS)
        if self.host in WILDCARD_HOSTS and local_ip:
            hosts.add(_bare_ip(local_ip).lower())  # the address this connection came in on
        if self.loopback:
            hosts.update(LOOPBACK_NAMES)
        return hosts

    def refusal(self, origin: str | None, local_address) -> str | None:
        """Why a websocket upgrade with this `Origin` header may not open (None: it may)."""
        if origin is None or origin == "":
            if self.loopback:
                return None
            return "no Origin header (only accepted when the console listens on a loopback address)"
        try:
            wanted = normalise_origin(origin)
        except ValueError:
            return f"Origin {origin!r} is not a valid origin"
        if wanted in self.allowed_origins:
            return None
        local_ip, local_port = (local_address[0], local_address[1]) if local_address else (None, None)
        parts = urlsplit(wanted)
        if parts.scheme == self.scheme and parts.port == local_port and parts.hostname in self.own_hosts(local_ip):
            return None
        return f"Origin {origin} is not this console's origin nor allowed with --allow-origin"

    def wrap_process_request(self, inner):
        """viser's HTTP handler behind the Origin check of websocket upgrades."""

        def process_request(connection, request):
            if "websocket" in request.headers.get("Upgrade", "").lower():
                why = self.refusal(request.headers.get("Origin"), connection.local_address)
                if why is not None:
                    peer = connection.remote_address
                    text = f"websocket refused (403) from {peer[0] if peer else 'unknown'}: {why}"
                    log.warning(text)
                    self.refused.append(text)
                    if self.on_refused is not None:
                        with contextlib.suppress(Exception):
                            self.on_refused(text)
                    return connection.respond(HTTPStatus.FORBIDDEN, "Forbidden: origin not allowed\n")
            return None if inner is None else inner(connection, request)

        return process_request


def _is_viser_call(handler) -> bool:
    """Whether this serve() call is viser's (its handler is the ws_handler inside WebsockServer's worker)."""
    return "WebsockServer._background_worker" in getattr(handler, "__qualname__", "")


@contextlib.contextmanager
def serving(policy: AccessPolicy) -> Iterator[AccessPolicy]:
    """Construct viser's server inside this block: its websocket server gets the policy's options.

    Raises RuntimeError after the block when viser opened no server through the patched function (the Origin
    check would then not apply: refuse to run rather than run open)."""
    import websockets.asyncio.server as ws_server

    with _patch_lock:
        original = ws_server.serve
        calls_before = len(policy.served)

        def serve(handler, host=None, port=None, **kwargs):
            if not _is_viser_call(handler):
                return original(handler, host, port, **kwargs)
            kwargs["process_request"] = policy.wrap_process_request(kwargs.get("process_request"))
            kwargs["ping_interval"] = PING_INTERVAL_S
            kwargs["ping_timeout"] = DROP_AFTER_S
            kwargs["close_timeout"] = CLOSE_TIMEOUT_S  # else a dead peer's disconnect waits 10 s (websockets' default)
            if policy.ssl_context is not None:
                kwargs["ssl"] = policy.ssl_context
            policy.served.append({"host": host, "port": port, "ping_interval": PING_INTERVAL_S,
                                  "ping_timeout": DROP_AFTER_S, "close_timeout": CLOSE_TIMEOUT_S, "ssl": policy.ssl_context is not None})
            return original(handler, host, port, **kwargs)

        ws_server.serve = serve
        try:
            yield policy
        finally:
            ws_server.serve = original
        if len(policy.served) == calls_before:
            raise RuntimeError("viser did not open its server through websockets.asyncio.server.serve: "
                               "the websocket Origin check cannot be applied (viser version changed?)")
