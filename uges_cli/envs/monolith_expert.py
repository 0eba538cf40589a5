"""Scripted near-optimal expert for ``uges/Monolith-v0``.

Stands in for the human demonstrations of the paper: turn toward the monolith,
then drive at it. It reads the robot's true pose from the env, so it works in
every observation mode.

A turn changes the heading by 1.5 rad (1.25 rad/s for 1.2 s), so a bearing
error of up to half of that cannot be reduced by turning: that is the deadband
within which the expert drives forward. Each candidate action is first checked
with the ideal unicycle model so the expert never drives or turns out of the
arena (the turn arcs move the robot ~8 cm); near a wall facing out it picks the
other turn direction or backs off.
"""

from __future__ import annotations

import math
from typing import Any

from uges_cli.envs.monolith import (
    ACTION_COMMANDS,
    BACKWARD,
    FORWARD,
    LEFT,
    MONOLITH_XY,
    RIGHT,
    SUCCESS_RADIUS,
    X_BOUNDS,
    Y_BOUNDS,
    in_arena,
    unicycle_step,
    wrap_angle,
)

__all__ = ["DEADBAND", "SAFETY_MARGIN", "expert_action", "ScriptedMonolithExpert"]

_TURN_ANGLE = abs(ACTION_COMMANDS[LEFT][1] * ACTION_COMMANDS[LEFT][2])  # 1.5 rad
# Half a turn: inside it, turning would leave the heading error no smaller.
DEADBAND = 0.5 * _TURN_ANGLE
# The physics follows the ideal arc to well under a millimetre; 2 cm of slack
# keeps the safety check robust anyway.
SAFETY_MARGIN = 0.02


def _bearing(x: float, y: float, yaw: float) -> float:
    """Angle of the monolith in the robot frame (0 ahead, positive to the left)."""
    return wrap_angle(math.atan2(MONOLITH_XY[1] - y, MONOLITH_XY[0] - x) - yaw)


def _safe(x: float, y: float, yaw: float, action: int) -> bool:
    """Whether ``action`` ends at the monolith or still inside the arena."""
    nx, ny, _ = unicycle_step(x, y, yaw, action)
    if math.hypot(nx - MONOLITH_XY[0], ny - MONOLITH_XY[1]) <= SUCCESS_RADIUS:
        return True
    return in_arena(nx, ny, margin=SAFETY_MARGIN)


def expert_action(x: float, y: float, yaw: float) -> int:
    """The expert's action for the pose ``(x, y, yaw)``; a pure function.

    Drive forward when the monolith is within ``DEADBAND`` of straight ahead,
    otherwise turn toward it; fall back to the other turn, then to backing up,
    when the preferred action would leave the arena (or come within
    ``SAFETY_MARGIN`` of a bound).
    """
    bearing = _bearing(x, y, yaw)
    toward = LEFT if bearing > 0 else RIGHT
    away = RIGHT if toward == LEFT else LEFT
    if abs(bearing) <= DEADBAND:
        preferences = (FORWARD, toward, away, BACKWARD)
    else:
        preferences = (toward, away, BACKWARD, FORWARD)
    for action in preferences:
        if _safe(x, y, yaw, action):
            return action
    # Only hit within SAFETY_MARGIN of a bound (or outside the arena): take the
    # action that ends deepest inside.
    return max(preferences, key=lambda a: _clearance(*unicycle_step(x, y, yaw, a)[:2]))


def _clearance(x: float, y: float) -> float:
    """Distance from (x, y) to the nearest arena bound (negative outside)."""
    return min(x - X_BOUNDS[0], X_BOUNDS[1] - x, y - Y_BOUNDS[0], Y_BOUNDS[1] - y)


class ScriptedMonolithExpert:
    """Policy object wrapping :func:`expert_action` for an env (wrapped or not).

    ``expert(obs)`` ignores ``obs`` and reads ``env.unwrapped.robot_pose()``, so it
    works with state and camera observations alike.
    """

    def __init__(self, env: Any) -> None:
        self.env = env

    def __call__(self, obs: Any) -> int:
        """Action for the env's current pose (``obs`` is unused)."""
        return expert_action(*self.env.unwrapped.robot_pose())

    def reset(self, seed: int | None = None) -> None:
        """No-op: the expert is stateless and deterministic."""
