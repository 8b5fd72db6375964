"""Robot faults in a running console with `--robot grbl`: the real GRBL driver in the control process on the
fake GRBL 1.1 board (a real pty), a folder of frames, the toy shape model and policy, and a browser that
speaks viser's websocket protocol (console/viser_wire.py) to click the buttons as the page would."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest
from console_standins import make_toy_policy, make_toy_predictor, wait_for

from console.app import ConsoleApp, ConsoleConfig
from console.modes import Mode
from console.viser_wire import ViserWireClient
from hardware.grbl.fake import FakeGrbl

SET_ORIGIN = "Set origin (wire at the access)"
G10 = "G10 L20 P1 X0 Y0"


@pytest.fixture
def frames(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    image = np.full((64, 64), 180, np.uint8)
    image[20:, 31:33] = 40
    for index in range(1500):  # 150 s at the folder source's 10 frames/s
        cv2.imwrite(str(folder / f"ap_{index:04d}.png"), image)
    return folder


@pytest.fixture
def setup(tmp_path, frames):
    """(app, board, open_browser): a console on the fake board behind a stable port name; the first browser
    opened holds control."""
    board = FakeGrbl(link=tmp_path / "ttyACM0")
    app = ConsoleApp(ConsoleConfig(source=str(frames), robot="grbl", serial_port=board.port, http_port=0,
                                   runs_dir=tmp_path / "runs", record=False,
                                   control_factories={"predictor": make_toy_predictor, "policy": make_toy_policy}))
    browsers = []
    try:
        app.start()
        assert app.wait_ready(90)

        def open_browser():
            before = set(app.browsers.sessions)
            client = ViserWireClient(f"ws://127.0.0.1:{app.port}", origin=f"http://127.0.0.1:{app.port}")
            browsers.append(client)
            wait_for(lambda: set(app.browsers.sessions) - before, 20, "the console to see the browser")
            session = app.browsers.sessions[max(set(app.browsers.sessions) - before)]
            wait_for(lambda: session.widgets is not None, 20, "the browser's page")
            client.uuid(SET_ORIGIN)
            client.session = session  # its widgets as the server sent them (markdown content included)
            return client

        yield app, board, open_browser
    finally:
        for client in browsers:
            client.close()
        app.close()
        board.close()


def warned(app, text):
    return any(text in warning for _, warning in app.warnings)


def set_origin(app, browser):
    browser.click(SET_ORIGIN)
    wait_for(lambda: app.latest_status.position_known and app.latest_status.position_lost is None, 10,
             "the position to be known")


class Holding:
    """A jog button held in the browser (one hold message every 50 ms) until stopped."""

    def __init__(self, browser, label="Advance"):
        self.browser, self.label = browser, label
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.05):
            self.browser.hold(self.label)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2)


def test_reset_mid_jog_latches_stop_until_the_origin_is_set_and_autonomy_waits_for_it(setup):
    app, board, open_browser = setup
    browser = open_browser()
    assert app.autonomy_ready() == (False, "robot position unknown: set the origin")
    wait_for(lambda: "unknown: set the origin" in browser.session.widgets.status.content, 5, "the status panel")
    set_origin(app, browser)
    assert G10 in board.received_lines()
    wait_for(lambda: app.autonomy_ready()[0], 20, "autonomy to be allowed once the origin is set")
    assert app.request_autonomy().accepted
    wait_for(lambda: board.mpos[0] > 0.3, 10, "the policy to move the robot")
    app.modes.request_idle()
    wait_for(lambda: board.state == "Idle" and app.latest_status.state == "Idle", 5, "the robot to stop")
    wait_for(lambda: app.latest_status.advance_mm == pytest.approx(board.mpos[0], abs=1e-3), 5,
             "the inserted length, counted from the origin (machine 0 here)")

    browser.click("TELEOP")
    with Holding(browser):
        wait_for(lambda: board.state == "Jog", 10, "the jog to run")
        reset_s = time.monotonic()
        board.power_cycle()  # the board resets mid-jog: back Idle at MPos 0, unsolicited banner
        wait_for(lambda: app.modes.mode is Mode.STOPPED, 2, "STOP to latch")
        latched_s = time.monotonic()
        board.clear_received()
        assert "robot reset: position unknown" in app.modes.reason
        time.sleep(max(0.0, reset_s + 1.0 - time.monotonic()))
        held_mm = board.mpos[0]  # at most one jog sent before the reset was seen
        assert held_mm <= 0.5 and board.status_line().startswith("<Idle|")  # still within 1 s of the reset
        time.sleep(0.5)  # the operator keeps holding Advance: nothing reaches the board
        assert not [line for line in board.received_lines() if line.startswith("$J=")]
        assert board.mpos[0] == held_mm and not board.moving
    assert latched_s - reset_s < 1.0
    status = app.latest_status
    assert status.stopped and not status.position_known and status.position_lost.startswith("robot reset")
    wait_for(lambda: warned(app, "robot reset: position unknown"), 5, "the warning")
    refused = app.reset_stop()
    assert not refused.accepted and "Set origin" in refused.reason
    browser.click("Reset stop")
    time.sleep(0.3)
    assert app.modes.mode is Mode.STOPPED
    assert app.autonomy_ready() == (False, "robot position unknown: set the origin")

    set_origin(app, browser)  # the operator acknowledges: wire at the access
    wait_for(lambda: warned(app, "origin set"), 5, "the origin's confirmation")
    browser.click("Reset stop")
    wait_for(lambda: app.modes.mode is Mode.IDLE, 5, "the stop to be reset")
    browser.click("TELEOP")
    with Holding(browser):
        wait_for(lambda: board.mpos[0] > 0.3, 10, "jogging again after the origin was set")


def test_alarm_unlock_and_reconnect_after_a_lost_cable(setup):
    app, board, open_browser = setup
    browser = open_browser()
    viewer = open_browser()  # a second browser: view only
    set_origin(app, browser)
    board.trigger_alarm(2)  # soft limit: ALARM:2, then [MSG:Reset to continue]
    wait_for(lambda: warned(app, "robot alarm ALARM:2"), 10, "the alarm as a warning")
    wait_for(lambda: warned(app, "[MSG:Reset to continue]"), 10, "GRBL's message as a warning")

    for _ in range(2):
        viewer.click("Unlock")  # view only: refused, however often it clicks
    browser.click("Unlock")  # the first click only asks to confirm
    time.sleep(1.0)
    assert "$X" not in board.received_lines() and board.state == "Alarm"
    assert "click Unlock again" in browser.session.widgets.robot_note.content  # the confirmation request
    browser.click("Unlock")
    wait_for(lambda: "$X" in board.received_lines(), 10, "$X on the wire")
    wait_for(lambda: app.latest_status.alarm is None, 10, "the alarm to clear")
    wait_for(lambda: warned(app, "robot unlocked"), 5, "the unlock's confirmation")

    board.unplug()  # the USB cable is pulled
    wait_for(lambda: not app.latest_status.connected, 5, "the lost robot")
    wait_for(lambda: app.modes.mode is Mode.STOPPED, 5, "STOP to latch")
    assert "robot connection lost: position unknown" in app.modes.reason
    assert app.workers.control_proc.is_alive() and app.worker_dead is None
    assert app.latest_status.state == "Disconnected"
    assert not app.reset_stop().accepted
    browser.click("Reconnect")  # not plugged back yet: one clear warning
    wait_for(lambda: warned(app, "robot reconnect failed"), 15, "the failed reconnect")
    assert warned(app, "cannot open serial port")

    board.replug()
    browser.click("Reconnect")
    wait_for(lambda: app.latest_status.connected, 15, "the reconnected robot")
    wait_for(lambda: warned(app, "robot reconnected: position unknown"), 5, "the reconnect's confirmation")
    assert not app.latest_status.position_known
    assert not app.reset_stop().accepted  # the origin first
    set_origin(app, browser)
    assert app.reset_stop().accepted
    assert app.workers.control_proc.is_alive()
