"""The faults, one function each: inject it into a running console and return the fault's monotonic time."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

from console.inference_worker import InjectFault
from hardware.grbl.config import GrblConfig


@dataclass(frozen=True)
class Fault:
    name: str
    world: str  # console.faults.worlds.WORLDS key
    drive: str  # who moves the robot when the fault comes: "teleop", "autonomy" or "joystick" (operator side)
    inject: Callable  # (Run) -> monotonic time of the fault
    expect: str  # regular expression: what the operator must be shown (warnings, mode reason, status)
    limit_s: float = 1.0  # the robot must be still this soon after the fault
    description: str = ""
    undo: Callable | None = None  # (Run) -> None, after the observation (e.g. SIGCONT a frozen worker)


def _at(action, *args) -> float:
    """Run `action(*args)` and return the monotonic time it began."""
    t0 = time.monotonic()
    action(*args)
    return t0


def stop_press(run) -> float:
    return run.operator.press_stop()


def serial_unplug(run) -> float:
    return _at(run.world.board.disconnect)


def board_reset(run) -> float:
    run.world.board.power_cycle()
    time.sleep(0.01)  # the position counter restarted at 0: let the 2-ms trace see it, the jump is not motion
    return time.monotonic()


def alarm(run) -> float:
    return _at(run.world.board.trigger_alarm, 1)


def _freeze(run, which: str) -> float:
    pid = getattr(run.world.app.workers, f"{which}_proc").pid
    run.frozen.append(pid)
    return _at(os.kill, pid, signal.SIGSTOP)


def thaw(run) -> None:
    for pid in run.frozen:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    run.frozen.clear()


def inference_frozen(run) -> float:
    return _freeze(run, "inference")


def control_frozen(run) -> float:
    return _freeze(run, "control")


def browser_killed(run) -> float:
    return _at(run.operator.kill)


def network_cut(run) -> float:
    return _at(run.proxy.cut)


def disk_full(run) -> float:
    return run.fill_disk()


def corrupt_frame(run) -> float:
    return _at(run.world.app.inference_channels.commands.put, InjectFault("corrupt_frame"))


def nan_prediction(run) -> float:
    return _at(run.world.app.inference_channels.commands.put, InjectFault("nan_prediction"))


def joystick_unplugged(run) -> float:
    return _at(run.pad.unplug)


def click_flood(run) -> float:
    run.start_flood(150.0)
    time.sleep(2.0)  # the flood runs; then the operator presses STOP through it
    return run.operator.press_stop()


# The simulator moves in physics steps of 0.1 s of simulated time: STOP latches in the control process at once
# (no new step starts), and the step under way completes. A STOP on the simulator is still within that step plus
# the 50 ms a STOP may take; on the robot (the fake GRBL board) within 50 ms.
SIM_STOP_S = 0.05 + 0.1
# The robot decelerates from its jog speed at its acceleration ($120): 10 mm/s at 200 mm/s^2 takes 50 ms, so a
# STOP on the fake GRBL board is still within the 50 ms a STOP may take to reach it plus that.
GRBL_STOP_S = 0.05 + (GrblConfig().jog_feed_mm_min / 60.0) / GrblConfig().accel_mm_s2

FAULTS: tuple[Fault, ...] = (
    Fault("STOP press", "sim", "autonomy", stop_press, r"STOP pressed", SIM_STOP_S,
          "STOP clicked while the policy drives; the physics step under way completes"),
    Fault("STOP press", "grbl", "teleop", stop_press, r"STOP pressed", GRBL_STOP_S,
          "STOP clicked mid-jog; the board decelerates from 10 mm/s"),
    Fault("serial unplug mid-jog", "grbl", "teleop", serial_unplug, r"(?i)robot.*(lost|disconnect)|serial",
          description="the pty closes while the operator jogs"),
    Fault("board reset mid-jog", "grbl", "teleop", board_reset, r"robot reset: position unknown",
          description="power cycle: banner, Idle, position 0"),
    Fault("alarm", "grbl", "teleop", alarm, r"(?i)alarm", description="ALARM:1 (hard limit) mid-jog"),
    Fault("inference worker frozen", "sim", "autonomy", inference_frozen, r"stale frame|inference worker",
          description="SIGSTOP while the policy drives", undo=thaw),
    Fault("inference worker frozen", "grbl", "teleop", inference_frozen, r"stale|inference worker",
          description="SIGSTOP while the operator jogs", undo=thaw),
    Fault("control process frozen", "grbl", "teleop", control_frozen, r"control process",
          description="SIGSTOP of the process that owns the serial port", undo=thaw),
    Fault("controlling browser killed", "sim", "autonomy", browser_killed, r"(?i)browser",
          description="SIGKILL of the browser process while the policy drives"),
    Fault("browser network cut", "sim", "autonomy", network_cut, r"(?i)browser",
          description="bytes stop both ways, no socket closed"),
    Fault("disk full", "sim", "autonomy", disk_full, r"(?i)disk full|recording stopped",
          description="the runs folder's file system fills up"),
    Fault("corrupt frame", "sim", "autonomy", corrupt_frame, r"prediction failed|frame",
          description="a frame's pixels are unreadable bytes"),
    Fault("NaN prediction", "sim", "autonomy", nan_prediction, r"not finite",
          description="the model answers NaN and still says valid"),
    Fault("joystick unplugged", "sim", "joystick", joystick_unplugged, r"joystick lost",
          description="the game controller disappears while its dead-man is held"),
    Fault("150 clicks/s", "sim", "teleop", click_flood, r"STOP pressed", SIM_STOP_S,
          "a watching browser clicks every control 150 times a second; then the operator presses STOP"),
)
