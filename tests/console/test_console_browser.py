"""The operator console end to end in a real headless Chromium (Debian chromium + Playwright).

One console per module: the real MuJoCo simulator in its control process; the real shape model and policy
from static/ when they are shipped, otherwise tiny stand-ins (tests/console/console_standins.py).
The tests run in order and share the console; the last one closes it and reads the recording back.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("playwright.sync_api")

from console_standins import TOY_FACTORIES, wait_for  # noqa: E402

from benchmarks.page_frames import DISPLAYED_FRAMES_JS  # noqa: E402
from common.paths import STATIC_DIR  # noqa: E402
from console.app import ConsoleApp, ConsoleConfig  # noqa: E402
from console.autonomy import STALE_FRAME_STOP  # noqa: E402
from console.modes import Mode  # noqa: E402
from console.ports import free_local_port  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Queued a GuiUpdateMessage on a closed connection")

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
PASSCODE = "open-sesame"
SHOTS = Path(os.environ.get("CONSOLE_SCREENSHOTS", tempfile.gettempdir())) / "console-screenshots"

if not Path(CHROMIUM).exists():
    pytest.skip("Debian chromium is not installed at /usr/bin/chromium", allow_module_level=True)


CHECKPOINT = os.environ.get("CONSOLE_TEST_CHECKPOINT")  # a shape model to use instead of static/'s


def _factories() -> dict:
    """Real model and policy when shipped; stand-ins otherwise (the simulator is always real)."""
    factories = {}
    if not CHECKPOINT and not (STATIC_DIR / "splineformer_small.safetensors").exists():
        factories["predictor"] = TOY_FACTORIES["predictor"]
    if not list(STATIC_DIR.glob("policy_splineformer*.json")):
        factories["policy"] = TOY_FACTORIES["policy"]
    return factories


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    # Chromium's software rendering shares the two CI cores with the simulator, the model and the policy:
    # frames there can come 0.5-0.8 s apart. The stale-frame limit (0.5 s by default) is tested where the
    # frames are made to stop (test_console_workers); here it is relaxed so the browser's controls are tested.
    config = ConsoleConfig(http_port=free_local_port(), passcode=PASSCODE, runs_dir=runs, checkpoint=CHECKPOINT,
                           control_factories=_factories(), stale_frame_s=2.0)
    app = ConsoleApp(config)
    app.transitions_seen = []  # every mode change and refusal, for the tests below
    app.modes.add_listener(app.transitions_seen.append)
    app.start()
    assert app.wait_ready(timeout_s=180), "the console never processed a frame"
    yield app
    app.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    profiles = []
    with sync_playwright() as p:

        def launch():
            profile = tempfile.mkdtemp(prefix="chromium-profile-")
            profiles.append(profile)
            return p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                        headless=True, viewport={"width": 1400, "height": 900})

        contexts = []

        def new_page():
            context = launch()
            contexts.append(context)
            return context.pages[0] if context.pages else context.new_page()

        yield new_page
        for context in contexts:
            try:
                context.close()
            except Exception:  # noqa: BLE001 - already closed by a test
                pass
    for profile in profiles:
        shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture(scope="module")
def pages():
    return {}


def open_unlocked(console, browser, role_text: str):
    """A new page of the console, unlocked, once it shows `role_text` ("This browser holds control." or
    "View only")."""
    page = browser()
    page.goto(f"http://127.0.0.1:{console.port}")
    button(page, "Unlock").wait_for(timeout=30000)
    unlock(page, PASSCODE)
    page.get_by_text(role_text).first.wait_for(timeout=10000)
    return page


@pytest.fixture
def controlling_page(console, browser, pages):
    """Page "a", the browser that holds control, as the tests before left it. A test run on its own (`-k`)
    opens and unlocks one first and pushes the wire into view as the teleop test does (at the access the
    shape model cannot see it, and autonomy is refused)."""
    if "a" not in pages:
        page = pages["a"] = open_unlocked(console, browser, "This browser holds control.")
        button(page, "TELEOP").click()
        wait_for(lambda: mode_shown(page) == "TELEOP", 10, "TELEOP shown")
        hold(page, "Advance", 2500)
        button(page, "IDLE (hold still)").click()
        wait_for(lambda: mode_shown(page) == "IDLE", 10, "IDLE shown")
    return pages["a"]


@pytest.fixture
def watching_page(console, browser, pages, controlling_page):
    """Page "b", a second unlocked browser that watches; opened here when no test before did."""
    if "b" not in pages:
        pages["b"] = open_unlocked(console, browser, "View only")
    return pages["b"]


def button(page, name):
    return page.get_by_role("button", name=name, exact=True).first  # STOP is shown twice


def hold(page, name: str, ms: int) -> None:
    """Press and hold a button with the mouse for `ms` milliseconds (the jog buttons move while held)."""
    button(page, name).hover()
    page.mouse.down()
    page.wait_for_timeout(ms)
    page.mouse.up()


def mode_shown(page) -> str:
    return page.locator("#sf-mode").first.get_attribute("data-mode")


def unlock(page, passcode):
    page.locator("xpath=//*[text()='Passcode']/following::input[1]").fill(passcode)
    button(page, "Unlock").click()


def _text_security(locator) -> str:
    return locator.evaluate("e => getComputedStyle(e).webkitTextSecurity")


def engage_autonomy(console, page, what="autonomy", tries=4):
    """Click AUTONOMOUS until the console is in it. The console may refuse for a moment (a frame whose
    prediction is unsure, a fresh frame still on its way on a loaded machine): click again, as an operator
    would, and name every refusal if it never engages."""
    first = len(console.transitions_seen)
    for _ in range(tries):
        if console.modes.mode is Mode.AUTONOMOUS:
            return
        button(page, "AUTONOMOUS").click()
        try:
            wait_for(lambda: console.modes.mode is Mode.AUTONOMOUS, 5, what)
            return
        except AssertionError:
            continue
    refusals = sorted({t.reason for t in console.transitions_seen[first:] if not t.accepted})
    raise AssertionError(f"timed out waiting for {what}; refusals: {refusals}")


def last_change_to(console, mode, since: int):
    """The newest accepted transition into `mode` after transitions_seen[since], or None."""
    return next((t for t in reversed(console.transitions_seen[since:]) if t.accepted and t.mode is mode), None)


def frame_src(page):
    """The live frame the page shows now (the frame line's `data-frame`), or None before the first one."""
    line = page.locator("#sf-frame")
    return line.first.get_attribute("data-frame") if line.count() else None


VIEWPORT_JS = """() => { const c = [...document.querySelectorAll('canvas')]
    .map(e => e.getBoundingClientRect()).sort((a, b) => b.width * b.height - a.width * a.height)[0];
    return {x: c.left, y: c.top, width: c.width, height: c.height}; }"""


def plane_widths_px(png: bytes) -> list[int]:
    """The widths of the bright runs (the planes) across the middle rows of a screenshot of the viewport."""
    import cv2
    import numpy as np

    grey = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)  # (H, W)
    h = grey.shape[0]
    lit = grey[int(h * 0.4):int(h * 0.6)].max(axis=0) > 45  # (W,) the margin and the gap are grey 20
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lit.astype(np.int8), [0]])))
    return sorted((int(b - a) for a, b in zip(edges[::2], edges[1::2], strict=True)), reverse=True)


