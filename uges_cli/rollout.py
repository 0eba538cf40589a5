"""Rolling a policy out in an env, one :class:`Episode` at a time.

Observations go straight into a buffer preallocated for the env's time limit,
so a step costs the env step, the policy call and one row copy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import gymnasium as gym
import numpy as np

from uges_cli.data.episodes import Episode
from uges_cli.envs.make import max_episode_steps


def episode_seed(base_seed: int, index: int) -> int:
    """The reset seed of episode ``index`` of a collection seeded with ``base_seed``.

    Derived through NumPy's SeedSequence so that nearby base seeds give unrelated
    episodes, and so that episode ``index`` can be regenerated on its own (resume).
    """
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1)[0])


@dataclass
class SuccessRule:
    """Decides whether an episode succeeded.

    Sparse-reward tasks that report ``info["is_success"]`` (Monolith) use it. Otherwise
    an episode succeeds when its return reaches ``min_return``, or, with no threshold,
    when it ran to its end without being cut by the collector (every complete episode).
    """

    min_return: float | None = None

    def describe(self) -> str:
        if self.min_return is not None:
            return f"return >= {self.min_return:g}"
        return "info['is_success'] where the env reports it, else every complete episode"

    def __call__(self, episode_return: float, last_info: dict, complete: bool) -> bool:
        if self.min_return is not None:
            return episode_return >= self.min_return
        if "is_success" in last_info:
            return bool(last_info["is_success"])
        return complete


def run_episode(
    env: gym.Env,
    policy: Callable,
    seed: int,
    source: str,
    success_rule: SuccessRule,
) -> Episode:
    """Roll ``policy`` out for one episode from ``env.reset(seed=seed)``."""
    limit = max_episode_steps(env)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    obs, info = env.reset(seed=seed)
    obs = np.asarray(obs)
    obs_buffer = np.empty((limit + 1, *obs.shape), dtype=obs.dtype)
    act_shape = env.action_space.shape or ()
    act_dtype = env.action_space.dtype if env.action_space.dtype is not None else np.int64
    actions = np.empty((limit, *act_shape), dtype=act_dtype)
    rewards = np.zeros(limit, dtype=np.float64)
    terms = np.zeros(limit, dtype=bool)
    truncs = np.zeros(limit, dtype=bool)
    obs_buffer[0] = obs
    t = 0
    terminated = truncated = False
    while not (terminated or truncated) and t < limit:
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        actions[t] = action
        rewards[t] = reward
        terms[t] = terminated
        # A step that ends the MDP is terminal even when the time limit falls on it too:
        # recording both would make tools such as d3rlpy reject the dataset.
        truncs[t] = truncated and not terminated
        t += 1
        obs_buffer[t] = obs
    ep_return = float(rewards[:t].sum())
    complete = bool(terminated or truncated)
    # Views into the preallocated buffers: no copy of the episode.
    return Episode(
        observations=obs_buffer[: t + 1],
        actions=actions[:t],
        rewards=rewards[:t],
        terminations=terms[:t],
        truncations=truncs[:t],
        source=source,
        success=success_rule(ep_return, info, complete),
        seed=seed,
    )


def collect_episodes(
    env: gym.Env,
    policy: Callable,
    *,
    seed: int,
    source: str,
    success_rule: SuccessRule,
    episodes: int | None = None,
    successful: int | None = None,
    max_episodes: int | None = None,
    on_episode: Callable[[Episode], None] | None = None,
    start_index: int = 0,
) -> Iterator[Episode]:
    """Yield episodes until ``episodes`` are collected or ``successful`` of them succeeded.

    Raises:
        RuntimeError: ``max_episodes`` reached before ``successful`` successes.
    """
    i = start_index
    n_success = 0
    while True:
        if episodes is not None and i >= episodes:
            return
        if successful is not None and n_success >= successful:
            return
        if max_episodes is not None and i >= max_episodes:
            raise RuntimeError(
                f"only {n_success} successful trajectories after {i} episodes "
                f"(wanted {successful}); raise --max-episodes or use a better policy"
            )
        ep = run_episode(env, policy, episode_seed(seed, i), source, success_rule)
        n_success += int(ep.success)
        i += 1
        if on_episode is not None:
            on_episode(ep)
        yield ep
