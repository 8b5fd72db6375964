"""Game-controller teleoperation through pygame (SDL2).

Defaults follow the reference robot: left stick vertical = translation (push up to advance), right stick
horizontal = rotation. A dead-man button must be held for any motion, and an emergency-stop button
latches `estop` in the command (the safety layer acts on it). Names are SDL game-controller names
("left_y", "right_x", "right_shoulder", "b", ...) or raw joystick indices ("axis3", "button5"), so any
pad SDL knows, and any raw joystick, can be mapped. Unplugging the pad mid-run gives zero motion, a
fault and `connected=False` on every read until `reconnect()` is called (an explicit operator action, so
a different pad taking over index 0 never drives the robot by surprise).

`TeleopDriver` turns readings into robot commands: speed-scaled moves while the dead-man is held, one
stop on release / unplug / stick back to centre, and an emergency stop on the e-stop button.

pygame is not thread-safe: create the Joystick and call `read()` from one thread (the control loop).
"""

from __future__ import annotations

import inspect
import math
import os
from dataclasses import dataclass

from hardware.robot import MoveCommand

CONTROLLER_AXES = ("left_x", "left_y", "right_x", "right_y", "left_trigger", "right_trigger")
CONTROLLER_BUTTONS = (
    "a", "b", "x", "y", "back", "guide", "start", "left_stick", "right_stick", "left_shoulder",
    "right_shoulder", "dpad_up", "dpad_down", "dpad_left", "dpad_right",
)  # fmt: skip
# Raw-joystick fallback (no SDL mapping): the common XInput layout on Linux (xpad).
RAW_AXIS_INDEX = {"left_x": 0, "left_y": 1, "left_trigger": 2, "right_x": 3, "right_y": 4, "right_trigger": 5}
RAW_BUTTON_INDEX = {
    "a": 0, "b": 1, "x": 2, "y": 3, "left_shoulder": 4, "right_shoulder": 5, "back": 6, "start": 7,
    "guide": 8, "left_stick": 9, "right_stick": 10,
}  # fmt: skip


class JoystickError(OSError):
    """No controller, or a mapping that names an axis/button the controller does not have."""


@dataclass(frozen=True)
class JoystickConfig:
    """Mapping and shaping of the controller. Validated on creation."""

    advance_axis: str = "left_y"  # translation
    rotate_axis: str = "right_x"  # rotation
    invert_advance: bool = True  # SDL reports stick-up as negative; up = advance
    invert_rotate: bool = False
    enable_button: str | None = "right_shoulder"  # dead-man: hold for motion (None: always enabled)
    estop_button: str = "b"  # emergency stop
    dead_zone: float = 0.12  # stick magnitude below this reads as zero; the rest is rescaled to [0, 1]
    expo: float = 1.0  # response curve exponent (1 = linear, 2 = finer near the centre)
    device_index: int = 0  # which controller when several are plugged in

    def __post_init__(self) -> None:
        for name in ("advance_axis", "rotate_axis"):
            _check_name(getattr(self, name), CONTROLLER_AXES, "axis", f"JoystickConfig.{name}")
        for name in ("enable_button", "estop_button"):
            value = getattr(self, name)
            if value is not None:
                _check_name(value, CONTROLLER_BUTTONS, "button", f"JoystickConfig.{name}")
        if not 0.0 <= self.dead_zone < 1.0:
            raise ValueError(f"JoystickConfig.dead_zone must be in [0, 1), got {self.dead_zone}")
        if not (math.isfinite(self.expo) and self.expo >= 1.0):
            raise ValueError(f"JoystickConfig.expo must be >= 1, got {self.expo}")
        if self.device_index < 0:
            raise ValueError(f"JoystickConfig.device_index must be >= 0, got {self.device_index}")


def _check_name(name: str, known: tuple[str, ...], raw_prefix: str, field: str) -> None:
    if name in known:
        return
    if name.startswith(raw_prefix) and name[len(raw_prefix) :].isdigit():
        return
    raise ValueError(f"{field}: unknown name {name!r}; use one of {', '.join(known)} or {raw_prefix}N")


@dataclass(frozen=True)
class JoystickCommand:
    """One reading of the controller. advance/rotate are normalised in [-1, 1] and zero unless enabled."""

    advance: float
    rotate: float
    enabled: bool  # dead-man button held
    estop: bool  # emergency-stop button pressed
    connected: bool
    fault: str | None = None  # e.g. "controller unplugged"

    @property
    def action(self) -> tuple[float, float]:
        return (self.advance, self.rotate)


