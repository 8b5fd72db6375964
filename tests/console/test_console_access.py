"""Who may reach the console: websocket origins, keepalive, TLS, the passcode's sources and limits, and commands
from a browser without control, all through a raw websocket client that speaks viser's protocol itself.

One console for the module (toy plant, model and policy in real worker processes; the real viser server): it
listens on loopback over TLS (a self-signed certificate made here with `openssl`), takes its passcode from a
file and allows one extra origin. The raw client sends what viser's page would send (GuiUpdateMessage for a
click or a typed value, GuiButtonHoldMessage while a button is held), so the server-side checks are exercised
without any button's `disabled` state in the way.
"""

from __future__ import annotations

import logging
import os
import socket
import ssl
import subprocess
import threading
import time

import msgspec
import pytest
import viser
import websockets
import websockets.sync.client
from console_standins import TOY_FACTORIES, wait_for

from console.app import ConsoleApp, ConsoleConfig
from console.cli import main as cli_main
from console.modes import Mode
from console.passcode_guard import PasscodeGuard
from console.passcode_source import PASSCODE_ENV, resolve_passcode
from console.viser_wire import ViserWireClient
from console.web_access import DROP_AFTER_S, PING_INTERVAL_S, AccessPolicy, normalise_origin, tls_context

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection:UserWarning")

PASSCODE = "open-sesame"
EXTRA_ORIGIN = "https://console.example:8443"  # --allow-origin (e.g. a reverse proxy's address)
# Small limits so the lockout happens within a test; the defaults are in console/passcode_guard.py.
DELAY_S, PER_CLIENT, TOTAL, LOCKOUT_S = 0.2, 3, 6, 2.0


# ------------------------------------------------------------------------------------------ raw client
CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, -3.0), "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, -1.0, 0.0)}  # what viser's page sends first


def client_frame(payload: bytes) -> bytes:
    """One masked binary websocket frame, as a client sends it (RFC 6455 section 5.2)."""
    mask = os.urandom(4)
    size = len(payload)
    length = bytes([0x80 | size]) if size < 126 else bytes([0x80 | 126]) + size.to_bytes(2, "big")
    return bytes([0x82]) + length + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


class RawClient(ViserWireClient):
    """console.viser_wire's client on the test console (over TLS unless told otherwise), with the passcode box."""

    def __init__(self, port: int, origin: str | None, tls: ssl.SSLContext | None, scheme: str = "wss") -> None:
        url, context = f"{scheme}://127.0.0.1:{port}", tls if scheme == "wss" else None
        try:
            super().__init__(url, origin=origin, ssl_context=context, open_timeout_s=20.0)
        except websockets.exceptions.InvalidMessage:
            # Under load the server now and then closes a TLS upgrade before answering (about 1 in 100 in this
            # module on the loaded 2-core machine, never refused, never seen outside pytest); viser's page
            # reconnects by itself, so this client tries once more as the page would.
            super().__init__(url, origin=origin, ssl_context=context, open_timeout_s=20.0)

    def try_passcode(self, typed: str) -> None:
        self.set_value("Passcode", typed)
        self.click("Unlock")


# ------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tls_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-days", "2", "-subj", "/CN=localhost", "-keyout", str(key), "-out", str(cert),
                    "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"], check=True, capture_output=True)
    return cert, key


@pytest.fixture(scope="module")
def trust(tls_files):
    return ssl.create_default_context(cafile=str(tls_files[0]))


@pytest.fixture(scope="module")
def console(tmp_path_factory, tls_files):
    folder = tmp_path_factory.mktemp("access")
    (folder / "passcode").write_text(f"  {PASSCODE}  \nsecond line ignored\n")
    passcode, source, warning = resolve_passcode(None, folder / "passcode", {})
    assert (source, warning) == ("file", None)
    app = ConsoleApp(ConsoleConfig(http_port=0, passcode=passcode, allow_origins=(EXTRA_ORIGIN,),
                                   certfile=str(tls_files[0]), keyfile=str(tls_files[1]), runs_dir=folder / "runs",
                                   record=False, control_factories=TOY_FACTORIES))
    app.start()
    assert app.wait_ready(60)
    yield app
    app.close()


@pytest.fixture(autouse=True)
def fresh_guard(request):
    """Each test starts with no failed attempts (and the small limits above)."""
    if "console" in request.fixturenames:
        app = request.getfixturevalue("console")
        app.browsers.guard = PasscodeGuard(PASSCODE, failure_delay_s=DELAY_S, max_failures_per_client=PER_CLIENT,
                                           max_failures_total=TOTAL, lockout_s=LOCKOUT_S, warn=app._warn)
    yield


