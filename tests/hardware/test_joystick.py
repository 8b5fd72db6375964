"""Joystick teleoperation through SDL's virtual joystick (pygame's own libSDL2, SDL_VIDEODRIVER=dummy)."""

import ctypes
import glob
import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"
os.environ["PYGAME_HIDE_SUPPORT_PROMPT"] = "1"

import pygame  # noqa: E402
import pytest  # noqa: E402

from hardware.joystick import (  # noqa: E402
    Joystick,
    JoystickCommand,
    JoystickConfig,
    JoystickError,
    TeleopConfig,
    TeleopDriver,
    shape_axis,
)

SDL_JOYSTICK_TYPE_UNKNOWN = 0
SDL_JOYSTICK_TYPE_GAMECONTROLLER = 1
# SDL's automatic mapping of a virtual game controller: axes leftx, lefty, rightx, righty, triggers;
# buttons a, b, x, y, back, guide, start, leftstick, rightstick, leftshoulder, rightshoulder, dpad...
LEFT_Y, RIGHT_X, RIGHT_Y, LEFT_X = 1, 2, 3, 0
BUTTON_A, BUTTON_B, BUTTON_START, RIGHT_SHOULDER = 0, 1, 6, 10


def _sdl():
    libs = glob.glob(os.path.join(os.path.dirname(pygame.__file__), os.pardir, "pygame.libs", "libSDL2-2*"))
    lib = ctypes.CDLL(libs[0]) if libs else ctypes.CDLL("libSDL2-2.0.so.0")
    lib.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int]
    lib.SDL_JoystickAttachVirtual.restype = ctypes.c_int
    lib.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
    lib.SDL_JoystickDetachVirtual.restype = ctypes.c_int
    lib.SDL_JoystickOpen.argtypes = [ctypes.c_int]
    lib.SDL_JoystickOpen.restype = ctypes.c_void_p
    lib.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
    lib.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    lib.SDL_JoystickSetVirtualAxis.restype = ctypes.c_int
    lib.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    lib.SDL_JoystickSetVirtualButton.restype = ctypes.c_int
    lib.SDL_NumJoysticks.restype = ctypes.c_int
    return lib


class VirtualPad:
    """A virtual joystick attached to SDL; axis values in [-1, 1]."""

    def __init__(self, kind=SDL_JOYSTICK_TYPE_GAMECONTROLLER, axes=6, buttons=15):
        pygame.display.init()
        pygame.joystick.init()
        self.sdl = _sdl()
        self.index = self.sdl.SDL_JoystickAttachVirtual(kind, axes, buttons, 0)
        assert self.index >= 0, "SDL_JoystickAttachVirtual failed"
        self.handle = self.sdl.SDL_JoystickOpen(self.index)
        assert self.handle
        self.attached = True

    def axis(self, index, value):
        raw = max(-32768, min(32767, round(value * 32767)))
        assert self.sdl.SDL_JoystickSetVirtualAxis(self.handle, index, raw) == 0

    def button(self, index, pressed=True):
        assert self.sdl.SDL_JoystickSetVirtualButton(self.handle, index, 1 if pressed else 0) == 0

    def unplug(self):
        if self.attached:
            self.attached = False
            self.sdl.SDL_JoystickClose(self.handle)
            assert self.sdl.SDL_JoystickDetachVirtual(self.index) == 0
            pygame.event.pump()


@pytest.fixture
def pad():
    virtual = VirtualPad()
    yield virtual
    virtual.unplug()


def test_no_controller_is_a_clear_error():
    pygame.display.init()
    pygame.joystick.init()
    assert _sdl().SDL_NumJoysticks() == 0
    with pytest.raises(JoystickError, match="no game controller found"):
        Joystick()


def test_default_mapping_needs_the_dead_man(pad):
    joystick = Joystick()
    assert joystick.name
    pad.axis(LEFT_Y, -1.0)  # stick pushed up
    pad.axis(RIGHT_X, 0.5)
    command = joystick.read()
    assert command == JoystickCommand(0.0, 0.0, enabled=False, estop=False, connected=True)
    pad.button(RIGHT_SHOULDER)
    command = joystick.read()
    assert command.enabled and command.connected and not command.estop
    assert command.advance == pytest.approx(1.0)
    assert command.rotate == pytest.approx((0.5 - 0.12) / 0.88, abs=1e-3)
    pad.axis(LEFT_Y, 0.05)  # inside the dead zone
    pad.axis(RIGHT_X, -1.0)
    command = joystick.read()
    assert command.advance == 0.0 and command.rotate == pytest.approx(-1.0)


def test_estop_button_zeroes_motion(pad):
    joystick = Joystick()
    pad.button(RIGHT_SHOULDER)
    pad.axis(LEFT_Y, -1.0)
    pad.button(BUTTON_B)
    command = joystick.read()
    assert command.estop and command.advance == 0.0 and command.rotate == 0.0


