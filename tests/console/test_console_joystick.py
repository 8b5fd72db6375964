"""`--joystick`: a game controller (SDL's virtual joystick, pygame's libSDL2) overrides autonomy, drives in
teleop, its e-stop button latches STOP, and unplugging it stops motion."""

from __future__ import annotations

import os
import time

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"
os.environ["PYGAME_HIDE_SUPPORT_PROMPT"] = "1"

import pytest  # noqa: E402
from console_standins import TOY_FACTORIES, wait_for  # noqa: E402

from console.app import ConsoleApp, ConsoleConfig  # noqa: E402
from console.modes import Mode  # noqa: E402
from hardware.virtual_joystick import BUTTON_B, LEFT_Y, RIGHT_SHOULDER, VirtualPad  # noqa: E402


def test_no_controller_is_a_clear_error(tmp_path):
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path, joystick="", record=False,
                                   control_factories=TOY_FACTORIES))
    with pytest.raises(OSError, match="no game controller"):
        app.start()


def test_joystick_overrides_autonomy_drives_and_stops(tmp_path):
    pad = VirtualPad()
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path, joystick="", record=False,
                                   control_factories=TOY_FACTORIES))
    try:
        app.start()
        assert app.wait_ready(60)
        assert app.joystick is not None and app.joystick.connected
        assert app.request_autonomy().accepted
        # Stick deflected without the dead-man: nothing happens.
        pad.axis(LEFT_Y, -1.0)
        time.sleep(0.3)
        assert app.modes.mode is Mode.AUTONOMOUS
        # Dead-man held: the operator takes over at once and drives.
        pad.button(RIGHT_SHOULDER)
        wait_for(lambda: app.modes.mode is Mode.TELEOP, 5, "the human override")
        assert "joystick" in app.modes.reason
        before = app.latest_status.advance_mm
        wait_for(lambda: app.latest_status.advance_mm > before + 3.0, 10, "the joystick to advance the wire")
        # The e-stop button latches STOP.
        pad.button(BUTTON_B)
        wait_for(lambda: app.modes.mode is Mode.STOPPED, 5, "STOP from the joystick")
        assert app.channels.stop_event.is_set()
        pad.button(BUTTON_B, False)
        assert app.reset_stop().accepted
        app.modes.request_teleop()
        # Unplugged mid-run: motion stops, the console says so.
        pad.unplug()
        wait_for(lambda: not app.joystick.connected, 5, "the unplug to be seen")
        assert app.modes.mode is Mode.IDLE
        assert any("joystick lost" in w for _, w in app.warnings)
    finally:
        app.close()
        pad.unplug()