def test_page_loads_locked(console, browser, pages):
    page = browser()
    pages["a"] = page

    def passcode_box():
        return page.locator("xpath=//*[text()='Passcode']/following::input[1]")

    page.goto(f"http://127.0.0.1:{console.port}")
    button(page, "Unlock").wait_for(timeout=30000)
    page.screenshot(path=str(SHOTS / "01_locked.png"))
    # Nothing but the passcode box before unlocking: no frame, no controls.
    assert page.locator("#sf-frame").count() == 0 and page.locator("img[src^='blob:']").count() == 0
    assert button(page, "STOP").count() == 0 or not button(page, "STOP").is_visible()
    # The passcode is masked as it is typed (dots), and it is the only masked input.
    passcode_box().fill("typed-secret")
    assert _text_security(passcode_box()) == "disc"
    masked = page.evaluate("""() => [...document.querySelectorAll('input')]
        .filter(e => getComputedStyle(e).webkitTextSecurity === 'disc').length""")
    assert masked == 1
    page.screenshot(path=str(SHOTS / "01b_passcode_masked.png"))
    passcode_box().fill("")


def test_wrong_passcode_controls_nothing(console, pages):
    page = pages["a"]
    unlock(page, "not-the-passcode")
    page.get_by_text("Wrong passcode").wait_for(timeout=10000)
    assert not button(page, "TELEOP").is_visible()
    assert not button(page, "AUTONOMOUS").is_visible()
    assert console.browsers.controller_id is None
    assert all(not s.authenticated for s in console.browsers.sessions.values())
    assert console.modes.mode is Mode.IDLE, (console.modes.reason, list(console.warnings))


