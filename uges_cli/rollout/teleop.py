"""The human demonstration recorder behind ``uges collect --policy human``.

A pygame window shows the operator the robot's camera, a top-down view of the
arena and a status panel; every key press is one env step (the task is
step-based: OffWorld Gym's own teleop mapped one arrow press to one action).
With ``device="gamepad"`` (``--device gamepad``) a gamepad drives instead: one
d-pad press or left-stick push is one step, B discards, Y re-records, Back quits
(:mod:`uges_cli.rollout.teleop_input` reads both devices; the keys below still work).

Keys:

* arrows or WASD: LEFT / RIGHT / FORWARD / BACKWARD (one press = one step;
  key repeat is off, so holding a key does not step again);
* Backspace or Delete: discard the episode in progress and start a new one
  from a new start pose;
* R: re-record: discard the episode in progress and start again from the same
  start pose (same reset seed);
* Esc or Q (or closing the window): quit, keeping every completed episode; the
  episode in progress is dropped.

When the last episode asked for is kept, the window stays open on the result
until the operator presses a key that does not drive (or a gamepad button, or
closes it); ``hold=False`` (``--no-hold``) closes it at once.

An episode that ends (monolith reached, arena left, or the 100-step limit) is
kept, successful or not, as ``Episode(source="human", extra={"operator": ...})``.
Kept episodes are yielded one at a time, so they stream into
:func:`uges_cli.data.minari_write.write_dataset`, and quitting writes what was kept.

Why not ``gymnasium.utils.play``: its ``play()`` steps once per *frame* while a
key is held (with a no-op when none is), resets by itself at the end of an
episode, shows a single ``env.render()`` frame, and has no hook to discard or
re-record an episode; and importing the module switches matplotlib to the TkAgg
backend as a side effect. A step-based recorder needs none of the frame loop,
so this module keeps only what is the same (pygame for the window and the
KEYDOWN events, the ``keys -> action`` table) and runs a small event loop that
blocks on ``pygame.event.wait()``: no busy polling, no frame rate.

The views are drawn with ``mujoco.Renderer`` on the env's own model and data
(cameras ``ego`` and ``top``), not with ``render_mode="rgb_array"``: that would
put ``render_mode`` into the env spec recorded in the dataset. So the camera is
shown at a readable size whatever the observation mode; in image modes the
observation itself (what the agent will learn from) is shown beside it.

On an X server with Mesa, SDL's window surface is kept in software
(``SDL_FRAMEBUFFER_ACCELERATION=0`` while the window is open): an accelerated
one would open a GLX context beside MuJoCo's EGL one, and Mesa aborts the
process with ``BadAccess ... X_GLXMakeCurrent``. SDL's dummy driver never shows
this, so the tests also drive the recorder under Xvfb with real key events.

Testing headless: set ``SDL_VIDEODRIVER=dummy`` and give an event source, a
callable ``source(status) -> iterable of pygame events`` that replaces
``pygame.event.wait()``. ``record_demonstrations(event_source=...)`` takes one
directly; :data:`EVENT_SOURCE`, when set, is used by every recorder that gets
none (this is how CLI tests drive ``uges collect --policy human``; it is not
meant for anything else).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame prints a banner on stdout otherwise

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pygame  # noqa: E402

from uges_cli.data.episodes import Episode  # noqa: E402
from uges_cli.envs.make import max_episode_steps  # noqa: E402
from uges_cli.envs.monolith import MONOLITH_XY, Action, wrap_angle  # noqa: E402
from uges_cli.envs.renderers import make_renderer  # noqa: E402
from uges_cli.errors import UgesError, UsageError  # noqa: E402
from uges_cli.rollout.core import EpisodeRecorder, SuccessRule, episode_seed  # noqa: E402
from uges_cli.rollout.teleop_input import (  # noqa: E402
    DISCARD,
    DISCARD_KEYS,
    GAMEPAD_HELP,
    HOLD_HELP,
    KEY_ACTIONS,
    KEY_HELP,
    QUIT,
    QUIT_KEYS,
    RERECORD,
    RERECORD_KEYS,
    Gamepad,
    Keyboard,
    check_device,
    controls_help,
    ends_hold,
    open_gamepad,
)

__all__ = [
    "KEY_ACTIONS",
    "DISCARD_KEYS",
    "RERECORD_KEYS",
    "QUIT_KEYS",
    "KEY_HELP",
    "GAMEPAD_HELP",
    "HOLD_HELP",
    "VIEW_PIXELS",
    "EVENT_SOURCE",
    "TeleopStatus",
    "TeleopSummary",
    "check_display",
    "key_event",
    "record_demonstrations",
]

#: Side of each view at ``window_scale=1``, in screen pixels.
VIEW_PIXELS = 256
_MAX_SCALE = 4.0
_MIN_WIDTH = 560
# SDL's software framebuffer for the window surface (see _Window.__init__).
_SDL_SOFTWARE = {"SDL_FRAMEBUFFER_ACCELERATION": "0"}
# Cameras of the Monolith model (uges_cli/envs/assets/monolith.xml).
_EGO_CAMERA, _TOP_CAMERA = "ego", "top"

EventSource = Callable[["TeleopStatus"], Iterable[pygame.event.Event]]
#: Event source used when a recorder is given none (tests set it; ``None`` = the keyboard).
EVENT_SOURCE: EventSource | None = None


def check_display() -> None:
    """Fail early, with a hint, when there is no screen for the teleop window.

    On Linux and other X11/Wayland systems a window needs ``DISPLAY`` or
    ``WAYLAND_DISPLAY``; an explicit ``SDL_VIDEODRIVER`` (e.g. ``dummy`` in
    tests) is trusted as is. macOS and Windows always have a display.

    Raises:
        UgesError: no display.
    """
    if sys.platform in ("darwin", "win32") or os.environ.get("SDL_VIDEODRIVER"):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UgesError(
            "no display for the teleop window (DISPLAY and WAYLAND_DISPLAY are unset); run it where there "
            "is a screen, or use --policy scripted for demonstrations without a person"
        )


def key_event(key: int) -> pygame.event.Event:
    """A KEYDOWN event for ``key`` (``pygame.K_...``), as an event source returns them."""
    return pygame.event.Event(pygame.KEYDOWN, key=key, mod=0, unicode="", scancode=0)


@dataclass
class TeleopStatus:
    """Where a recording session stands: what the window shows and an event source may read.

    Attributes:
        env: the env being driven (``env.unwrapped.robot_pose()`` is the true pose).
        operator: who is driving.
        attempt: number of the current attempt (0-based; every start, kept or not, counts).
        step: steps taken in the current attempt.
        kept: completed episodes kept so far.
        successful: how many of them succeeded.
        target: episodes (``target_kind="episodes"``) or successful episodes wanted.
        target_kind: ``"episodes"`` or ``"successful"``.
        discarded: attempts thrown away with Backspace/Delete.
        re_recorded: attempts restarted with R.
        message: the last thing that happened, for the window.
        device: ``"keyboard"`` or ``"gamepad"`` (which controls the window lists).
        holding: the session is over and the window holds the result until a key (see ``hold``).
    """

    env: gym.Env
    operator: str
    target: int
    target_kind: str
    device: str = "keyboard"
    holding: bool = False
    attempt: int = 0
    step: int = 0
    kept: int = 0
    successful: int = 0
    discarded: int = 0
    re_recorded: int = 0
    message: str = "drive to the monolith"


@dataclass
class TeleopSummary:
    """What happened in a session, for the manifest (filled in while recording)."""

    kept: int = 0
    successful: int = 0
    discarded: int = 0
    re_recorded: int = 0
    attempts: int = 0
    quit_early: bool = False
    steps: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in vars(self).items() if k != "extra"} | self.extra


def _wait_for_events(status: TeleopStatus) -> list[pygame.event.Event]:
    # Block until something happens (no frame loop), then take whatever else queued up.
    return [pygame.event.wait(), *pygame.event.get()]


class _Window:
    """The pygame window: camera, top-down view, the observation in image modes, a status panel."""

    def __init__(self, env: gym.Env, operator: str, scale: float, device: str = "keyboard"):
        base = env.unwrapped
        self.model, self.data = base.model, base.data
        self.obs_mode = getattr(base, "obs_mode", "state")
        self.px = max(32, round(VIEW_PIXELS * scale))
        # The env sized its offscreen framebuffer for its own frames; render at most
        # that large and let pygame scale up, rather than resize the env's model.
        vis = self.model.vis.global_
        render_px = min(self.px, int(vis.offwidth), int(vis.offheight))
        self._renderers = {cam: make_renderer(self.model, render_px) for cam in (_EGO_CAMERA, _TOP_CAMERA)}
        self.panels = [("camera", _EGO_CAMERA), ("top-down", _TOP_CAMERA)]
        if self.obs_mode in ("rgb", "rgbd"):
            self.panels.append(("observation: rgb", "obs_rgb"))
        if self.obs_mode in ("depth", "rgbd"):
            self.panels.append(("observation: depth", "obs_depth"))
        # MuJoCo's renderer holds a GL context (EGL by default); an SDL window surface
        # with framebuffer acceleration creates a second, GLX one on the same X
        # display, and Mesa then aborts the process with "BadAccess X_GLXMakeCurrent".
        # The views are blitted numpy frames, so SDL's software framebuffer costs nothing.
        self._saved_env = {k: os.environ.get(k) for k in _SDL_SOFTWARE}
        os.environ.update(_SDL_SOFTWARE)
        pygame.display.init()
        pygame.font.init()
        self.font = pygame.font.Font(None, max(14, round(20 * min(scale, 1.5))))
        self.line = self.font.get_linesize()
        self.gap = 6
        width = len(self.panels) * (self.px + self.gap) + self.gap
        self.width = max(width, _MIN_WIDTH)  # room for the key help
        # Room for the status text at its longest (wrapped to the window's width), so
        # nothing is ever cut at the edge, whatever the numbers or the operator's name.
        self.text_lines = len(self._wrap(_longest_status(env, operator, device)))
        height = self.line + self.px + self.gap + self.text_lines * self.line + 2 * self.gap
        self.screen = pygame.display.set_mode((self.width, height))
        #: Each line of text of the last draw and where it went (all inside the window).
        self.drawn_text: list[tuple[str, pygame.Rect]] = []
        pygame.display.set_caption(f"uges teleop: {operator}")
        pygame.key.set_repeat()  # off: one press is one step, holding a key does not repeat

    def _camera(self, cam: str) -> np.ndarray:
        r = self._renderers[cam]
        r.update_scene(self.data, camera=cam)
        return r.render()  # [H, W, 3] uint8

    def _surface(self, rgb: np.ndarray, smooth: bool) -> pygame.Surface:
        rgb = np.ascontiguousarray(rgb)
        surf = pygame.image.frombuffer(rgb.tobytes(), (rgb.shape[1], rgb.shape[0]), "RGB")
        if surf.get_size() == (self.px, self.px):
            return surf
        # Camera frames are smoothed; observations keep their pixels visible (the agent's view).
        return (pygame.transform.smoothscale if smooth else pygame.transform.scale)(surf, (self.px, self.px))

    def _panel_image(self, key: str, obs: np.ndarray) -> pygame.Surface:
        if key in (_EGO_CAMERA, _TOP_CAMERA):
            return self._surface(self._camera(key), smooth=True)
        if key == "obs_rgb":
            return self._surface(obs[:3].transpose(1, 2, 0), smooth=False)  # CHW -> HWC
        depth = obs[-1]  # depth is the last plane in depth and rgbd modes
        return self._surface(np.repeat(depth[:, :, None], 3, axis=2), smooth=False)

    def _wrap(self, lines: list[tuple[list[str], tuple[int, int, int]]]) -> list[tuple[str, tuple[int, int, int]]]:
        """Lay out ``(fields, colour)`` lines to the window's width: fields stay whole where they fit."""
        room = self.width - 2 * self.gap
        out = []
        for fields, colour in lines:
            current = ""
            for f in fields:
                joined = f"{current}{_FIELD_SEP}{f}" if current else f
                if self.font.size(joined)[0] <= room:
                    current = joined
                    continue
                if current:
                    out.append((current, colour))
                current = f
                while self.font.size(current)[0] > room:  # one field wider than the window: break it
                    cut = len(current) - 1
                    while cut > 1 and self.font.size(current[:cut])[0] > room:
                        cut -= 1
                    out.append((current[:cut], colour))
                    current = current[cut:]
            out.append((current, colour))
        return out

    def draw(self, status: TeleopStatus, obs: np.ndarray) -> None:
        """Redraw everything for the current state."""
        lines = self._wrap(_status_lines(status, status.env.unwrapped.robot_pose(), max_episode_steps(status.env)))
        if len(lines) > self.text_lines:  # longer than foreseen: grow the window rather than cut text
            self.text_lines = len(lines)
            height = self.line + self.px + self.gap + self.text_lines * self.line + 2 * self.gap
            self.screen = pygame.display.set_mode((self.width, height))
        self.screen.fill((24, 24, 28))
        grey = _GREY
        for i, (title, key) in enumerate(self.panels):
            x = self.gap + i * (self.px + self.gap)
            self.screen.blit(self.font.render(title, True, grey), (x, 2))
            self.screen.blit(self._panel_image(key, obs), (x, self.line))
        y = self.line + self.px + self.gap
        self.drawn_text = []
        for text, colour in lines:
            self.drawn_text.append((text, self.screen.blit(self.font.render(text, True, colour), (self.gap, y))))
            y += self.line
        pygame.display.flip()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        pygame.display.quit()
        for k, v in self._saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_WHITE, _GREY, _ACCENT = (235, 235, 235), (160, 160, 170), (255, 200, 80)