@pytest.fixture
def clients(console, trust):
    """open(origin=own) -> (RawClient, its ClientSession once its page is built); all closed after the test."""
    opened = []

    def open_client(origin: str | None = "own"):
        before = set(console.browsers.sessions)
        client = RawClient(console.port, f"https://127.0.0.1:{console.port}" if origin == "own" else origin, trust)
        opened.append(client)
        wait_for(lambda: set(console.browsers.sessions) - before, 20, "the console to see the new browser")
        session = console.browsers.sessions[max(set(console.browsers.sessions) - before)]
        wait_for(lambda: session.widgets is not None, 20, "the browser's page to be built")
        client.uuid("Advance", timeout_s=20.0)  # the page has arrived (its callbacks are connected by now)
        return client, session

    yield open_client
    for client in opened:
        client.close()
    wait_for(lambda: not console.browsers.sessions, 10, "the raw clients to be gone")


def refused_upgrade(port: int, origin: str | None, trust) -> int | str:
    """The HTTP status a websocket upgrade with this Origin gets (101 when it opened).

    websockets aborts the TCP connection right after a refusal's response; over TLS the client then loses the
    403 now and then (2 in 40 here) and sees the connection closed instead: "closed"."""
    try:
        RawClient(port, origin, trust).close()
        return 101
    except websockets.exceptions.InvalidStatus as error:
        return error.response.status_code
    except (websockets.exceptions.InvalidMessage, websockets.exceptions.ConnectionClosedError):
        return "closed"


def refused(status) -> bool:
    return status in (403, "closed")


# -------------------------------------------------------------------------------------------- origins
def test_websocket_from_another_origin_is_refused_with_403_and_logged(console, trust, caplog):
    caplog.set_level(logging.WARNING, logger="console.web_access")
    before = len(console.access.refused)
    for origin in ("http://evil.example", f"https://evil.example:{console.port}",  # the second: DNS rebinding
                   f"http://127.0.0.1:{console.port}",  # not over TLS
                   f"https://127.0.0.1:{console.port + 1}", "https://console.example:8444"):
        assert refused(refused_upgrade(console.port, origin, trust)), origin
    assert len(console.access.refused) == before + 5 and all("(403)" in r for r in console.access.refused[before:])
    assert any("evil.example" in r.getMessage() and "403" in r.getMessage() for r in caplog.records)
    assert any("websocket refused" in text and "evil.example" in text for _, text in console.warnings)
    assert not console.browsers.sessions  # none of them reached viser's handler


def test_own_origin_localhost_allowed_origin_and_no_origin_on_loopback_are_accepted(console, trust):
    for origin in (f"https://127.0.0.1:{console.port}", f"https://localhost:{console.port}", EXTRA_ORIGIN,
                   EXTRA_ORIGIN.upper(), None):
        assert refused_upgrade(console.port, origin, trust) == 101, origin


def test_the_live_connection_pings_every_quarter_second(console, clients):
    _client, session = clients()
    connection = console.server._websock_server._live_connections[session.client.client_id]
    assert (connection.ping_interval, connection.ping_timeout) == (PING_INTERVAL_S, DROP_AFTER_S) == (0.25, 2.0)
    assert console.access.served[-1]["ssl"] and console.access.served[-1]["ping_interval"] == PING_INTERVAL_S


def test_a_browser_that_stops_answering_pings_is_disconnected(console, trust):
    """A socket that completes the upgrade, then never reads again: websockets closes it after the ping
    timeout and viser's disconnect callback forgets the browser."""
    raw = trust.wrap_socket(socket.create_connection(("127.0.0.1", console.port), timeout=10),
                            server_hostname="127.0.0.1")
    raw.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{console.port}\r\nUpgrade: websocket\r\n"
                 "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: viser-v{viser.__version__}\r\n"
                 f"Origin: https://127.0.0.1:{console.port}\r\n\r\n").encode())
    assert raw.recv(12).startswith(b"HTTP/1.1 101")
    raw.sendall(client_frame(msgspec.msgpack.encode(CAMERA)))  # now viser counts it as a connected browser
    try:
        wait_for(lambda: console.browsers.sessions, 10, "the silent browser to connect")
        opened = time.monotonic()
        wait_for(lambda: not console.browsers.sessions, 10, "the silent browser to be dropped")
        assert time.monotonic() - opened < DROP_AFTER_S + 1.5  # ping timeout + close timeout, not the ~40 s of the defaults
    finally:
        raw.close()


def test_plain_websocket_to_the_tls_console_fails(console):
    with pytest.raises((OSError, websockets.exceptions.InvalidHandshake, EOFError)):
        RawClient(console.port, f"http://127.0.0.1:{console.port}", None, scheme="ws").close()