def test_mapping_by_name(pad):
    config = JoystickConfig(
        advance_axis="right_y",
        rotate_axis="left_x",
        enable_button="a",
        estop_button="start",
        invert_advance=False,
    )
    joystick = Joystick(config)
    pad.axis(RIGHT_Y, 0.6)
    pad.axis(LEFT_X, -0.6)
    pad.axis(LEFT_Y, 1.0)  # the default advance stick is ignored now
    pad.button(BUTTON_A)
    command = joystick.read()
    assert command.advance == pytest.approx((0.6 - 0.12) / 0.88, abs=1e-3)
    assert command.rotate == pytest.approx(-(0.6 - 0.12) / 0.88, abs=1e-3)
    pad.button(BUTTON_START)
    assert joystick.read().estop
    raw = Joystick(JoystickConfig(advance_axis="axis1", rotate_axis="axis2", enable_button="button10"))
    pad.button(BUTTON_START, False)
    pad.button(RIGHT_SHOULDER)
    assert raw.read().advance == pytest.approx(-1.0)  # raw axis 1 is the left stick's y (pushed down)


def test_unplug_mid_run_gives_zero_and_a_fault_until_reconnect(pad):
    joystick = Joystick()
    pad.button(RIGHT_SHOULDER)
    pad.axis(LEFT_Y, -1.0)
    assert joystick.read().advance == pytest.approx(1.0)
    pad.unplug()
    command = joystick.read()
    assert command == JoystickCommand(
        0.0, 0.0, enabled=False, estop=False, connected=False, fault="controller unplugged"
    )
    replacement = VirtualPad()
    try:
        replacement.button(RIGHT_SHOULDER)
        replacement.axis(LEFT_Y, -1.0)
        assert joystick.read().connected is False  # a pad that appears is not used behind the operator's back
        joystick.reconnect()
        assert joystick.read().advance == pytest.approx(1.0)
    finally:
        replacement.unplug()
    with pytest.raises(JoystickError, match="no game controller"):
        joystick.reconnect()


def test_raw_joystick_without_sdl_mapping():
    virtual = VirtualPad(kind=SDL_JOYSTICK_TYPE_UNKNOWN, axes=4, buttons=6)
    try:
        joystick = Joystick(
            JoystickConfig(rotate_axis="axis3", enable_button="button5", estop_button="button1")
        )
        virtual.axis(1, -1.0)
        virtual.axis(3, 1.0)
        virtual.button(5)
        command = joystick.read()
        assert command.advance == pytest.approx(1.0) and command.rotate == pytest.approx(1.0)
        with pytest.raises(JoystickError, match="has no axis 'right_y'"):
            Joystick(
                JoystickConfig(rotate_axis="right_y")
            )  # the XInput layout puts it on axis 4; this pad has 4
    finally:
        virtual.unplug()


def test_mapping_to_missing_inputs_is_refused(pad):
    with pytest.raises(JoystickError, match="has no button 'button20'"):
        Joystick(JoystickConfig(enable_button="button20"))
    with pytest.raises(ValueError, match="unknown name 'left_z'"):
        JoystickConfig(advance_axis="left_z")
    with pytest.raises(ValueError, match="dead_zone"):
        JoystickConfig(dead_zone=1.0)


def test_shape_axis():
    assert shape_axis(0.1, 0.12) == 0.0
    assert shape_axis(-1.0, 0.12) == -1.0
    assert shape_axis(0.56, 0.12) == pytest.approx(0.5)
    assert shape_axis(0.56, 0.12, expo=2.0) == pytest.approx(0.25)
    assert shape_axis(3.0, 0.0) == 1.0


class Recorder:
    def __init__(self):
        self.calls = []

    def move(self, advance_mm, rotate_deg, source="?"):
        self.calls.append(("move", round(advance_mm, 6), round(rotate_deg, 6), source))

    def stop(self, source="?"):
        self.calls.append(("stop", source))

    def emergency_stop(self, source="?"):
        self.calls.append(("estop", source))

    def heartbeat(self, source="?"):
        self.calls.append(("heartbeat", source))


def test_teleop_driver_acts_on_edges():
    robot = Recorder()
    driver = TeleopDriver(robot, TeleopConfig(max_advance_speed_mm_s=5.0, max_rotate_speed_deg_s=40.0))
    live = JoystickCommand(1.0, -0.5, enabled=True, estop=False, connected=True)
    assert driver.apply(live, dt_s=0.1).advance_mm == pytest.approx(0.5)
    driver.apply(
        JoystickCommand(0.0, 0.0, enabled=False, estop=False, connected=True), 0.1
    )  # dead-man released
    driver.apply(JoystickCommand(0.0, 0.0, enabled=False, estop=False, connected=True), 0.1)
    driver.apply(live, 0.1)
    driver.apply(JoystickCommand(0.0, 0.0, False, False, connected=False, fault="controller unplugged"), 0.1)
    pressed = JoystickCommand(0.0, 0.0, enabled=True, estop=True, connected=True)
    driver.apply(pressed, 0.1)
    driver.apply(pressed, 0.1)  # held: still one emergency stop
    assert robot.calls == [
        ("move", 0.5, -2.0, "joystick"),
        ("stop", "joystick"),
        ("heartbeat", "joystick"),
        ("move", 0.5, -2.0, "joystick"),
        ("stop", "joystick"),
        ("estop", "joystick"),
    ]
