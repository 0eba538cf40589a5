"""Policies that collect data: ``random``, ``scripted``, ``human-model``, ``soa``, ``expert`` and ``human``.

A collection policy is a callable ``policy(obs) -> action`` with ``reset(seed)``,
called once before each episode so that a seeded episode is reproducible.

``human`` is the exception: a person can discard, re-record or stop an episode,
which a per-step callable cannot express, so it is not made by
:func:`make_policy`; :func:`uges_cli.rollout.teleop.record_demonstrations` runs its own
episodes, and :func:`check_policy_env` tells whether an env has it.

``soa`` is a trained sub-optimal agent (:mod:`uges_cli.agents.qrdqn_agent`),
loaded from its agent file. It acts as it was evaluated when it was accepted:
epsilon-greedy on the mean Q with the agent's ``rollout_epsilon`` (0.1 by
default; greedy Monolith SOAs fail by spinning on the spot for whole episodes,
which makes degenerate data), the epsilon draws seeded per episode by ``reset``.

On MuJoCo (Box-action) envs ``soa`` and ``expert`` are snapshots of one SAC
training run (:mod:`uges_cli.agents.sac_online`): :class:`SACPolicy` acts
stochastically, as D4RL's SAC datasets were collected, its Gaussian noise drawn
from a generator seeded per episode by ``reset``.
"""

from __future__ import annotations

from typing import Any, Protocol, Sequence

import gymnasium as gym

from uges_cli.envs import MONOLITH_ID
from uges_cli.errors import UsageError

#: Policies ``uges collect --policy`` knows, with a line each for --help and errors.
COLLECT_POLICIES = {
    "random": "uniformly random actions",
    "scripted": "the scripted near-optimal expert (Monolith only): privileged, noiseless, always succeeds",
    "human-model": ("a human-like demonstrator (Monolith only): modelled operators, each driving by a plan of its "
                    "own with pauses, biases and slips, 78-89% success (--operators); or --human-model "
                    "plan-follower, the expert's plan with slips"),
    "human": "a person drives with the keyboard in a window (Monolith only; needs a display)",
    "soa": ("a sub-optimal agent trained online to a share of the reference return (--target): QR-DQN on "
            "Monolith, SAC on MuJoCo envs; or --agent PATH"),
    "expert": ("a SAC agent trained online for the whole --agent-steps budget, acting stochastically "
               "(MuJoCo envs only; Monolith's expert is scripted), or --agent PATH"),
}
#: ``--human-model plan-follower``'s line (the dataset description of its collections, as it always was).
PLAN_FOLLOWER = ("a human-like demonstrator (Monolith only): the expert's plan with reaction delay, "
                 "hesitation, wrong turns, overshoot and lapses, about 90-95% success")
#: Policies that exist only for Monolith (they read its true pose or drive its four actions).
MONOLITH_ONLY = ("scripted", "human-model", "human")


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
        agent: a loaded :class:`uges_cli.agents.qrdqn_agent.SOAAgent`.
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


#: Episodes of the greedy measurement of a Monolith SOA (:func:`soa_greedy_scores`).
GREEDY_EPISODES = 100


def soa_greedy_scores(policy: SOAPolicy, env_id: str, env_options: dict[str, Any],
                      episodes: int = GREEDY_EPISODES) -> dict[str, Any]:
    """The SOA acting greedily (epsilon 0), as the offline agents are evaluated, on the evaluation starts.

    Its data is collected epsilon-greedy (``rollout_epsilon``), so the two scores
    differ; a report comparing an offline agent with "the SOA's level" needs the greedy one.
    """
    from uges_cli.rollout.evaluation import EVAL_SEED, evaluate

    res = evaluate(policy._greedy, env_id, env_options, episodes, seed=EVAL_SEED)
    return {"episodes": episodes, "return_mean": res.return_mean, "success_rate": res.success_rate,
            "eval_seed": EVAL_SEED}


