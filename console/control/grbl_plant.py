"""The real robot as a plant: a GRBL board (hardware.grbl.driver) behind the safety layer.

Besides moving, it tells the control loop what the operator must know: GRBL's messages and the driver's
notices (`TickResult.notes`, shown as warnings), a new position loss (`TickResult.latch`: a reset the host
did not ask for, a position jump, a lost cable, a reconnect; the loop latches STOP on it) and why the position
is unknown until the origin is set (`TickResult.position_lost`). The operator's robot actions (set origin,
unlock, reconnect) wait on GRBL for up to seconds, so they run on a helper thread, one at a time; the loop
keeps ticking meanwhile.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable

import numpy as np

from console.control.config import ControlConfig
from console.control.plant import SafetyPlant, TickResult
from hardware.grbl.driver import GrblRobot
from hardware.safety import SafetyLayer

ROBOT_ACTIONS = {
    "set_origin": "origin set (wire at the access): position known",
    "unlock": "robot unlocked ($X sent): check it before moving",
    "reconnect": "robot reconnected: position unknown, set the origin",
}


class GrblPlant(SafetyPlant):
    """A real robot (GRBL) behind the safety layer; frames come from another source."""

    lockstep = False
    steps = 0

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        self.driver = GrblRobot(config.serial_port)
        self.robot = SafetyLayer(self.driver)  # clamps, rate limit, watchdog
        self.robot.connect()
        self._safety_seen_s = -1e18
        self._losses_seen = self.driver.position_losses
        self._notice_seen = 0
        self._action: threading.Thread | None = None

    @property
    def position_lost(self) -> str | None:
        """Why the position is unknown until the operator sets the origin (None when nothing was lost)."""
        return self.driver.position_lost

    def new_episode(self, seed: int, target: str, wire: str) -> None:
        raise ValueError("a new simulator episode needs --robot sim")

    def start_frames(self, publish, shutdown, request=None) -> None:
        pass  # frames come from the console's frame source

    def tick(self, action: np.ndarray | None, source: str = "operator") -> TickResult:
        warning = None
        if action is not None and np.any(action):
            try:
                self.robot.move_action((float(action[0]), float(action[1])), source=source)
            except Exception as error:  # noqa: BLE001 - alarm, lost port...: reported, the loop goes on
                warning = f"robot refused the move: {error}"
        notices = self.driver.notices_after(self._notice_seen)
        if notices:
            self._notice_seen = notices[-1][0]
        notes = tuple(f"robot: {text}" for _, text in notices)
        latch = None
        if self.driver.position_losses != self._losses_seen:
            self._losses_seen = self.driver.position_losses
            latch = self.driver.position_lost or "robot reset: position unknown"
        try:
            status = self.robot.status()
        except Exception as error:  # noqa: BLE001
            return TickResult(connected=False, state="Disconnected", advance_mm=None, rotate_deg=None,
                              position_known=False, alarm=None, warning=f"robot status failed: {error}",
                              notes=notes, latch=latch, position_lost=self.driver.position_lost)
        return self._tick_result(status, warning, state=status.state, advance_mm=status.advance_mm,
                                 rotate_deg=status.rotate_deg, position_known=status.position_known,
                                 notes=notes, latch=latch, position_lost=status.position_lost)

    def robot_action(self, name: str, report: Callable[[str, str], None]) -> None:
        """Start the operator's `name` ("set_origin", "unlock", "reconnect") on a helper thread; `report(kind,
        text)` ("warning") says how it went. Refused while another one runs."""
        if name not in ROBOT_ACTIONS:
            report("warning", f"unknown robot action {name!r}")
            return
        if self._action is not None and self._action.is_alive():
            report("warning", f"robot busy: {name.replace('_', ' ')} refused while the last action runs")
            return

        def run() -> None:
            try:
                getattr(self.robot, name)(source="operator")
            except Exception as error:  # noqa: BLE001 - any failure is the operator's to see
                report("warning", f"robot {name.replace('_', ' ')} failed: {error}")
                return
            report("warning", ROBOT_ACTIONS[name])

        self._action = threading.Thread(target=run, name=f"robot-{name}", daemon=True)
        self._action.start()

    def stop_now(self) -> bool:
        # GRBL's realtime jog cancel may be written from any thread; the driver serialises its writes and
        # returns once GRBL has left Jog (escalating to a soft reset if it does not).
        self.robot.stop(source="STOP")
        return True

    def stop(self) -> None:
        self.robot.stop(source="STOP")

    def close(self) -> None:
        if self._action is not None:
            self._action.join(timeout=10.0)  # a reconnect in progress must not reopen the port after closing
        with contextlib.suppress(Exception):
            self.robot.stop()
        self.robot.disconnect()
