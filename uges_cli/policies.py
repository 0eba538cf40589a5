"""Policies that collect data: ``random``, ``scripted`` and ``human`` (later ``soa``).

A collection policy is a callable ``policy(obs) -> action`` with ``reset(seed)``,
called once before each episode so that a seeded episode is reproducible.

``human`` is the exception: a person can discard, re-record or stop an episode,
which a per-step callable cannot express, so it is not made by
:func:`make_policy`; :func:`uges_cli.teleop.record_demonstrations` runs its own
episodes, and :func:`check_policy_env` tells whether an env has it.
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
    "human": "a person drives with the keyboard in a window (Monolith only; needs a display)",
}
#: Policies that exist only for Monolith (they read its true pose or drive its four actions).
MONOLITH_ONLY = ("scripted", "human")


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


def check_policy_env(name: str, env: gym.Env) -> None:
    """Raise UsageError when policy ``name`` does not exist for ``env``."""
    if name in MONOLITH_ONLY and (env.spec is None or env.spec.id != MONOLITH_ID):
        raise UsageError(f"there is no {name} policy for {env.spec.id if env.spec else 'this env'}; "
                         f"it exists for {MONOLITH_ID}")


def make_policy(name: str, env: gym.Env) -> Policy:
    """Build the collection policy ``name`` for ``env``.

    Raises:
        UsageError: unknown policy, ``human`` (see the module docstring), or
            none of that kind for this env.
    """
    if name == "random":
        return RandomPolicy(env)
    if name == "human":
        check_policy_env(name, env)
        raise UsageError("the human policy is not a per-step callable; use uges_cli.teleop.record_demonstrations")
    if name == "scripted":
        check_policy_env(name, env)
        from uges_cli.envs.monolith_expert import ScriptedMonolithExpert

        return ScriptedMonolithExpert(env)
    known = ", ".join(COLLECT_POLICIES)
    raise UsageError(f"unknown policy {name!r} (known: {known})")
