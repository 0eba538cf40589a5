"""A human-like demonstrator for ``uges/Monolith-v0``: the scripted expert's plan, driven imperfectly.

``uges collect --policy human-model --human-model plan-follower``; the default model,
:mod:`uges_cli.envs.monolith_operators`, plans without the expert.

The paper's D_H holds human teleoperation (arrow keys, one press per step). The
scripted expert (:mod:`uges_cli.envs.monolith_expert`) is privileged, noiseless
and always succeeds; real operators are none of these. This model keeps the
expert's *intent* (turn toward the monolith, drive at it, keep off the walls)
and adds the errors of a person watching a screen. Per step, in this order:

1. **Perception noise.** The operator judges the robot's heading with a Gaussian
   error (``heading_noise`` rad, redrawn every step), so the plan is the
   expert's action for a slightly wrong pose: paths vary, turns come a step
   early or late.
2. **Reaction delay.** With probability ``delay`` the previous key is pressed
   again instead of the new plan (the operator has not reacted yet): turns and
   straight runs overshoot by a step.
3. **Overshoot.** When the plan changes from turning to driving, with
   probability ``overshoot`` one more turn of the same direction comes first.
4. **Wrong turn.** When the plan is a turn, with probability ``wrong_turn`` the
   other direction is pressed (left/right confused in the egocentric view).
5. **Hesitation.** With probability ``hesitation`` the operator "looks around":
   a turn one way now and the opposite turn next step (about no net rotation,
   two steps spent).
6. **Lapse.** With probability ``lapse`` a spell of inattention starts: FORWARD
   for 3-8 steps whatever happens. Most of the failed episodes come from these
   (driving past the monolith or out of the arena); no check keeps the operator
   inside the arena, unlike the scripted expert.

Each episode draws a *skill* factor (log-normal, sd ``skill_sd``) that scales
all error probabilities, so some episodes are clean and others clumsy. Every
random choice comes from one generator seeded by ``reset(seed)``, so an episode
is reproducible from its seed. The defaults aim at a 90-95% success rate (the
test measures it over 200 seeded episodes); successful episodes take longer
than the scripted expert's and vary more. Like the scripted expert it reads the true pose from the env, so it
works with state and camera observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT
from uges_cli.envs.monolith_expert import expert_action

__all__ = ["HumanModelParams", "HumanModelMonolith"]

_OPPOSITE = {LEFT: RIGHT, RIGHT: LEFT}


@dataclass(frozen=True)
class HumanModelParams:
    """Error rates of the human model (per step, before the episode's skill factor)."""

    heading_noise: float = 0.25
    delay: float = 0.12
    overshoot: float = 0.3
    wrong_turn: float = 0.08
    hesitation: float = 0.04
    lapse: float = 0.06
    skill_sd: float = 0.5


class HumanModelMonolith:
    """Policy object: ``policy(obs) -> action`` with ``reset(seed)`` (see the module docstring).

    Args:
        env: the Monolith env (wrapped or not); its true pose is read each step.
        params: the model's error rates.
    """

    def __init__(self, env: Any, params: HumanModelParams | None = None) -> None:
        self.env = env
        self.params = params or HumanModelParams()
        self.reset(None)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: a fresh generator from ``seed``, a new skill factor, no pending actions."""
        self.rng = np.random.default_rng(seed)
        self.skill = float(np.exp(self.rng.normal(0.0, self.params.skill_sd)))
        self._last: int | None = None
        self._queue: list[int] = []  # actions already decided (the rest of a hesitation or lapse)

    def _p(self, rate: float) -> float:
        return min(1.0, rate * self.skill)

    def __call__(self, obs: Any) -> int:
        """The operator's next key press (``obs`` is unused; the pose comes from the env)."""
        action = self._next()
        self._last = action
        return action

    def _next(self) -> int:
        p, rng = self.params, self.rng
        # The draws below happen every step, in a fixed order, so that one
        # episode's random stream does not depend on which branch was taken.
        x, y, yaw = self.env.unwrapped.robot_pose()
        plan = expert_action(x, y, yaw + rng.normal(0.0, p.heading_noise))
        u = rng.random(5)
        lapse_len = int(rng.integers(3, 9))
        if self._queue:
            return self._queue.pop(0)
        if u[0] < self._p(p.lapse):
            self._queue = [FORWARD] * (lapse_len - 1)
            return FORWARD
        if self._last is not None and u[1] < self._p(p.delay):
            return self._last
        if self._last in (LEFT, RIGHT) and plan in (FORWARD, BACKWARD) and u[2] < self._p(p.overshoot):
            return self._last
        if plan in (LEFT, RIGHT) and u[3] < self._p(p.wrong_turn):
            return _OPPOSITE[plan]
        if u[4] < self._p(p.hesitation):
            look = LEFT if lapse_len % 2 else RIGHT
            self._queue = [_OPPOSITE[look]]
            return look
        return plan