class SACPolicy:
    """A SAC snapshot acting in one env, stochastically (``tanh(mu + std * noise)``) or by its mean action.

    Args:
        actor: a :class:`uges_cli.agents.sac_agent.SACActor`.
        env: the env it will act in (its spaces are checked against the actor's).
        stochastic: sample actions (default, as D4RL's SAC datasets) or act ``tanh(mu)``.

    Raises:
        UgesError: the actor was trained for other observation or action spaces.
    """

    def __init__(self, actor: Any, env: gym.Env, stochastic: bool = True):
        import numpy as np

        from uges_cli.errors import UgesError

        space, obs_space = env.action_space, env.observation_space
        if (not isinstance(space, gym.spaces.Box) or space.shape != (actor.act_dim,)
                or obs_space.shape != (actor.obs_dim,) or not np.allclose(space.low, actor.low)
                or not np.allclose(space.high, actor.high)):
            raise UgesError(f"the SAC snapshot acts on {actor.obs_dim}-D observations with {actor.act_dim} actions in "
                            f"[{actor.low.min():g}, {actor.high.max():g}]; this env has {obs_space} and {space}")
        self.actor = actor
        self.stochastic = bool(stochastic)
        self._np = np
        self._dtype = space.dtype
        self._rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> None:
        """Seed the action noise of the next episode."""
        self._rng = self._np.random.default_rng(seed)

    def __call__(self, obs: Any) -> Any:
        return self.act_batch(self._np.asarray(obs)[None], [self._rng])[0]

    def act_batch(self, obs: Any, rngs: list) -> Any:
        """Actions for ``k`` envs at once: ``obs [k, D]``, one generator per env (its episode's).

        Each episode draws ``A`` standard normals per step from its own generator,
        so its actions depend on its seed only, not on which episodes share the batch.
        """
        obs = self._np.asarray(obs)
        if not self.stochastic:
            return self.actor.deterministic(obs).astype(self._dtype)
        noise = self._np.stack([rng.standard_normal(self.actor.act_dim) for rng in rngs])
        return self.actor.stochastic(obs, noise).astype(self._dtype)


def make_policy(name: str, env: gym.Env, *, agent: Any = None, human_model: str = "operators",
                operators: Sequence[str] | None = None) -> Policy:
    """Build the collection policy ``name`` for ``env``.

    Args:
        name: a key of ``COLLECT_POLICIES``.
        env: the env it acts in.
        agent: ``soa``: the agent file (or folder holding ``agent.pt``), or a
            loaded ``SOAAgent``; ``soa`` or ``expert`` on a MuJoCo env: a
            :class:`uges_cli.agents.sac_agent.SACActor` (the chosen snapshot).
        human_model: ``human-model``: ``operators`` (an
            :class:`~uges_cli.envs.monolith_operators.OperatorPool`, whose
            ``episode_labels`` name each episode's operator) or ``plan-follower``.
        operators: ``human_model="operators"``: who drives (default all of them).

    Raises:
        UsageError: unknown policy, ``human`` (see the module docstring),
            none of that kind for this env, or ``soa`` without an agent.
        UgesError: ``soa``: an agent file that is not one, or is for another env
            or observation mode.
    """
    if name in ("soa", "expert") and agent is not None:
        from uges_cli.agents.sac_agent import SACActor

        if isinstance(agent, SACActor):
            return SACPolicy(agent, env)
    if name == "expert":
        raise UsageError("the expert policy needs a SAC snapshot (uges collect --policy expert trains one on a "
                         "MuJoCo env, or --agent PATH names one)")
    if name == "soa":
        if agent is None:
            raise UsageError("the soa policy needs a trained agent: --agent PATH "
                             "(uges collect --policy soa trains one when none is given)")
        from uges_cli.agents.qrdqn_agent import SOAAgent, load_agent

        return SOAPolicy(agent if isinstance(agent, SOAAgent) else load_agent(agent), env)
    if name == "random":
        return RandomPolicy(env)
    if name == "human":
        check_policy_env(name, env)
        raise UsageError("the human policy is not a per-step callable; use uges_cli.rollout.teleop.record_demonstrations")
    if name == "scripted":
        check_policy_env(name, env)
        from uges_cli.envs.monolith_expert import ScriptedMonolithExpert

        return ScriptedMonolithExpert(env)
    if name == "human-model":
        check_policy_env(name, env)
        if human_model == "plan-follower":
            from uges_cli.envs.monolith_human import HumanModelMonolith

            return HumanModelMonolith(env)
        if human_model != "operators":
            raise UsageError(f"unknown human model {human_model!r} (known: operators, plan-follower)")
        from uges_cli.envs.monolith_operators import OPERATORS, OperatorPool

        unknown = [n for n in operators or () if n not in OPERATORS]
        if unknown:
            raise UsageError(f"unknown operator {unknown[0]!r} (known: {', '.join(OPERATORS)})")
        return OperatorPool(env, operators)
    known = ", ".join(COLLECT_POLICIES)
    raise UsageError(f"unknown policy {name!r} (known: {known})")