def test_origin_rule_without_tls_and_off_loopback():
    loopback = AccessPolicy("127.0.0.1")
    assert loopback.refusal("http://localhost:8080", ("127.0.0.1", 8080)) is None
    assert loopback.refusal("http://[::1]:8080", ("::1", 8080)) is None
    assert loopback.refusal(None, ("127.0.0.1", 8080)) is None
    assert "not this console's origin" in loopback.refusal("http://localhost:8081", ("127.0.0.1", 8080))
    everywhere = AccessPolicy("0.0.0.0", ("http://proxy.example",))
    assert everywhere.refusal("http://10.1.2.3:8080", ("10.1.2.3", 8080)) is None  # the address it came in on
    assert everywhere.refusal("http://10.1.2.4:8080", ("10.1.2.3", 8080)) is not None
    assert everywhere.refusal("http://proxy.example:80", ("10.1.2.3", 8080)) is None
    assert "no Origin header" in everywhere.refusal(None, ("10.1.2.3", 8080))
    assert normalise_origin("HTTPS://Console.Example") == "https://console.example:443"
    with pytest.raises(ValueError, match="not an origin"):
        normalise_origin("console.example:80")
    with pytest.raises(ValueError, match="--allow-origin"):
        ConsoleConfig(allow_origins=("https://x.example/path",))


def test_tls_files_are_both_or_neither_and_named_when_unreadable(tmp_path, tls_files):
    assert tls_context(None, None) is None
    assert tls_context(*tls_files) is not None
    with pytest.raises(ValueError, match="give both or neither"):
        ConsoleConfig(certfile=str(tls_files[0]))
    with pytest.raises(ValueError, match=r"--keyfile .*missing-key\.pem: cannot be read"):
        ConsoleConfig(certfile=str(tls_files[0]), keyfile=str(tmp_path / "missing-key.pem"))
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(ValueError, match="junk.pem.*not a usable certificate"):
        tls_context(tmp_path / "junk.pem", tls_files[1])