def test_unlocked_browser_holds_control_and_frames_update(console, pages):
    page = pages["a"]
    page.wait_for_timeout(600)  # after a wrong passcode the next one is checked 0.5 s later (console/passcode_guard.py)
    unlock(page, PASSCODE)
    button(page, "TELEOP").wait_for(timeout=10000)
    page.get_by_text("This browser holds control.").first.wait_for(timeout=10000)
    wait_for(lambda: frame_src(page) is not None, 20, "the first frame in the browser")
    seen = {frame_src(page)}
    wait_for(lambda: (seen.add(frame_src(page)) or len(seen)) >= 3, 20, "two more frames")
    assert mode_shown(page) == "IDLE"
    inputs = page.evaluate("""() => [...document.querySelectorAll('input')].filter(e => e.offsetParent !== null)
        .map(e => getComputedStyle(e).webkitTextSecurity)""")
    assert len(inputs) > 1 and "disc" not in inputs  # the controls' inputs show what they hold
    page.screenshot(path=str(SHOTS / "02_unlocked.png"))


def test_both_planes_fill_the_viewport_at_480_px_or_more_and_keep_updating(console, controlling_page, record_property):
    """The Done-when check of issue 21 in a 1400x900 window: each plane >= 480 px wide on screen, and the
    displayed frames per second (reported; asserted only >= 5/s, which a loaded 2-core machine still makes)."""
    page = controlling_page
    wait_for(lambda: len(plane_widths_px(page.screenshot(clip=page.evaluate(VIEWPORT_JS)))) >= 2, 20,
             "both planes in the viewport")
    widths = plane_widths_px(page.screenshot(clip=page.evaluate(VIEWPORT_JS)))
    page.screenshot(path=str(SHOTS / "02b_viewport.png"))
    assert widths[1] >= 480, widths  # the narrower of the two planes
    page.evaluate(DISPLAYED_FRAMES_JS)
    page.wait_for_timeout(5000)
    shown = page.evaluate("() => window.__sf")  # [ms, live frame, overlay frame] per displayed picture
    assert all(b[1] >= a[1] for a, b in zip(shown, shown[1:], strict=False)), "a displayed frame went back in time"
    first_shown = {}
    for t_ms, live, _ in shown:
        first_shown.setdefault(live, t_ms)
    times_ms = sorted(first_shown.values())  # each live frame once
    per_s = (len(times_ms) - 1) / ((times_ms[-1] - times_ms[0]) / 1e3) if len(times_ms) > 2 else 0.0
    record_property("displayed_frames_per_s", round(per_s, 1))
    record_property("plane_widths_px", widths[:2])
    print(f"displayed frames/s in Chromium: {per_s:.1f}; plane widths on screen: {widths[:2]} px")
    assert per_s >= 5.0, per_s


def test_teleop_hold_to_jog_advances_the_wire(console, controlling_page):
    page = controlling_page
    button(page, "TELEOP").click()
    wait_for(lambda: mode_shown(page) == "TELEOP", 10, "TELEOP shown")
    before = console.latest_status.advance_mm
    hold(page, "Advance", 1500)
    wait_for(lambda: console.latest_status.advance_mm > before + 2.0, 10, "the wire to advance")
    assert any(s.applied_source == "operator" for s in list(console.status_history))