def shape_axis(value: float, dead_zone: float, expo: float = 1.0) -> float:
    """Dead-zone then rescale so the output starts at 0 just outside it and reaches 1 at full deflection."""
    value = max(-1.0, min(1.0, float(value)))
    magnitude = abs(value)
    if magnitude <= dead_zone:
        return 0.0
    scaled = (magnitude - dead_zone) / (1.0 - dead_zone)
    return math.copysign(scaled**expo, value)


class Joystick:
    """pygame game controller (SDL GameController API when SDL knows the pad, raw joystick otherwise)."""

    def __init__(self, config: JoystickConfig | None = None):
        self.config = config or JoystickConfig()
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")  # no window has focus here
        import pygame
        from pygame._sdl2 import controller

        self._pygame = pygame
        self._controller_api = controller
        if not pygame.display.get_init():
            # The event pump needs the video subsystem; no window is ever opened, so SDL's dummy driver does.
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            pygame.display.init()
        pygame.joystick.init()
        controller.init()
        self._device = None  # a pygame._sdl2.controller.Controller or a pygame.joystick.Joystick
        self._raw = None  # the pygame.joystick.Joystick behind it (raw axes/buttons)
        self._instance_id: int | None = None
        self.name: str | None = None
        self._fault: str | None = None
        self._open()

    # ------------------------------------------------------------------ device handling
    def _open(self) -> None:
        pygame = self._pygame
        pygame.event.pump()
        count = pygame.joystick.get_count()
        index = self.config.device_index
        if count <= index:
            raise JoystickError(
                f"no game controller found (SDL sees {count} joystick{'s' if count != 1 else ''}; "
                f"need index {index}): plug one in, or run without --joystick"
            )
        if self._controller_api.is_controller(index):
            device = self._controller_api.Controller(index)
            raw = device.as_joystick()
        else:
            device = raw = pygame.joystick.Joystick(index)
            raw.init()
        self._check_mapping(device, raw)
        self._device, self._raw = device, raw
        self._instance_id = raw.get_instance_id()
        self.name = raw.get_name()
        self._fault = None

    def _is_controller(self) -> bool:
        return self._device is not None and self._device is not self._raw

    def _check_mapping(self, device, raw) -> None:
        cfg = self.config
        for name in (cfg.advance_axis, cfg.rotate_axis):
            index = self._raw_index(name, "axis", device, raw)
            if index is not None and index >= raw.get_numaxes():
                raise JoystickError(
                    f"controller {raw.get_name()!r} has no axis {name!r} ({raw.get_numaxes()} axes)"
                )
        for name in (cfg.enable_button, cfg.estop_button):
            if name is None:
                continue
            index = self._raw_index(name, "button", device, raw)
            if index is not None and index >= raw.get_numbuttons():
                raise JoystickError(
                    f"controller {raw.get_name()!r} has no button {name!r} ({raw.get_numbuttons()} buttons)"
                )

    def _raw_index(self, name: str, prefix: str, device, raw) -> int | None:
        """Index on the raw joystick, or None when the name is read through the SDL controller mapping."""
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            return int(name[len(prefix) :])
        if device is not raw:
            return None
        return (RAW_AXIS_INDEX if prefix == "axis" else RAW_BUTTON_INDEX).get(name, 10_000)

    def _axis(self, name: str) -> float:
        index = self._raw_index(name, "axis", self._device, self._raw)
        if index is None:
            value = self._device.get_axis(CONTROLLER_AXES.index(name)) / 32767.0
        else:
            value = self._raw.get_axis(index) * 32768.0 / 32767.0  # pygame divides by 32768: full scale is 1
        return max(-1.0, min(1.0, value))

    def _button(self, name: str | None) -> bool:
        if name is None:
            return True
        index = self._raw_index(name, "button", self._device, self._raw)
        if index is None:
            return bool(self._device.get_button(CONTROLLER_BUTTONS.index(name)))
        return bool(self._raw.get_button(index))

    def _attached(self) -> bool:
        if self._device is None:
            return False
        try:
            if self._is_controller():
                return bool(self._device.attached())
            return bool(self._raw.get_init()) and self._instance_id in {
                self._pygame.joystick.Joystick(i).get_instance_id()
                for i in range(self._pygame.joystick.get_count())
            }
        except self._pygame.error:
            return False

    # ------------------------------------------------------------------ reading
    def _drain_events(self) -> bool:
        """Empty SDL's queue of joystick events (a full queue would drop the unplug event). True if ours left."""
        pygame = self._pygame
        pygame.event.pump()
        types = [getattr(pygame, name) for name in _JOYSTICK_EVENT_NAMES if hasattr(pygame, name)]
        removed = False
        for event in pygame.event.get(types):
            if event.type in (pygame.JOYDEVICEREMOVED, pygame.CONTROLLERDEVICEREMOVED):
                removed = removed or getattr(event, "instance_id", None) == self._instance_id
        return removed

    def reconnect(self) -> None:
        """Open the controller again after an unplug (raises JoystickError if none is present)."""
        self._drain_events()
        self._device = self._raw = None
        self._open()

    def read(self) -> JoystickCommand:
        """Pump SDL events and read the controller. Never raises for an unplugged pad: zero motion + fault."""
        removed = self._drain_events()
        if self._device is not None and (removed or not self._attached()):
            self._device = self._raw = None
            self._fault = "controller unplugged"
        if self._device is None:
            return JoystickCommand(0.0, 0.0, enabled=False, estop=False, connected=False, fault=self._fault)
        cfg = self.config
        enabled = self._button(cfg.enable_button)
        estop = self._button(cfg.estop_button)
        advance = shape_axis(self._axis(cfg.advance_axis), cfg.dead_zone, cfg.expo)
        rotate = shape_axis(self._axis(cfg.rotate_axis), cfg.dead_zone, cfg.expo)
        if cfg.invert_advance:
            advance = -advance
        if cfg.invert_rotate:
            rotate = -rotate
        if not enabled or estop:
            advance = rotate = 0.0
        return JoystickCommand(advance + 0.0, rotate + 0.0, enabled=enabled, estop=estop, connected=True)

    def close(self) -> None:
        self._device = self._raw = None
        self._fault = "closed"

    def __enter__(self) -> Joystick:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


