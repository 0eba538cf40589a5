"""Scripted near-optimal expert for ``uges/Monolith-v0``.

Stands in for the human demonstrations of the paper: turn toward the monolith,
then drive at it. It reads the robot's true pose from the env, so it works in
every observation mode.

How it decides: a two-action lookahead with the ideal unicycle model
(:func:`~uges_cli.envs.monolith.unicycle_step`, which the physics follows to
well under a millimetre), scoring each leaf with an estimate of the steps still
needed (turns to bring the monolith into the deadband, then forward steps).
The deadband is half a turn: a turn changes the heading by 1.5 rad, so a
bearing error below 0.75 rad cannot be reduced by turning. Sequences that would
leave the arena are discarded, which is what makes it back off or turn the
other way when it starts near a wall facing out. The turn arcs themselves
advance the robot ~8 cm (more than a 6 cm forward step), and the lookahead uses
that; a plain "turn until within the deadband, then drive" rule takes ~13%
more steps, while the pure lookahead is within ~1% of a breadth-first-search
optimum on seeded spawns (this one, preferring to drive straight on near-ties,
within ~3%).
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

__all__ = ["DEADBAND", "FORWARD_SLACK", "LOOKAHEAD", "SAFETY_MARGIN", "expert_action", "ScriptedMonolithExpert"]

_TURN_ANGLE = abs(ACTION_COMMANDS[LEFT][1] * ACTION_COMMANDS[LEFT][2])  # 1.5 rad
_FORWARD_STEP = abs(ACTION_COMMANDS[FORWARD][0] * ACTION_COMMANDS[FORWARD][2])  # 0.06 m
# Half a turn: inside it, turning would leave the heading error no smaller.
DEADBAND = 0.5 * _TURN_ANGLE
# Slack kept from the bounds when checking that a planned move stays inside
# (the physics matches the ideal arcs far more closely than this).
SAFETY_MARGIN = 0.02
# Actions looked ahead. Two is within ~1% of optimal here; deeper adds nothing.
LOOKAHEAD = 2
# Tie-break order: prefer driving straight, then turning, then backing up.
_PREFERENCE = (FORWARD, LEFT, RIGHT, BACKWARD)
# Because a turn arc covers more ground than a forward step, the pure optimum
# zig-zags with turns even when nearly on course. Driving straight whenever it
# costs at most a quarter step more (by the estimate) looks more like a human
# driver and lengthens episodes by only ~2% (12.9 vs 12.6 steps on average).
FORWARD_SLACK = 0.25


def _bearing(x: float, y: float, yaw: float) -> float:
    """Angle of the monolith in the robot frame (0 ahead, positive to the left)."""
    return wrap_angle(math.atan2(MONOLITH_XY[1] - y, MONOLITH_XY[0] - x) - yaw)


def _distance(x: float, y: float) -> float:
    return math.hypot(x - MONOLITH_XY[0], y - MONOLITH_XY[1])


def _steps_to_go(x: float, y: float, yaw: float) -> float:
    """Rough number of actions still needed from a pose (the leaf score)."""
    error = abs(_bearing(x, y, yaw))
    turns = 0 if error <= DEADBAND else math.ceil((error - DEADBAND) / _TURN_ANGLE)
    return turns + max(0.0, _distance(x, y) - SUCCESS_RADIUS) / _FORWARD_STEP


def _cost(x: float, y: float, yaw: float, action: int, depth: int) -> float:
    """Estimated actions to success if ``action`` is taken now (inf if it exits)."""
    nx, ny, nyaw = unicycle_step(x, y, yaw, action)
    if _distance(nx, ny) <= SUCCESS_RADIUS:
        return 1.0
    if not in_arena(nx, ny, margin=SAFETY_MARGIN):
        return math.inf
    if depth <= 1:
        return 1.0 + _steps_to_go(nx, ny, nyaw)
    return 1.0 + min(_cost(nx, ny, nyaw, a, depth - 1) for a in _PREFERENCE)


def _clearance(x: float, y: float) -> float:
    """Distance from (x, y) to the nearest arena bound (negative outside)."""
    return min(x - X_BOUNDS[0], X_BOUNDS[1] - x, y - Y_BOUNDS[0], Y_BOUNDS[1] - y)


def expert_action(x: float, y: float, yaw: float) -> int:
    """The expert's action for the pose ``(x, y, yaw)``; a pure function.

    Picks the first action of the best ``LOOKAHEAD``-action sequence under the
    ideal motion model (FORWARD when within ``FORWARD_SLACK`` of the best),
    never one that leaves the arena.
    """
    costs = [_cost(x, y, yaw, a, LOOKAHEAD) for a in _PREFERENCE]
    best = min(costs)
    if math.isinf(best):
        # Only within SAFETY_MARGIN of a bound (or outside the arena): take the
        # action that ends deepest inside.
        return max(_PREFERENCE, key=lambda a: _clearance(*unicycle_step(x, y, yaw, a)[:2]))
    if costs[0] <= best + FORWARD_SLACK:  # costs[0] is FORWARD's
        return FORWARD
    return _PREFERENCE[costs.index(best)]  # first minimum = tie-break order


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