_FIELD_SEP = "   "


def _status_lines(status: TeleopStatus, pose: tuple[float, float, float],
                  limit: int) -> list[tuple[list[str], tuple[int, int, int]]]:
    """The status panel's text as ``(fields, colour)`` lines; fields are wrapped as units."""
    x0, y0, yaw = pose
    dx, dy = MONOLITH_XY[0] - x0, MONOLITH_XY[1] - y0
    bearing = math.degrees(wrap_angle(math.atan2(dy, dx) - yaw))
    return [
        ([f"operator {status.operator}", f"attempt {status.attempt + 1}",
          f"kept {status.kept} ({status.successful} successful)", f"target {status.target} {status.target_kind}"],
         _WHITE),
        ([f"step {status.step}/{limit}", f"x {x0:+.2f} m", f"y {y0:+.2f} m", f"yaw {math.degrees(yaw):+.0f} deg",
          f"distance {math.hypot(dx, dy):.2f} m", f"monolith {abs(bearing):.0f} deg {'left' if bearing > 0 else 'right'}"],
         _WHITE),
        ([status.message], _ACCENT),
        *([([f"done: {status.kept} episodes kept ({status.successful} successful)", HOLD_HELP], _ACCENT)]
          if status.holding else []),
        ([""], _WHITE),
        *(([f"{k}: {v}"], _GREY) for k, v in controls_help(status.device).items()),
    ]


