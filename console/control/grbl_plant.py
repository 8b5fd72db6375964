"""The real robot as a plant: a GRBL board (hardware.grbl.driver) behind the safety layer."""

from __future__ import annotations

import contextlib

import numpy as np

from console.control.config import ControlConfig
from console.control.plant import SafetyPlant, TickResult
from hardware.grbl.driver import GrblRobot
from hardware.safety import SafetyLayer


class GrblPlant(SafetyPlant):
    """A real robot (GRBL) behind the safety layer; frames come from another source."""

    lockstep = False
    steps = 0

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        self.robot = SafetyLayer(GrblRobot(config.serial_port))  # clamps, rate limit, watchdog
        self.robot.connect()
        self._safety_seen_s = -1e18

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
        try:
            status = self.robot.status()
        except Exception as error:  # noqa: BLE001
            return TickResult(connected=False, state="Disconnected", advance_mm=None, rotate_deg=None,
                              position_known=False, alarm=None, warning=f"robot status failed: {error}")
        return self._tick_result(status, warning, state=status.state, advance_mm=status.advance_mm,
                                 rotate_deg=status.rotate_deg, position_known=status.position_known)

    def stop_now(self) -> bool:
        # GRBL's realtime jog cancel may be written from any thread; the driver serialises its writes and
        # returns once GRBL has left Jog (escalating to a soft reset if it does not).
        self.robot.stop(source="STOP")
        return True

    def stop(self) -> None:
        self.robot.stop(source="STOP")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.robot.stop()
        self.robot.disconnect()

