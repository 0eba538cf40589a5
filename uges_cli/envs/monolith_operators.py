"""Modelled teleoperators for ``uges/Monolith-v0``: several people, each driving by a plan of their own.

The paper's D_H is human teleoperation (arrow keys, one press per step). The
older human model (:mod:`uges_cli.envs.monolith_human`, ``--human-model
plan-follower``) drives the scripted expert's plan with slips, and that same
expert defines the optimum, which favours imitation. The operators here never
ask the expert: each one looks at what a person at the teleop window sees (the
monolith's bearing and distance from the robot, the wall ahead) and steers by
its own rule of thumb (:class:`OperatorStyle`):

* **Steering.** Turn toward the monolith when it is more than
  ``turn_threshold`` off the nose, else drive (*turn-then-drive*); or, with
  ``arc_every`` k, also turn after every k forward presses while it is more
  than ``arc_threshold`` off (*arcing while driving*, a curved path made of
  straight and turning presses). A turn is 1.5 rad, so no threshold below
  0.75 rad would ever let the operator drive.
* **A side of its own.** ``preferred_side`` turns that way whenever the
  monolith is behind (beyond ``behind`` rad), the long way round for half of
  the starts; ``steering_bias`` shifts where the operator thinks the monolith
  is, so it aims beside it and passes it on one side.
* **Stopping to look.** A press is a step, so a pause in time leaves nothing
  in the data; what does is the look it ends with. Once the monolith is
  closer than ``look_distance`` the operator turns away and back (two steps,
  no progress); ``hesitation`` is a pause anywhere that ends in a nudge back
  and forth (BACKWARD, then FORWARD).
* **Errors.** A Gaussian error on the perceived bearing (``heading_noise``),
  the previous key pressed again (``delay``, a late reaction), a turn the
  wrong way (``wrong_turn``; the rule itself recovers on the next presses),
  a spell of FORWARD whatever happens (``lapse``, 3-8 presses), a spell of
  5-10 presses in which the operator has lost the monolith and believes it
  1-3 rad from where it is (``lost``: it took a corner for it, or lost it
  from view) and drives there, a wall ahead not noticed (``wall_blind``;
  noticed walls make the operator turn toward the monolith instead of
  driving). Lost spells and lapses end most failed episodes: out of the
  arena (about 10-16% of episodes), or at the 100-step limit (2-5%).

Each episode draws a skill factor (log-normal, sd ``skill_sd``) that scales the
error probabilities, and every random choice comes from one generator seeded by
``reset(seed)``, drawn in a fixed order every press, so an episode depends on
its seed only. :data:`OPERATORS` holds the calibrated operators and their
measured success rates; :class:`OperatorPool` drives an episode with one of
them, chosen from the episode's seed, and labels it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, MONOLITH_XY, RIGHT, X_BOUNDS, Y_BOUNDS, wrap_angle

__all__ = ["OperatorStyle", "OPERATORS", "Operator", "OperatorPool", "operator_for_seed"]

_TURN = {1: LEFT, -1: RIGHT}  # toward a positive bearing (to the left) is LEFT
_OPPOSITE = {LEFT: RIGHT, RIGHT: LEFT}
#: The stream, beside an episode's own seed, that chooses its operator: the choice does not
#: consume the operator's draws, so an episode of operator X is the same whether X was
#: asked for alone or drawn from a mix.
_CHOICE_STREAM = 0x0FE7A


@dataclass(frozen=True)
class OperatorStyle:
    """One operator's habits: angles in rad, distances in m, rates per press (before the skill factor).

    The defaults are an operator who makes no errors and drives turn-then-drive;
    the module docstring says what each habit does.

    Attributes:
        summary: one line on how this operator drives, for help and dataset descriptions.
        success: its success rate measured over 200 episodes of ``--seed 0`` (the tests hold it near).
    """

    summary: str = "turn-then-drive, no errors"
    success: float = 1.0
    turn_threshold: float = 0.8
    arc_every: int = 0
    arc_threshold: float = 0.4
    preferred_side: int = 0
    behind: float = math.pi
    steering_bias: float = 0.0
    heading_noise: float = 0.0
    look_distance: float = 0.0
    delay: float = 0.0
    wrong_turn: float = 0.0
    hesitation: float = 0.0
    lapse: float = 0.0
    lost: float = 0.0
    wall_margin: float = 0.25
    wall_blind: float = 0.0
    skill_sd: float = 0.0


#: The modelled operators, by the name their episodes are labelled with (``operator``): each
#: name says what one notices first watching it drive. The error rates were tuned until each
#: success rate over 200 seeded episodes landed in 75-90%, spread over that band.
OPERATORS: dict[str, OperatorStyle] = {
    "careful": OperatorStyle(
        summary="turns until the monolith is ahead, then drives; stops to look around at 0.8 m",
        success=0.885,
        turn_threshold=0.8, heading_noise=0.12, look_distance=0.8, delay=0.06, wrong_turn=0.03,
        hesitation=0.02, lapse=0.05, lost=0.075, wall_blind=0.5, skill_sd=0.4),
    "quick": OperatorStyle(
        summary="arcs while driving, a turn after every two forward presses; corrects late, reacts late",
        success=0.815,
        turn_threshold=1.2, arc_every=2, arc_threshold=0.45, heading_noise=0.2, delay=0.12, wrong_turn=0.03,
        hesitation=0.0, lapse=0.1, lost=0.08, wall_blind=0.6, skill_sd=0.5),
    "hesitant": OperatorStyle(
        summary="turns left whenever the monolith is behind, aims left of it, pauses and nudges, "
                "confuses left and right",
        success=0.795,
        turn_threshold=0.9, preferred_side=1, behind=1.6, steering_bias=0.3, heading_noise=0.2, delay=0.08,
        wrong_turn=0.08, hesitation=0.08, lapse=0.07, lost=0.065, wall_blind=0.6, skill_sd=0.5),
}


def _wall_ahead(x: float, y: float, yaw: float) -> float:
    """Distance from (x, y) along the heading to the arena's bound (what the teleop window shows ahead)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hits = []
    if c > 1e-9:
        hits.append((X_BOUNDS[1] - x) / c)
    elif c < -1e-9:
        hits.append((X_BOUNDS[0] - x) / c)
    if s > 1e-9:
        hits.append((Y_BOUNDS[1] - y) / s)
    elif s < -1e-9:
        hits.append((Y_BOUNDS[0] - y) / s)
    return max(0.0, min(hits))


