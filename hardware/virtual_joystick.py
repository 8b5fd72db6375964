"""A game controller that exists only in software: SDL's virtual joystick, through pygame's bundled libSDL2.

For tests and the fault suite, where no controller is plugged in (and there is no /dev/uinput). It must live
in the process that reads the joystick (SDL's device list is per process). Set SDL_VIDEODRIVER=dummy first.
"""

from __future__ import annotations

import ctypes
import glob
import os

LEFT_Y, RIGHT_X = 1, 2  # SDL's automatic game-controller mapping of a virtual pad
BUTTON_B, RIGHT_SHOULDER = 1, 10  # e-stop, dead-man


class VirtualPad:
    """A virtual 6-axis, 15-button game controller, plugged in on creation."""

    def __init__(self) -> None:
        import pygame

        pygame.display.init()
        pygame.joystick.init()
        libs = glob.glob(os.path.join(os.path.dirname(pygame.__file__), os.pardir, "pygame.libs", "libSDL2-2*"))
        sdl = ctypes.CDLL(libs[0]) if libs else ctypes.CDLL("libSDL2-2.0.so.0")
        sdl.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int] * 4
        sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
        sdl.SDL_JoystickOpen.argtypes = [ctypes.c_int]
        sdl.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
        sdl.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
        sdl.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
        sdl.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
        self.sdl = sdl
        self.index = sdl.SDL_JoystickAttachVirtual(1, 6, 15, 0)  # SDL_JOYSTICK_TYPE_GAMECONTROLLER
        if self.index < 0:
            raise OSError("SDL could not attach a virtual joystick")
        self.handle = sdl.SDL_JoystickOpen(self.index)
        self.attached = True

    def axis(self, index: int, value: float) -> None:
        """Deflect axis `index` to `value` in [-1, 1]."""
        self.sdl.SDL_JoystickSetVirtualAxis(self.handle, index, max(-32768, min(32767, round(value * 32767))))

    def button(self, index: int, pressed: bool = True) -> None:
        self.sdl.SDL_JoystickSetVirtualButton(self.handle, index, 1 if pressed else 0)

    def unplug(self) -> None:
        if self.attached:
            self.attached = False
            self.sdl.SDL_JoystickClose(self.handle)
            self.sdl.SDL_JoystickDetachVirtual(self.index)
