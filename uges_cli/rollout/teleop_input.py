"""What the operator's input means to the teleop recorder: keys, and a gamepad's d-pad, stick and buttons.

The task is step-based (OffWorld Gym's own teleop mapped one arrow press to one
action), so every device gives the same commands: one of the four actions, or
discard / re-record / quit. A gamepad is read with pygame's joystick API: one
d-pad press or one push of the left stick is one step, and the stick must come
back to the centre before it steps again (like a key that does not repeat).
Buttons are numbered as SDL numbers them on an Xbox-layout pad (also what most
other pads report): 0 A, 1 B, 2 X, 3 Y, 6 Back / Select, 7 Start.

The keyboard works whatever the device, so Esc still quits a gamepad session.
The tests drive a virtual pad that SDL itself provides (``tests/virtual_gamepad.py``),
so the joystick events go through the same SDL code a real pad's do.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame prints a banner on stdout otherwise

import pygame  # noqa: E402

from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT  # noqa: E402
from uges_cli.errors import UgesError, UsageError  # noqa: E402

__all__ = [
    "DEVICES",
    "DISCARD",
    "RERECORD",
    "QUIT",
    "KEY_ACTIONS",
    "DISCARD_KEYS",
    "RERECORD_KEYS",
    "QUIT_KEYS",
    "KEY_HELP",
    "HAT_ACTIONS",
    "GAMEPAD_BUTTONS",
    "GAMEPAD_HELP",
    "STICK_PUSH",
    "STICK_CENTRE",
    "Keyboard",
    "Gamepad",
    "check_device",
    "controls_help",
    "HOLD_HELP",
    "ends_hold",
    "open_gamepad",
]

#: What ``collect --policy human --device`` takes.
DEVICES = ("keyboard", "gamepad")
#: The commands besides the four actions (an action is its int).
DISCARD, RERECORD, QUIT = "discard", "re-record", "quit"

#: Keys that drive the robot (a ``keys -> action`` table as in ``gymnasium.utils.play``).
KEY_ACTIONS: dict[int, int] = {
    pygame.K_LEFT: LEFT, pygame.K_a: LEFT,
    pygame.K_RIGHT: RIGHT, pygame.K_d: RIGHT,
    pygame.K_UP: FORWARD, pygame.K_w: FORWARD,
    pygame.K_DOWN: BACKWARD, pygame.K_s: BACKWARD,
}
DISCARD_KEYS = frozenset({pygame.K_BACKSPACE, pygame.K_DELETE})
RERECORD_KEYS = frozenset({pygame.K_r})
QUIT_KEYS = frozenset({pygame.K_ESCAPE, pygame.K_q})
#: What each key does, for the window, --help and the dataset's metadata.
KEY_HELP: dict[str, str] = {
    "arrows / WASD": "LEFT, RIGHT, FORWARD, BACKWARD (one press = one step)",
    "Backspace / Delete": "discard this episode, next start pose",
    "R": "re-record this episode from the same start pose",
    "Esc / Q": "quit, keeping the completed episodes",
}

#: D-pad (a pygame hat, ``(x, y)`` with y up) directions -> actions.
HAT_ACTIONS: dict[tuple[int, int], int] = {(-1, 0): LEFT, (1, 0): RIGHT, (0, 1): FORWARD, (0, -1): BACKWARD}
#: Buttons (SDL's numbers on an Xbox-layout pad) -> commands.
GAMEPAD_BUTTONS: dict[int, str] = {1: DISCARD, 3: RERECORD, 6: QUIT}
#: The left stick steps when one axis passes STICK_PUSH, and again only after both axes came back
#: inside STICK_CENTRE: the gap keeps a resting stick's drift and a push's wobble from stepping.
STICK_PUSH, STICK_CENTRE = 0.6, 0.3
_STICK_X, _STICK_Y = 0, 1  # SDL's left-stick axes; y is positive downwards
#: What each control does with ``--device gamepad``, for the window and the dataset's metadata.
GAMEPAD_HELP: dict[str, str] = {
    "d-pad / left stick": "LEFT, RIGHT, FORWARD, BACKWARD (one push = one step)",
    "B (button 1)": "discard this episode, next start pose",
    "Y (button 3)": "re-record this episode from the same start pose",
    "Back (button 6) / Esc": "quit, keeping the completed episodes",
}


def check_device(device: str) -> None:
    """Raise UsageError for a ``--device`` the recorder does not read."""
    if device not in DEVICES:
        raise UsageError(f"--device for --policy human must be one of {', '.join(DEVICES)}, got {device!r}")


def controls_help(device: str) -> dict[str, str]:
    """What the window lists under the status for ``device``."""
    return dict(GAMEPAD_HELP if device == "gamepad" else KEY_HELP)


class Keyboard:
    """Key presses -> commands (key repeat is off, so one press is one command)."""

    def command(self, event: pygame.event.Event) -> int | str | None:
        """The command of ``event``, or None for anything else."""
        if event.type == pygame.QUIT:
            return QUIT
        if event.type != pygame.KEYDOWN:
            return None
        if event.key in QUIT_KEYS:
            return QUIT
        if event.key in DISCARD_KEYS:
            return DISCARD
        if event.key in RERECORD_KEYS:
            return RERECORD
        return KEY_ACTIONS.get(event.key)


class Gamepad(Keyboard):
    """A gamepad's d-pad, left stick and buttons -> commands; keys still work.

    Args:
        instance_id: the pad's SDL instance id; events of other pads are ignored.
    """

    def __init__(self, instance_id: int):
        self.instance_id = instance_id
        self._hat_centred = True
        self._stick = [0.0, 0.0]  # the left stick's x, y as last reported
        self._stick_centred = True

    def command(self, event: pygame.event.Event) -> int | str | None:
        if event.type in (pygame.JOYHATMOTION, pygame.JOYAXISMOTION, pygame.JOYBUTTONDOWN):
            if getattr(event, "instance_id", self.instance_id) != self.instance_id:
                return None
            if event.type == pygame.JOYBUTTONDOWN:
                return GAMEPAD_BUTTONS.get(event.button)
            if event.type == pygame.JOYHATMOTION:
                return self._hat(tuple(event.value))
            return self._axis(event.axis, float(event.value))
        return super().command(event)

    def _hat(self, value: tuple[int, int]) -> int | None:
        # A step on leaving the centre; diagonals are no direction. Back to (0, 0) re-arms.
        was_centred, self._hat_centred = self._hat_centred, value == (0, 0)
        return HAT_ACTIONS.get(value) if was_centred else None

    def _axis(self, axis: int, value: float) -> int | None:
        if axis not in (_STICK_X, _STICK_Y):
            return None  # the right stick and the triggers do nothing
        self._stick[axis] = value
        x, y = self._stick
        if not self._stick_centred:
            self._stick_centred = abs(x) < STICK_CENTRE and abs(y) < STICK_CENTRE
            return None
        if max(abs(x), abs(y)) < STICK_PUSH:
            return None
        self._stick_centred = False
        if abs(x) >= abs(y):
            return LEFT if x < 0 else RIGHT
        return FORWARD if y < 0 else BACKWARD


def open_gamepad() -> Any:
    """The first gamepad pygame sees, opened (its events then reach the event queue).

    Raises:
        UgesError: no gamepad is connected.
    """
    pygame.joystick.init()
    if pygame.joystick.get_count() == 0:
        raise UgesError("no gamepad found (pygame sees no joystick): connect one and try again, or use "
                        "--device keyboard")
    pad = pygame.joystick.Joystick(0)
    pad.init()
    return pad


#: The line the window shows while it holds the final result.
HOLD_HELP = "press a key (not one that drives) or a gamepad button to close the window"


def ends_hold(event: pygame.event.Event) -> bool:
    """Whether ``event`` closes the window held open on the final result.

    Any key but the driving ones, any gamepad button, or closing the window: a
    driving key, d-pad press or stick push typed ahead of the last step must not
    take the result away before the operator has read it.
    """
    if event.type == pygame.KEYDOWN:
        return event.key not in KEY_ACTIONS
    return event.type in (pygame.JOYBUTTONDOWN, pygame.QUIT)
