"""A virtual gamepad for the teleop tests, made with SDL's own virtual-joystick API.

It is attached to the SDL library pygame loaded (found in ``/proc/self/maps``, so it is
the same copy, not another one on the system), so pygame's joystick API sees it as any
pad: ``pygame.joystick.get_count()`` counts it, and setting its d-pad, axes or buttons
makes SDL post the same JOYHATMOTION / JOYAXISMOTION / JOYBUTTONDOWN events a real pad
does. SDL turns a state change into an event when it next polls the joysticks (inside
``pygame.event.wait()`` / ``get()``), so a driver sets one state and waits for it to be
read before setting the next: two changes between polls would be one.

Needs SDL >= 2.0.14 (pygame 2.1.3 and later bundle 2.26+).
"""

from __future__ import annotations

import ctypes
import ctypes.util

import pygame

_SDL_JOYSTICK_TYPE_GAMECONTROLLER = 1
# SDL's hat bits (SDL_HAT_UP, RIGHT, DOWN, LEFT) for pygame's (x, y) with y up.
_HAT_BITS = {(0, 0): 0, (0, 1): 1, (1, 0): 2, (0, -1): 4, (-1, 0): 8}
AXES, BUTTONS, HATS = 6, 11, 1  # an Xbox-layout pad: two sticks and two triggers, 11 buttons, the d-pad


def _sdl() -> ctypes.CDLL:
    """The SDL2 library this process has loaded (pygame's bundled copy, or the system's)."""
    path = None
    try:
        with open("/proc/self/maps") as maps:
            path = next((line.split()[-1] for line in maps if "libSDL2-2" in line or "libSDL2.so" in line
                         or "libSDL2-2.0" in line), None)
    except OSError:
        pass
    lib = ctypes.CDLL(path or ctypes.util.find_library("SDL2") or "libSDL2-2.0.so.0")
    lib.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int]
    lib.SDL_JoystickAttachVirtual.restype = ctypes.c_int
    lib.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
    lib.SDL_JoystickOpen.argtypes = [ctypes.c_int]
    lib.SDL_JoystickOpen.restype = ctypes.c_void_p
    lib.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
    lib.SDL_JoystickSetVirtualHat.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    lib.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    lib.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    lib.SDL_GetError.restype = ctypes.c_char_p
    return lib


class VirtualGamepad:
    """An Xbox-layout pad attached to SDL until :meth:`close`."""

    def __init__(self) -> None:
        pygame.joystick.init()
        self._lib = _sdl()
        self.index = self._lib.SDL_JoystickAttachVirtual(_SDL_JOYSTICK_TYPE_GAMECONTROLLER, AXES, BUTTONS, HATS)
        if self.index < 0:
            raise RuntimeError(f"SDL_JoystickAttachVirtual failed: {self._lib.SDL_GetError().decode()}")
        self._handle = self._lib.SDL_JoystickOpen(self.index)  # the handle its state is set through
        if not self._handle:
            raise RuntimeError(f"SDL_JoystickOpen failed: {self._lib.SDL_GetError().decode()}")

    def hat(self, x: int, y: int) -> None:
        """Press the d-pad towards ``(x, y)`` (y up, as pygame reports it); ``(0, 0)`` releases it."""
        self._check(self._lib.SDL_JoystickSetVirtualHat(self._handle, 0, _HAT_BITS[(x, y)]))

    def axis(self, axis: int, value: float) -> None:
        """Move ``axis`` (0, 1: the left stick's x and y, y down) to ``value`` in [-1, 1]."""
        self._check(self._lib.SDL_JoystickSetVirtualAxis(self._handle, axis, round(max(-1.0, min(1.0, value)) * 32767)))

    def button(self, button: int, down: bool = True) -> None:
        """Press (or release) ``button``."""
        self._check(self._lib.SDL_JoystickSetVirtualButton(self._handle, button, int(down)))

    def close(self) -> None:
        """Detach the pad (pygame then reports it removed)."""
        if self._handle:
            self._lib.SDL_JoystickClose(self._handle)
            self._handle = None
            self._lib.SDL_JoystickDetachVirtual(self.index)

    def _check(self, rc: int) -> None:
        if rc != 0:
            raise RuntimeError(f"SDL refused the virtual pad's state: {self._lib.SDL_GetError().decode()}")