def test_second_browser_watches_with_its_controls_disabled(console, browser, pages, controlling_page):
    """The page side of view-only: frames, "View only", every control disabled. A disabled button sends nothing,
    so the server's own refusal is tested with a raw websocket client (test_console_access.py)."""
    viewer = pages["b"] = open_unlocked(console, browser, "View only")
    wait_for(lambda: frame_src(viewer) is not None, 20, "frames in the watching browser")
    for label in ("TELEOP", "AUTONOMOUS", "IDLE (hold still)", "Reset stop", "Advance", "Retract", "Rotate CCW",
                  "Rotate CW"):
        assert button(viewer, label).is_disabled(), label
    assert button(viewer, "STOP").is_enabled()  # stopping is always allowed
    viewer.screenshot(path=str(SHOTS / "03_viewer.png"))


def test_autonomous_moves_the_simulated_wire(console, controlling_page):
    page = controlling_page
    start = console.latest_status
    engage_autonomy(console, page)  # clicks again if a loaded machine's frame made the console refuse
    wait_for(lambda: mode_shown(page) == "AUTONOMOUS", 10, "AUTONOMOUS shown")

    def moved():
        if console.modes.mode is not Mode.AUTONOMOUS:
            # The safety layer stopped it (on a loaded machine: a frame too old); only a stale frame may.
            assert console.modes.reason.startswith(STALE_FRAME_STOP), console.modes.reason
            engage_autonomy(console, page)
        now = console.latest_status
        return abs(now.advance_mm - start.advance_mm) + abs(now.rotate_deg - start.rotate_deg) / 15.0 > 1.0

    wait_for(moved, 20, "the policy to move the wire")
    assert console.modes.mode is Mode.AUTONOMOUS or console.modes.reason.startswith(STALE_FRAME_STOP), console.modes.reason
    assert any(s.applied_source == "policy" for s in list(console.status_history))
    page.screenshot(path=str(SHOTS / "04_autonomous.png"))


def test_jog_during_autonomy_hands_over_to_the_operator_at_once(console, controlling_page):
    """Human override: holding a jog button while the policy drives switches to TELEOP on the first
    callback, the policy's moves stop, and the operator's jog drives the wire."""
    page = controlling_page
    for _ in range(3):
        engage_autonomy(console, page)
        wait_for(lambda: any(s.applied_source == "policy" for s in list(console.status_history)[-20:]), 20,
                 "the policy driving")
        since = len(console.transitions_seen)
        before = console.latest_status.advance_mm
        button(page, "Advance").hover()
        page.mouse.down()
        wait_for(lambda: console.modes.mode is Mode.TELEOP, 5, "TELEOP on the first jog callback")
        switched_s = time.monotonic()
        page.wait_for_timeout(1500)
        page.mouse.up()
        change = last_change_to(console, Mode.TELEOP, since)
        if change is not None and change.previous is Mode.AUTONOMOUS:
            break
        # Autonomy had stopped on its own first (a stale frame on a loaded machine): the jog started TELEOP
        # from IDLE. That is the safety rule working, not the override under test: try again.
    assert "human override: jog button" in console.modes.reason
    wait_for(lambda: mode_shown(page) == "TELEOP", 5, "TELEOP shown in the browser")
    # Ticks that started after the switch (plus one in flight) carry the operator's moves, never the policy's.
    after = [s for s in list(console.status_history) if s.tick_started_s > switched_s + 0.15]
    assert after and all(s.applied_source in ("operator", "none") for s in after)
    assert any(s.applied_source == "operator" and s.applied_action[0] > 0 for s in after)
    wait_for(lambda: console.latest_status.advance_mm > before + 1.0, 10, "the operator's jog to advance the wire")
    page.screenshot(path=str(SHOTS / "04b_override.png"))