class Operator:
    """One modelled operator as a policy: ``policy(obs) -> action`` with ``reset(seed)`` (see the module docstring).

    Args:
        env: the Monolith env (wrapped or not); the robot's pose is read each press,
            and only what a person sees is made of it (bearing, distance, wall ahead).
        style: the operator's habits.
    """

    def __init__(self, env: Any, style: OperatorStyle) -> None:
        self.env = env
        self.style = style
        self.reset(None)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: a fresh generator from ``seed``, a new skill factor, nothing pending."""
        self.rng = np.random.default_rng(seed)
        self.skill = float(np.exp(self.rng.normal(0.0, self.style.skill_sd)))
        self._last: int | None = None
        self._queue: list[int] = []  # presses already decided (the rest of a look, nudge or lapse)
        self._forward_run = 0  # forward presses since the last other one (when an arcing operator turns)
        self._looked = False
        self._lost_for = 0  # presses left of a spell in which the operator has lost the monolith
        self._lost_offset = 0.0  # where it then believes the monolith is, relative to the truth

    def _p(self, rate: float) -> float:
        return min(1.0, rate * self.skill)

    def __call__(self, obs: Any) -> int:
        """The operator's next key press (``obs`` is unused; what it sees comes from the env's pose)."""
        action = self._next()
        self._forward_run = self._forward_run + 1 if action == FORWARD else 0
        self._last = action
        return action

    def _next(self) -> int:
        s, rng = self.style, self.rng
        x, y, yaw = self.env.unwrapped.robot_pose()
        bearing = wrap_angle(math.atan2(MONOLITH_XY[1] - y, MONOLITH_XY[0] - x) - yaw)
        distance = math.hypot(MONOLITH_XY[0] - x, MONOLITH_XY[1] - y)
        # Every draw happens every press, in this order, so that an episode's random
        # stream does not depend on which branch was taken.
        seen = wrap_angle(bearing + s.steering_bias + rng.normal(0.0, s.heading_noise))
        u = rng.random(6)
        lapse_len = int(rng.integers(3, 9))
        lost_offset = float(rng.uniform(1.0, math.pi) * rng.choice((-1.0, 1.0)))
        if self._lost_for:
            self._lost_for -= 1
            seen = wrap_angle(seen + self._lost_offset)
        elif u[5] < self._p(s.lost):
            self._lost_for, self._lost_offset = lapse_len + 2, lost_offset
        if self._queue:
            return self._queue.pop(0)
        if u[0] < self._p(s.lapse):
            self._queue = [FORWARD] * (lapse_len - 1)
            return FORWARD
        if self._last is not None and u[1] < self._p(s.delay):
            return self._last
        toward = _TURN[1 if seen >= 0 else -1]
        if distance < s.look_distance and not self._looked:
            self._looked = True
            self._queue = [toward]
            return _OPPOSITE[toward]
        if u[2] < self._p(s.hesitation):
            self._queue = [FORWARD]
            return BACKWARD
        plan = self._plan(seen, toward)
        if plan == FORWARD and _wall_ahead(x, y, yaw) < s.wall_margin and u[3] >= self._p(s.wall_blind):
            plan = toward  # a wall fills the view: turn toward the monolith rather than drive on
        if plan != FORWARD and u[4] < self._p(s.wrong_turn):
            return _OPPOSITE[plan]
        return plan

    def _plan(self, seen: float, toward: int) -> int:
        """The operator's rule of thumb for the perceived bearing ``seen``: a turn or FORWARD."""
        s = self.style
        if s.preferred_side and abs(seen) > s.behind:
            return _TURN[s.preferred_side]
        if abs(seen) > s.turn_threshold:
            return toward
        if s.arc_every and abs(seen) > s.arc_threshold and self._forward_run >= s.arc_every:
            return toward
        return FORWARD


