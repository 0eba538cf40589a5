"""Policies that collect data: ``random`` and ``scripted`` (later ``soa``, ``human``).

A collection policy is a callable ``policy(obs) -> action`` with ``reset(seed)``,
called once before each episode so that a seeded episode is reproducible.
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym

from uges_cli.envs import MONOLITH_ID
from uges_cli.errors import UsageError

#: Policies ``uges collect --policy`` knows, with a line each for --help and errors.
COLLECT_POLICIES = {
    "random": "uniformly random actions",
    "scripted": "the scripted near-optimal expert (Monolith only), a stand-in for human demos",
}


class Policy(Protocol):
    """What ``collect`` needs from a policy."""

    def reset(self, seed: int | None = None) -> None: ...

    def __call__(self, obs: Any) -> Any: ...


class RandomPolicy:
    """Uniform actions from the env's action space, seeded per episode."""

    def __init__(self, env: gym.Env):
        self.space = env.action_space

    def reset(self, seed: int | None = None) -> None:
        self.space.seed(seed)

    def __call__(self, obs: Any) -> Any:
        return self.space.sample()


def make_policy(name: str, env: gym.Env) -> Policy:
    """Build the collection policy ``name`` for ``env``.

    Raises:
        UsageError: unknown policy, or none of that kind for this env.
    """
    if name == "random":
        return RandomPolicy(env)
    if name == "scripted":
        if env.spec is None or env.spec.id != MONOLITH_ID:
            raise UsageError(f"there is no scripted policy for {env.spec.id if env.spec else 'this env'}; "
                             f"it exists for {MONOLITH_ID}")
        from uges_cli.envs.monolith_expert import ScriptedMonolithExpert

        return ScriptedMonolithExpert(env)
    known = ", ".join(COLLECT_POLICIES)
    raise UsageError(f"unknown policy {name!r} (known: {known})")
