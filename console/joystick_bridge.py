"""Game-controller teleoperation for the console (`--joystick`): hardware.joystick read in one thread.

Any reading with the dead-man button held counts as operator input: during autonomy it switches to TELEOP
at once (human override); with the stick deflected it sends a move (full deflection = `gain` of a full
control step). The e-stop button presses the console's STOP. Unplugging stops motion (TELEOP -> IDLE)
and is shown as a warning; "Reconnect joystick" in the browser opens it again (an explicit action, so a
different pad never takes over by surprise).
"""

from __future__ import annotations

import threading
import time

from hardware.joystick import Joystick, JoystickConfig

READ_HZ = 50.0


class JoystickBridge:
    def __init__(self, name: str, app, gain: float = 0.5) -> None:
        self.name = name
        self.app = app
        self.gain = float(gain)
        self.opened = threading.Event()
        self.error: str | None = None
        self.connected = False
        self.device_name: str | None = None
        self._reconnect = threading.Event()

    def request_reconnect(self) -> None:
        self._reconnect.set()

    def _open(self):
        index = int(self.name) if self.name.strip().isdigit() else 0
        joystick = Joystick(JoystickConfig(device_index=index))
        if self.name and not self.name.strip().isdigit() and self.name.lower() not in (joystick.name or "").lower():
            joystick.close()
            raise OSError(f"joystick {self.name!r} not found (index {index} is {joystick.name!r})")
        return joystick

    def run(self) -> None:
        """Thread body: open the pad (reporting success or the error), then read it until the console ends."""
        try:
            joystick = self._open()
        except (OSError, ValueError, ImportError) as error:
            self.error = str(error)
            self.opened.set()
            return
        self.connected = True
        self.device_name = joystick.name
        self.opened.set()
        estop_held = False
        app = self.app
        period_s = 1.0 / READ_HZ
        try:
            while not app._stopping.wait(period_s):
                if self._reconnect.is_set():
                    self._reconnect.clear()
                    try:
                        joystick.reconnect()
                        self.connected = True
                        self.device_name = joystick.name
                        app._warn(f"joystick reconnected: {joystick.name}")
                    except OSError as error:
                        app._warn(f"joystick reconnect failed: {error}")
                command = joystick.read()
                if not command.connected:
                    if self.connected:
                        self.connected = False
                        app.modes.fault(f"joystick lost: {command.fault or 'unplugged'}")
                        app._warn(f"joystick lost ({command.fault or 'unplugged'}): motion stopped")
                    continue
                if command.estop:
                    if not estop_held:
                        estop_held = True
                        app.press_stop("joystick e-stop button")
                    continue
                estop_held = False
                if not command.enabled:
                    continue
                action = (command.advance * self.gain, command.rotate * self.gain)
                if action == (0.0, 0.0):
                    app.modes.operator_input("joystick dead-man")  # the operator took hold: override
                else:
                    app.operator_move(action, "joystick")
        finally:
            joystick.close()

    def wait_open(self, timeout_s: float = 10.0) -> None:
        if not self.opened.wait(timeout_s):
            raise OSError("the joystick did not open within 10 s")
        if self.error:
            raise OSError(f"--joystick: {self.error}")


def start_bridge(name: str, app) -> tuple[JoystickBridge, threading.Thread]:
    bridge = JoystickBridge(name, app)
    thread = threading.Thread(target=bridge.run, name="joystick", daemon=True)
    thread.start()
    bridge.wait_open()
    time.sleep(0)  # let the reader start
    return bridge, thread