_JOYSTICK_EVENT_NAMES = (
    "JOYAXISMOTION", "JOYBALLMOTION", "JOYHATMOTION", "JOYBUTTONDOWN", "JOYBUTTONUP", "JOYDEVICEADDED",
    "JOYDEVICEREMOVED", "CONTROLLERAXISMOTION", "CONTROLLERBUTTONDOWN", "CONTROLLERBUTTONUP",
    "CONTROLLERDEVICEADDED", "CONTROLLERDEVICEREMOVED", "CONTROLLERDEVICEREMAPPED", "CONTROLLERTOUCHPADDOWN",
    "CONTROLLERTOUCHPADMOTION", "CONTROLLERTOUCHPADUP", "CONTROLLERSENSORUPDATE",
)  # fmt: skip


@dataclass(frozen=True)
class TeleopConfig:
    """Full stick deflection = these speeds; a move per control step is speed * dt."""

    max_advance_speed_mm_s: float = 5.0
    max_rotate_speed_deg_s: float = 45.0

    def __post_init__(self) -> None:
        for name in ("max_advance_speed_mm_s", "max_rotate_speed_deg_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TeleopConfig.{name} must be positive, got {value}")


class TeleopDriver:
    """Applies joystick readings to a robot (normally the SafetyLayer), acting on edges, not levels.

    - e-stop button pressed: `emergency_stop()` once per press;
    - unplugged, dead-man released, or sticks back in the dead zone: `stop()` once;
    - otherwise a move of (advance * speed * dt, rotate * speed * dt).
    """

    def __init__(self, robot, config: TeleopConfig | None = None, source: str = "joystick"):
        self.robot = robot
        self.config = config or TeleopConfig()
        self.source = source
        self._moving = False
        self._estop_held = False

    def _call(self, name: str, *args: float) -> object:
        method = getattr(self.robot, name)
        try:
            takes_source = "source" in inspect.signature(method).parameters
        except (TypeError, ValueError):
            takes_source = False
        return method(*args, source=self.source) if takes_source else method(*args)  # plain Robot: no source

    def apply(self, command: JoystickCommand, dt_s: float) -> MoveCommand | None:
        """Act on one reading taken `dt_s` after the previous one; returns the move sent (None if none)."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be a non-negative number, got {dt_s}")
        if command.estop:
            if not self._estop_held:
                self._estop_held = True
                self._moving = False
                self._call("emergency_stop")
            return None
        self._estop_held = False
        if not command.connected or not command.enabled or (command.advance == 0.0 and command.rotate == 0.0):
            if self._moving:
                self._moving = False
                self._call("stop")
            elif hasattr(self.robot, "heartbeat"):
                self.robot.heartbeat(source=self.source)
            return None
        move = MoveCommand(
            command.advance * self.config.max_advance_speed_mm_s * dt_s,
            command.rotate * self.config.max_rotate_speed_deg_s * dt_s,
        )
        self._moving = True
        self._call("move", move.advance_mm, move.rotate_deg)
        return move
