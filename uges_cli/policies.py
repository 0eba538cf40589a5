"""Policies that collect data: ``random``, ``scripted``, ``soa`` and ``human``.

A collection policy is a callable ``policy(obs) -> action`` with ``reset(seed)``,
called once before each episode so that a seeded episode is reproducible.

``human`` is the exception: a person can discard, re-record or stop an episode,
which a per-step callable cannot express, so it is not made by
:func:`make_policy`; :func:`uges_cli.teleop.record_demonstrations` runs its own
episodes, and :func:`check_policy_env` tells whether an env has it.

``soa`` is a trained sub-optimal agent (:mod:`uges_cli.agents.qrdqn_online`),
loaded from its agent file. It acts as it was evaluated when it was accepted:
epsilon-greedy on the mean Q with the agent's ``rollout_epsilon`` (0.1 by
default; greedy Monolith SOAs fail by spinning on the spot for whole episodes,
which makes degenerate data), the epsilon draws seeded per episode by ``reset``.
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
    "soa": "a sub-optimal QR-DQN agent trained online to a fraction of optimal (--target), or --agent PATH",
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


class SOAPolicy:
    """A trained sub-optimal agent acting in one env: epsilon-greedy on its mean Q.

    Args:
        agent: a loaded :class:`uges_cli.agents.qrdqn_online.SOAAgent`.
        env: the env it will act in (checked against the agent's).
        epsilon: rollout epsilon; default the agent's own ``rollout_epsilon``.

    Raises:
        UgesError: the agent was trained for another env or observation mode.
    """

    def __init__(self, agent: Any, env: gym.Env, epsilon: float | None = None):
        import numpy as np
        import torch

        agent.check_env(env)
        self.agent = agent
        self.epsilon = agent.rollout_epsilon if epsilon is None else float(epsilon)
        self._np, self._torch = np, torch
        self._rng = np.random.default_rng()
        self._n = agent.n_actions
        if agent.learner.device.type == "cpu":
            # States: the same greedy actions with the quantile mean folded into the last
            # layer (checked at build time), a 4-output head instead of 4 x 200.
            self._fast = agent.folded_greedy()
        else:
            self._fast = None
        self.folded = self._fast is not None

    def reset(self, seed: int | None = None) -> None:
        """Seed the epsilon draws of the next episode."""
        self._rng = self._np.random.default_rng(seed)

    def __call__(self, obs: Any) -> int:
        # One draw per step whether or not it explores, so an episode's draws
        # depend only on its seed.
        if self._rng.random() < self.epsilon:
            return int(self._rng.integers(self._n))
        return int(self._greedy(self._np.asarray(obs)[None])[0])

    def _greedy(self, obs: Any) -> Any:
        with self._torch.inference_mode():
            if self._fast is not None:
                return self._fast(obs)
            return self.agent.learner.act(self._torch.from_numpy(obs)).cpu().numpy()

    def act_batch(self, obs: Any, rngs: list) -> Any:
        """Actions for ``k`` envs at once: ``obs [k, *obs_shape]``, one generator per env (its episode's)."""
        actions = self._greedy(self._np.asarray(obs))
        for i, rng in enumerate(rngs):  # the same draw sequence per episode as __call__
            if rng.random() < self.epsilon:
                actions[i] = rng.integers(self._n)
        return actions


def make_policy(name: str, env: gym.Env, *, agent: Any = None) -> Policy:
    """Build the collection policy ``name`` for ``env``.

    Args:
        name: a key of ``COLLECT_POLICIES``.
        env: the env it acts in.
        agent: ``soa`` only: the agent file (or folder holding ``agent.pt``), or a
            loaded ``SOAAgent``.

    Raises:
        UsageError: unknown policy, ``human`` (see the module docstring),
            none of that kind for this env, or ``soa`` without an agent.
        UgesError: ``soa``: an agent file that is not one, or is for another env
            or observation mode.
    """
    if name == "soa":
        if agent is None:
            raise UsageError("the soa policy needs a trained agent: --agent PATH "
                             "(uges collect --policy soa trains one when none is given)")
        from uges_cli.agents.qrdqn_online import SOAAgent, load_agent

        return SOAPolicy(agent if isinstance(agent, SOAAgent) else load_agent(agent), env)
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
