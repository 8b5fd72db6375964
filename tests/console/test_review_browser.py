"""Rerun's web viewer in a real headless Chromium (Debian chromium + Playwright): from `splineformer review
--web` (a real process, stopped with Ctrl-C) and from the console's Past-runs link (the run in progress, live).
Both are bound to loopback: every listening socket of the review process and its Rerun child is on 127.0.0.1,
and the machine's other address refuses the connection.

The viewer draws with WebGL; headless Chromium gets it from SwiftShader (software), hence its flags below.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("playwright.sync_api")

from console_standins import TOY_FACTORIES, wait_for  # noqa: E402
from test_review_web import _recording  # noqa: E402

from console.app import ConsoleApp, ConsoleConfig  # noqa: E402
from console.ports import free_local_port  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Queued a GuiUpdateMessage on a closed connection")

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist"]
SPLINEFORMER = Path(sys.executable).with_name("splineformer")
SHOTS = Path(os.environ.get("CONSOLE_SCREENSHOTS", tempfile.gettempdir())) / "console-screenshots"
VIEWER_LOAD_S = 240  # the 43 MB viewer compiles in software on a loaded two-core machine

if not Path(CHROMIUM).exists():
    pytest.skip("Debian chromium is not installed at /usr/bin/chromium", allow_module_level=True)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                       headless=True, viewport={"width": 1600, "height": 900})
        context.set_default_timeout(VIEWER_LOAD_S * 1000)  # the viewer's page is slow to answer while it compiles
        yield context
        with contextlib.suppress(Exception):
            context.close()
    shutil.rmtree(profile, ignore_errors=True)


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


def listening_addresses(pids: list[int]) -> set[tuple[str, int]]:
    """(address, port) of every listening TCP socket the processes `pids` hold (from /proc)."""
    inodes = set()
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[len("socket:["):-1])
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A" or fields[9] not in inodes:  # 0A: LISTEN
                continue
            address, port = fields[1].split(":")
            raw = bytes.fromhex(address)
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # each 32-bit word is little-endian
            out.add((str(ipaddress.ip_address(raw)), int(port, 16)))
    return out


def other_address() -> str | None:
    """This machine's address on its default route, when it has one besides loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("10.255.255.255", 1))  # no packet is sent: this only picks the outgoing interface
            address = probe.getsockname()[0]
        except OSError:
            return None
    return None if ipaddress.ip_address(address).is_loopback else address


def assert_loopback_only(pids: list[int], port: int) -> None:
    sockets = listening_addresses(pids)
    assert (("127.0.0.1", port)) in sockets, sockets
    assert all(address == "127.0.0.1" for address, _ in sockets), sockets  # the Rerun child's too
    address = other_address()
    if address is not None:
        with pytest.raises(OSError), socket.create_connection((address, port), timeout=3):
            pass


def open_viewer(page, url: str, shot: str):
    """Go to `url` and wait until Rerun's page, its wasm and the recording came back 200 and the viewer runs;
    returns the recording's response."""
    with page.expect_response(lambda r: "/rrd/" in r.url, timeout=VIEWER_LOAD_S * 1000) as rrd, \
            page.expect_response(lambda r: r.url.endswith("/re_viewer_bg.wasm"), timeout=VIEWER_LOAD_S * 1000) as wasm:
        response = page.goto(url, timeout=60000)
        assert response.status == 200 and page.title() == "Rerun Viewer"
        assert "<!-- Rerun SDK-bundled web viewer. -->" in response.text()  # the page the wheel ships
    assert wasm.value.status == 200 and wasm.value.headers["content-type"] == "application/wasm"
    assert rrd.value.status == 200
    page.wait_for_function("() => document.querySelector('#the_canvas_id') !== null", timeout=60000)
    page.wait_for_timeout(8000)  # let it draw what arrived
    assert "Rerun has crashed" not in page.inner_text("body")
    page.screenshot(path=str(SHOTS / shot), timeout=120000)
    return rrd.value