def _longest_status(env: gym.Env, operator: str, device: str) -> list[tuple[list[str], tuple[int, int, int]]]:
    """The status text with every number at its widest (and the hold line), to size the window once."""
    limit = max_episode_steps(env)
    big = 10**5 - 1
    status = TeleopStatus(env=env, operator=operator, target=big, target_kind="successful", attempt=big,
                          step=limit, kept=big, successful=big, device=device, holding=True,
                          message=f"episode {big} kept: no success in {limit} steps")
    return _status_lines(status, (-88.88, -88.88, -math.pi * 179 / 180), limit)


# What an attempt ended with.
_KEPT, _DISCARD, _RERECORD, _QUIT = "kept", DISCARD, RERECORD, QUIT


def record_demonstrations(
    env: gym.Env,
    *,
    operator: str,
    seed: int = 0,
    success_rule: SuccessRule | None = None,
    episodes: int | None = None,
    successful: int | None = None,
    window_scale: float = 1.0,
    device: str = "keyboard",
    hold: bool = True,
    event_source: EventSource | None = None,
    summary: TeleopSummary | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> Iterator[Episode]:
    """Open the teleop window and yield each episode the operator completes.

    Stops when ``episodes`` episodes are kept or ``successful`` of them succeeded
    (give exactly one), or when the operator quits (Esc/Q/closing the window),
    keeping what was completed. Attempt ``a`` resets with ``episode_seed(seed, a)``;
    a re-record (R) reuses its attempt's seed.

    Args:
        env: a ``uges/Monolith-v0`` env (any observation mode).
        operator: the operator's name, stored in every episode's ``extra``.
        seed: base seed of the start poses.
        success_rule: decides success (Monolith: reaching the monolith).
        episodes, successful: when to stop.
        window_scale: size of the views (1.0 = 256-pixel views).
        device: ``"keyboard"``, or ``"gamepad"``: the first gamepad pygame sees
            drives (:mod:`uges_cli.rollout.teleop_input`); the keys work with both.
        hold: once the target is reached, keep the window on the result until the
            operator presses a key that does not drive, a gamepad button, or closes it.
        event_source: replaces the event queue (see the module docstring);
            default :data:`EVENT_SOURCE`, else the queue.
        summary: filled in with the session's counts as it goes.
        on_episode: called with each kept episode.

    Raises:
        UgesError: the operator quit before completing any episode (nothing is
            yielded, so nothing is written), or no gamepad is connected.
        UsageError: bad arguments.
    """
    if (episodes is None) == (successful is None):
        raise UsageError("give exactly one of episodes and successful")
    if not 0 < window_scale <= _MAX_SCALE:
        raise UsageError(f"--window-scale must be in (0, {_MAX_SCALE:g}], got {window_scale}")
    if not isinstance(env.action_space, gym.spaces.Discrete) or env.action_space.n != len(Action):
        raise UsageError(f"the teleop recorder drives the four Monolith actions; this env has {env.action_space}")
    check_device(device)
    rule = success_rule or SuccessRule()
    summary = summary if summary is not None else TeleopSummary()
    source = event_source or EVENT_SOURCE or _wait_for_events
    target = episodes if episodes is not None else successful
    status = TeleopStatus(env=env, operator=operator, target=int(target), device=device,
                          target_kind="episodes" if episodes is not None else "successful")

    def done() -> bool:
        return status.kept >= target if episodes is not None else status.successful >= target

    pad = open_gamepad() if device == "gamepad" else None  # before the window: no pad, no window
    reader = Gamepad(pad.get_instance_id()) if pad is not None else Keyboard()
    summary.extra["device"] = device
    if pad is not None:
        summary.extra["gamepad"] = pad.get_name()
    window = _Window(env, operator, window_scale, device)
    try:
        seed_index = 0
        obs = None
        while not done():
            outcome, ep, obs = _record_attempt(env, window, status, source, reader, episode_seed(seed, seed_index),
                                               rule)
            summary.attempts += 1
            status.attempt += 1
            if outcome == _RERECORD:
                status.re_recorded += 1
                summary.re_recorded += 1
                status.message = "re-recording the same start"
                continue  # same seed_index: same start pose
            seed_index += 1
            if outcome == _DISCARD:
                status.discarded += 1
                summary.discarded += 1
                status.message = "episode discarded; new start"
                continue
            if outcome == _QUIT:
                summary.quit_early = True
                if status.kept == 0:
                    raise UgesError("teleop quit before any episode was completed; nothing was written")
                return
            assert ep is not None
            status.kept += 1
            status.successful += int(bool(ep.success))
            summary.kept, summary.successful = status.kept, status.successful
            summary.steps += ep.length
            status.message = (f"episode {status.kept} kept: "
                              f"{'success' if ep.success else 'no success'} in {ep.length} steps")
            if on_episode is not None:
                on_episode(ep)
            yield ep
        if hold:
            _hold(window, status, source, obs)
    finally:
        window.close()
        if pad is not None:
            pad.quit()


def _hold(window: _Window, status: TeleopStatus, source: EventSource, obs: np.ndarray) -> None:
    """Show the final result until the operator dismisses it (:func:`~uges_cli.rollout.teleop_input.ends_hold`)."""
    status.holding = True  # the window adds the session's count and how to close it
    while True:
        window.draw(status, obs)
        if any(ends_hold(event) for event in source(status)):
            return


def _record_attempt(
    env: gym.Env,
    window: _Window,
    status: TeleopStatus,
    source: EventSource,
    reader: Keyboard,
    seed: int,
    rule: SuccessRule,
) -> tuple[str, Episode | None, np.ndarray]:
    """One attempt from ``env.reset(seed=seed)`` until it ends, or a discard/re-record/quit command.

    Returns:
        What ended it, the episode (when kept) and the last observation.
    """
    obs, info = env.reset(seed=seed)
    rec = EpisodeRecorder(env, obs, seed, first_info=info)
    status.step = 0
    while True:
        window.draw(status, obs)
        events = iter(source(status))
        for event in events:
            # Key releases, mouse and window events, other pads' input: nothing to do but redraw.
            command = reader.command(event)
            if command is None:
                continue
            if command in (_QUIT, _DISCARD, _RERECORD):
                return command, None, obs
            obs, reward, terminated, truncated, info = env.step(command)
            obs = np.asarray(obs)
            done = rec.add(command, obs, reward, terminated, truncated, info)
            status.step = rec.t
            if done:
                # Any input left in this batch is dropped: it was typed before the operator
                # saw the next start pose. The reader still sees it, so a d-pad or stick
                # released in it counts as released.
                for rest in events:
                    reader.command(rest)
                return _KEPT, rec.episode("human", rule, extra={"operator": status.operator}), obs