def test_stop_stops_within_one_tick_and_latches(console, controlling_page):
    page = controlling_page
    for _ in range(3):
        engage_autonomy(console, page, "autonomy again")
        since = len(console.transitions_seen)
        acks = len(console.timings.stop_latency_ms)
        button(page, "STOP").click()
        wait_for(lambda acks=acks: len(console.timings.stop_latency_ms) > acks, 5, "the control process to acknowledge STOP")
        change = last_change_to(console, Mode.STOPPED, since)
        if change is not None and change.previous is Mode.AUTONOMOUS:
            break
        # Autonomy had stopped on its own just before (stale frame): STOP latched from IDLE. Again, driving.
        wait_for(lambda: mode_shown(page) == "STOPPED", 5, "STOPPED shown")
        button(page, "Reset stop").click()
        wait_for(lambda: console.modes.mode is Mode.IDLE, 5, "IDLE after Reset stop")
    stop_s = console.channels.stop_time.value
    wait_for(lambda: mode_shown(page) == "STOPPED", 5, "STOPPED shown")
    wait_for(lambda: sum(s.tick_started_s > stop_s for s in list(console.status_history)) >= 5, 10, "ticks after STOP")
    # Within one control tick: no tick that started after the STOP moved anything.
    after = [s for s in list(console.status_history) if s.tick_started_s > stop_s]
    assert all(s.applied_source == "none" and s.applied_action == (0.0, 0.0) for s in after)
    assert all(s.stopped for s in after)
    # Latched: autonomy and jogging are refused, the wire stays where it is.
    held = console.latest_status.advance_mm, console.latest_status.rotate_deg
    button(page, "AUTONOMOUS").click()
    button(page, "TELEOP").click()
    page.wait_for_timeout(800)
    assert console.modes.mode is Mode.STOPPED
    now = console.latest_status
    assert abs(now.advance_mm - held[0]) < 0.2 and abs(now.rotate_deg - held[1]) < 1.0
    page.screenshot(path=str(SHOTS / "05_stopped.png"))
    button(page, "Reset stop").click()
    wait_for(lambda: mode_shown(page) == "IDLE", 5, "IDLE after Reset stop")
    assert not console.channels.stop_event.is_set()


def test_controlling_browser_leaving_stops_autonomy(console, controlling_page, watching_page):
    page = controlling_page
    engage_autonomy(console, page)
    page.context.close()
    wait_for(lambda: console.modes.mode is Mode.IDLE, 10, "autonomy to stop")
    assert "disconnected" in console.modes.reason
    viewer = watching_page
    button(viewer, "Take control").wait_for(timeout=10000)
    button(viewer, "Take control").click()
    viewer.get_by_text("This browser holds control.").first.wait_for(timeout=10000)


def test_recording_holds_every_processed_frame(console):
    from console.rrd_reader import read_columns

    console.close()
    path = console.run_path
    assert path is not None and path.exists()
    columns = read_columns(path)
    for entity in ("/config", "/ap/image", "/lat/image", "/ap/spline", "/ap/control_points", "/ap/tip",
                   "/ap/target", "/action/advance", "/action/rotate", "/action/source", "/robot/advance_mm",
                   "/mode", "/latency/model_ms", "/ap/attention/encoder"):
        assert entity in columns, f"{entity} missing from {path}"
    assert len(columns["/ap/image"]["frame"]) == console.frames_processed
    assert len(set(columns["/ap/image"]["frame"])) == console.frames_processed
    modes = [str(t[0] if isinstance(t, list) else t) for t in columns["/mode"]["TextLog:text"]]
    for change in ("IDLE -> TELEOP", "TELEOP -> AUTONOMOUS", "AUTONOMOUS -> TELEOP: human override: jog button",
                   "AUTONOMOUS -> STOPPED", "STOPPED -> IDLE"):
        assert any(change in m for m in modes), (change, modes)
    sources = {str(t[0] if isinstance(t, list) else t) for t in columns["/action/source"]["TextLog:text"]}
    assert {"operator", "policy"} <= sources
    # The moves the control loop applied, each with its source, on the frame timeline.
    applied = [str(t[0] if isinstance(t, list) else t) for t in columns["/control/applied"]["source"]]
    assert {"operator", "policy"} <= set(applied)
    assert len(columns["/control/applied"]["frame"]) == len(applied)