def test_review_web_serves_the_viewer_on_loopback_and_stops_on_ctrl_c(tmp_path, browser):
    if not SPLINEFORMER.exists():
        pytest.skip(f"{SPLINEFORMER} not installed")
    path = _recording(tmp_path / "run.rrd", frames=20)
    port = free_local_port()
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen([str(SPLINEFORMER), "review", str(path), "--web", "--port", str(port)], stdout=stdout,
                                stderr=stderr, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        wait_for(lambda: "Rerun web viewer: " in out.read_text() or proc.poll() is not None, 60, "the viewer's address")
        line = next(ln for ln in out.read_text().splitlines() if ln.startswith("Rerun web viewer: "))
        url = line.split()[3]
        assert url == f"http://127.0.0.1:{port}/", line
        children = _children(proc.pid)
        assert children, "no Rerun child"
        assert_loopback_only([proc.pid, *children], port)
        page = browser.new_page()
        response = open_viewer(page, url, "review_web_cli.png")
        response.finished()
        assert response.body() == path.read_bytes()
        page.close()
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in a terminal: the whole process group
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert rc == 0, (rc, out.read_text(), err.read_text())
    assert "review stopped (SIGINT): web viewer ended" in out.read_text()
    assert "Traceback" not in err.read_text(), err.read_text()
    for child in children:
        wait_for(lambda child=child: not Path(f"/proc/{child}").exists()
                 or "Z" in Path(f"/proc/{child}/stat").read_text().split()[2], 10, "the Rerun child to end")
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=3):
        pass


def test_console_past_runs_link_opens_the_run_live(tmp_path, browser):
    """The console (stand-in plant and model, a passcode): a locked page holds no link; once unlocked, the Past
    runs entry of the run in progress opens it in the viewer in a new tab, and the file keeps coming as it grows."""
    # One segment for the whole test: a tab follows the segment being written (a later one needs the link again).
    config = ConsoleConfig(http_port=free_local_port(), passcode="open-sesame", runs_dir=tmp_path / "runs",
                           control_factories=TOY_FACTORIES, segment_s=3600.0)
    app = ConsoleApp(config)
    app.start()
    try:
        assert app.wait_ready(timeout_s=120)
        review = app.review_web
        assert review is not None and review.port is not None
        assert_loopback_only([os.getpid(), *_children(os.getpid())], review.port)
        page = browser.new_page()
        page.goto(f"http://127.0.0.1:{app.port}", timeout=60000)
        page.get_by_role("button", name="Unlock", exact=True).wait_for(timeout=60000)
        assert review.key not in page.content() and "/view/" not in page.content()
        page.locator("xpath=//*[text()='Passcode']/following::input[1]").fill("open-sesame")
        page.get_by_role("button", name="Unlock", exact=True).click()
        page.get_by_text("Past runs").first.click()  # the folder starts collapsed
        link = page.locator("a.sf-run").first
        link.wait_for(timeout=30000)
        assert link.inner_text() == "open live" and link.get_attribute("target") == "_blank"
        page.screenshot(path=str(SHOTS / "review_web_console_past_runs.png"))
        frames_before = app.recorder.frames_recorded
        # Listen on the whole context before the click: the new tab's first responses may come back before
        # the tab's own listeners could be set.
        with browser.expect_event("response", lambda r: "/rrd/" in r.url, timeout=VIEWER_LOAD_S * 1000) as rrd, \
                browser.expect_event("response", lambda r: r.url.endswith("/re_viewer_bg.wasm"),
                                     timeout=VIEWER_LOAD_S * 1000) as wasm, \
                browser.expect_page(timeout=30000) as opened:
            link.click()
        viewer = opened.value
        viewer.wait_for_load_state("domcontentloaded", timeout=60000)
        assert viewer.title() == "Rerun Viewer" and wasm.value.status == 200
        assert rrd.value.status == 200 and f"/rrd/{app.run_path.name}?t=" in rrd.value.url
        assert rrd.value.headers.get("transfer-encoding") == "chunked"  # live: the response follows the file
        viewer.wait_for_function("() => document.querySelector('#the_canvas_id') !== null", timeout=60000)
        name = app.run_path.name
        sent = review.bytes_sent[name]
        size = app.run_path.stat().st_size
        wait_for(lambda: app.recorder.frames_recorded > frames_before + 10, 60, "more frames recorded meanwhile")
        # What the recorder wrote after the tab opened reaches the tab, while the response stays open.
        wait_for(lambda: review.bytes_sent[name] > max(sent, size), 30, "the growing file sent on")
        viewer.wait_for_timeout(5000)
        assert "Rerun has crashed" not in viewer.inner_text("body")
        viewer.screenshot(path=str(SHOTS / "review_web_console_live.png"), timeout=120000)
    finally:
        app.close()
    assert app.review_web.child.proc is None  # the Rerun child ended with the console