# ------------------------------------------------------------------------------------------ passcode
def test_passcode_guessed_in_parallel_is_serialised_then_locked_out_for_everyone(console, clients, caplog):
    caplog.set_level(logging.WARNING, logger="console.passcode_guard")
    guard = console.browsers.guard
    guessers = [clients(origin="own") for _ in range(4)]
    clicks = []

    def guess(client, index):
        n = 0
        while guard.locked_until_s <= time.monotonic() and n < 200:  # until the lockout, as fast as it can
            client.try_passcode(f"guess-{index}-{n}")
            n += 1
            time.sleep(0.02)
        clicks.append(n)

    threads = [threading.Thread(target=guess, args=(client, i)) for i, (client, _) in enumerate(guessers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    wait_for(lambda: guard.checked + guard.refused_unchecked == sum(clicks), 10, "every attempt to be answered")
    assert guard.checked == TOTAL  # every other attempt was refused unchecked (too soon, or locked)
    assert guard.refused_unchecked > guard.checked
    assert not any(s.authenticated for s in console.browsers.all())
    failures = [r.created for r in caplog.records if r.getMessage().startswith("wrong passcode from")]
    assert len(failures) == TOTAL
    assert min(b - a for a, b in zip(failures, failures[1:], strict=False)) >= DELAY_S - 0.01  # one check per delay at most
    assert any("unlocking locked for everyone" in text for _, text in console.warnings)
    # The right passcode is refused while the lockout lasts, from a browser that never guessed ...
    client, session = clients()
    client.try_passcode(PASSCODE)
    wait_for(lambda: "locked for" in session.widgets.unlock_note.content, 10, "the lockout to be shown")
    assert not session.authenticated and guard.checked == TOTAL
    # ... and accepted once it is over.
    wait_for(lambda: guard.locked_until_s < time.monotonic(), LOCKOUT_S + 5, "the lockout to end")
    client.try_passcode(PASSCODE)
    wait_for(lambda: session.authenticated, 10, "the right passcode to unlock after the lockout")


def test_a_browser_with_too_many_wrong_passcodes_gets_nothing_more(console, clients):
    client, session = clients()
    for n in range(PER_CLIENT):
        client.try_passcode(f"wrong-{n}")
        wait_for(lambda n=n: console.browsers.guard.failures(session.client.client_id) == n + 1, 10, "the failure")
        time.sleep(DELAY_S + 0.05)
    assert any("locked out after 3 wrong passcodes" in text for _, text in console.warnings)
    client.try_passcode(PASSCODE)
    wait_for(lambda: "locked out" in session.widgets.unlock_note.content, 10, "the browser told it is locked out")
    assert not session.authenticated
    other, other_session = clients()  # another browser is not locked out by this one
    other.try_passcode(PASSCODE)
    wait_for(lambda: other_session.authenticated, 10, "another browser to unlock")


def test_passcode_sources_and_their_precedence(tmp_path, capsys):
    path = tmp_path / "passcode"
    path.write_text("from-file\n")
    env = {PASSCODE_ENV: "from-env"}
    assert resolve_passcode(None, path, env)[:2] == ("from-file", "file")
    assert resolve_passcode(None, None, env) == ("from-env", "environment", None)
    assert resolve_passcode(None, None, {PASSCODE_ENV: "  "}) == (None, "none", None)
    passcode, source, warning = resolve_passcode("typed", None, env)
    assert (passcode, source) == ("typed", "command line") and "visible" in warning and "ps" in warning
    with pytest.raises(ValueError, match="not both"):
        resolve_passcode("typed", path, env)
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match=r"--passcode-file .*empty: its first line is empty"):
        resolve_passcode(None, tmp_path / "empty", {})
    # Through the command line (the console then stops at its absent capture device, before anything starts).
    assert cli_main(["console", "--passcode-file", str(tmp_path / "missing"), "--no-record"]) == 2
    assert "--passcode-file" in (err := capsys.readouterr().err) and "missing: file not found" in err
    assert cli_main(["console", "--passcode", "typed-here", "--source", "capture:99", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "--passcode is visible" in err and "capture device 99" in err


def test_passcode_from_the_environment_satisfies_the_listen_rule(monkeypatch, tmp_path, capsys):
    """A non-loopback --host needs a passcode: SPLINEFORMER_PASSCODE is one (the console then gets as far as
    its absent capture device, which stops it before anything starts)."""
    args = ["console", "--host", "0.0.0.0", "--source", "capture:99", "--no-record", "--runs-dir", str(tmp_path)]
    monkeypatch.delenv(PASSCODE_ENV, raising=False)
    assert cli_main(args) == 2
    assert "--passcode is required" in capsys.readouterr().err
    monkeypatch.setenv(PASSCODE_ENV, "env-secret")
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert "--passcode is required" not in err and "capture device 99" in err and "visible" not in err


# ------------------------------------------------------------------------------------ view-only commands
def test_commands_from_a_browser_without_control_are_refused_and_logged(console, clients, caplog):
    """The controlling raw client's clicks work (the messages are right); the same messages from a watching
    one, and STOP from a locked one, change nothing and are logged."""
    caplog.set_level(logging.WARNING, logger="console.sessions")
    operator, operator_session = clients()
    operator.try_passcode(PASSCODE)
    wait_for(lambda: console.browsers.may_control(operator_session), 10, "the first unlocked browser to control")
    watcher, watcher_session = clients()
    watcher.try_passcode(PASSCODE)
    wait_for(lambda: watcher_session.authenticated, 10, "the second browser to unlock")
    stranger, stranger_session = clients()  # never unlocked

    operator.click("TELEOP")
    wait_for(lambda: console.modes.mode is Mode.TELEOP, 10, "TELEOP from the controlling browser")
    before = console.latest_status.advance_mm
    operator.hold_for("Advance", 0.6)
    wait_for(lambda: console.latest_status.advance_mm > before + 0.5, 10, "the controlling browser's jog")

    time.sleep(0.5)  # the operator's last jog has been applied
    position, target = console.latest_status.advance_mm, console.target
    applied = console.moves_applied["operator"]
    watcher.hold_for("Advance", 0.6)
    watcher.hold_for("Rotate CW", 0.3)
    for label in ("IDLE (hold still)", "AUTONOMOUS", "New episode (simulator)", "Reset stop"):
        watcher.click(label)
    watcher.set_value("Target", "LCCA")
    stranger.click("STOP")
    stranger.click("Take control")
    stranger.hold_for("Retract", 0.3)
    wait_for(lambda: {what for (cid, what) in console.browsers.refused_commands
                      if cid == stranger_session.client.client_id} >= {"STOP", "Take control", "jog"}, 10,
             "the locked browser's commands to be refused")
    wait_for(lambda: {what for (cid, what) in console.browsers.refused_commands
                      if cid == watcher_session.client.client_id} >= {"jog", "IDLE (hold still)", "AUTONOMOUS",
                                                                        "New episode (simulator)", "Reset stop",
                                                                        "Target"}, 10,
             "the watching browser's commands to be refused")
    time.sleep(0.5)  # anything that got through would have been applied by now
    assert console.modes.mode is Mode.TELEOP and not console.channels.stop_event.is_set()
    assert console.latest_status.advance_mm == pytest.approx(position, abs=1e-6)
    assert console.moves_applied["operator"] == applied
    assert console.target == target and console.browsers.controller_id == operator_session.client.client_id
    logged = " | ".join(r.getMessage() for r in caplog.records)
    watcher_name = f"browser {watcher_session.client.client_id}"
    assert f"refused 'jog' from {watcher_name}" in logged and "it holds no control" in logged
    assert f"refused 'STOP' from browser {stranger_session.client.client_id}" in logged
    assert "it is not unlocked" in logged
    assert any("refused 'AUTONOMOUS'" in text for _, text in console.warnings)