def operator_for_seed(names: Sequence[str], seed: int | None) -> str:
    """The operator (one of ``names``) who drives the episode seeded ``seed``: uniform, from that seed alone."""
    if len(names) == 1:
        return names[0]
    seq = np.random.SeedSequence(None if seed is None else [int(seed), _CHOICE_STREAM])
    return names[int(np.random.default_rng(seq).integers(len(names)))]


class OperatorPool:
    """Several operators taking turns: each episode is driven by one, chosen from its seed, and labelled.

    Args:
        env: the Monolith env.
        names: keys of :data:`OPERATORS` (default all of them).

    Raises:
        ValueError: no operator, or an unknown one.
    """

    def __init__(self, env: Any, names: Sequence[str] | None = None) -> None:
        self.names = tuple(OPERATORS if names is None else names)
        unknown = [n for n in self.names if n not in OPERATORS]
        if unknown or not self.names:
            raise ValueError(f"operators must be some of {', '.join(OPERATORS)}, got {list(self.names)}")
        self.operators = {n: Operator(env, OPERATORS[n]) for n in self.names}
        self.current = self.operators[self.names[0]]

    def reset(self, seed: int | None = None) -> None:
        """Start an episode with the operator :func:`operator_for_seed` picks for ``seed``."""
        self.current = self.operators[operator_for_seed(self.names, seed)]
        self.current.reset(seed)

    def __call__(self, obs: Any) -> int:
        """The current operator's next key press."""
        return self.current(obs)

    def episode_labels(self, seed: int | None) -> dict[str, str]:
        """The labels of the episode seeded ``seed``: ``{"operator": name}``."""
        return {"operator": operator_for_seed(self.names, seed)}
