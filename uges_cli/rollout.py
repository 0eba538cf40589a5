"""Rolling a policy out in an env, one :class:`Episode` at a time.

Observations go straight into a buffer preallocated for the env's time limit,
so a step costs the env step, the policy call and one row copy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator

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


class EpisodeRecorder:
    """Records one episode into buffers preallocated for the env's time limit.

    Every collector (``run_episode``, the lockstep collector, the teleop recorder)
    records through this class, so the recording rules live in one place: T+1
    observations, and a step that ends the MDP is terminal even when the time limit
    falls on it too (recording both would make tools such as d3rlpy reject the data).
    """

    def __init__(self, env: gym.Env, first_obs: np.ndarray, seed: int | None):
        self.limit = max_episode_steps(env)
        first_obs = np.asarray(first_obs)
        space = env.action_space
        act_shape = space.shape or ()
        act_dtype = space.dtype if space.dtype is not None else np.int64
        self.seed = seed
        self.observations = np.empty((self.limit + 1, *first_obs.shape), dtype=first_obs.dtype)
        self.actions = np.empty((self.limit, *act_shape), dtype=act_dtype)
        self.rewards = np.zeros(self.limit, dtype=np.float64)
        self.terminations = np.zeros(self.limit, dtype=bool)
        self.truncations = np.zeros(self.limit, dtype=bool)
        self.observations[0] = first_obs
        self.t = 0
        self.done = False
        self.complete = False  # ended by the env (terminated or truncated), not cut by us
        self.last_info: dict = {}

    @property
    def obs(self) -> np.ndarray:
        """The latest observation."""
        return self.observations[self.t]

    def add(self, action: Any, obs: Any, reward: float, terminated: bool, truncated: bool, info: dict) -> bool:
        """Record one step; returns whether the episode is over."""
        t = self.t
        self.actions[t] = action
        self.rewards[t] = reward
        self.terminations[t] = terminated
        self.truncations[t] = truncated and not terminated
        self.t = t + 1
        self.observations[self.t] = obs
        self.last_info = info
        self.complete = bool(terminated or truncated)
        self.done = self.complete or self.t >= self.limit
        return self.done

    def episode(self, source: str, success_rule: SuccessRule, extra: dict | None = None) -> Episode:
        """The recorded steps as an :class:`Episode` (views into the buffers, no copy)."""
        n = self.t
        ep_return = float(self.rewards[:n].sum())
        return Episode(
            observations=self.observations[: n + 1],
            actions=self.actions[:n],
            rewards=self.rewards[:n],
            terminations=self.terminations[:n],
            truncations=self.truncations[:n],
            source=source,
            success=success_rule(ep_return, self.last_info, self.complete),
            seed=self.seed,
            extra=dict(extra or {}),
        )


def run_episode(
    env: gym.Env,
    policy: Callable,
    seed: int,
    source: str,
    success_rule: SuccessRule,
) -> Episode:
    """Roll ``policy`` out for one episode from ``env.reset(seed=seed)``."""
    if hasattr(policy, "reset"):
        policy.reset(seed)
    obs, _ = env.reset(seed=seed)
    rec = EpisodeRecorder(env, obs, seed)
    while not rec.done:
        action = policy(rec.obs)
        obs, reward, terminated, truncated, info = env.step(action)
        rec.add(action, obs, reward, terminated, truncated, info)
    return rec.episode(source, success_rule)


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


def collect_episodes_lockstep(
    envs: list,
    policy: Any,
    *,
    seed: int,
    source: str,
    success_rule: SuccessRule,
    episodes: int | None = None,
    successful: int | None = None,
    max_episodes: int | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> Iterator[Episode]:
    """:func:`uges_cli.rollout.collect_episodes` for a policy with ``act_batch``, over ``len(envs)`` envs at once.

    Episode ``i`` still resets with ``episode_seed(seed, i)`` and its policy draws
    come from ``default_rng(episode_seed(seed, i))`` (what ``policy.reset`` seeds),
    episodes are yielded in index order, and the stopping rules are those of
    ``collect_episodes``, so the dataset is the one a single env would give (up
    to float rounding in batched matrix products, which could only flip an
    argmax on an exact tie). The policy's network runs once per step for all
    live envs. Measured on Monolith ``state`` (2-core CPU, ``bench/bench_collect_soa.py``):
    a bare env step is ~75 us; the SOA's forward pass through ``learner.act``
    ~70 us for one observation and ~11 us per observation in a batch of 16, and
    with the quantile mean folded into the last layer (what ``SOAPolicy`` runs
    for states) ~20 us and ~3 us; rollouts run at 10-20% over bare stepping
    here against 50-60% with one env. At most ``len(envs) - 1`` episodes are
    run and dropped at the end. Runs best with one torch thread (``collect``
    sets it): the batches are small and a second thread only adds
    synchronisation (10x slower when other jobs share the cores).

    Raises:
        RuntimeError: ``max_episodes`` reached before ``successful`` successes.
    """
    n_launched = 0
    n_finished_ok = 0  # successes among finished episodes, in any order
    finished: dict[int, Episode] = {}
    slots: list[tuple[int, np.random.Generator, EpisodeRecorder] | None] = [None] * len(envs)

    def may_launch() -> bool:
        if episodes is not None and n_launched >= episodes:
            return False
        if max_episodes is not None and n_launched >= max_episodes:
            return False
        # Once the finished episodes hold enough successes, the in-order stopping
        # point lies among the episodes already launched.
        return successful is None or n_finished_ok < successful

    def launch(k: int) -> None:
        nonlocal n_launched
        i = n_launched
        n_launched += 1
        s = episode_seed(seed, i)
        obs, _ = envs[k].reset(seed=s)
        slots[k] = (i, np.random.default_rng(s), EpisodeRecorder(envs[k], obs, s))

    for k in range(len(envs)):
        if may_launch():
            launch(k)
    next_yield = 0
    n_success = 0
    while True:
        live = [k for k, sl in enumerate(slots) if sl is not None]
        if live:
            obs = np.stack([slots[k][2].obs for k in live])
            actions = policy.act_batch(obs, [slots[k][1] for k in live])
            for k, action in zip(live, actions):
                index, _, rec = slots[k]
                if rec.add(action, *envs[k].step(action)):
                    ep = rec.episode(source, success_rule)
                    finished[index] = ep
                    n_finished_ok += int(ep.success)
                    slots[k] = None
                    if may_launch():
                        launch(k)
        # Hand out finished episodes in index order, with collect_episodes' checks.
        while True:
            if episodes is not None and next_yield >= episodes:
                return
            if successful is not None and n_success >= successful:
                return
            if max_episodes is not None and next_yield >= max_episodes:
                raise RuntimeError(
                    f"only {n_success} successful trajectories after {next_yield} episodes "
                    f"(wanted {successful}); raise --max-episodes or use a better policy"
                )
            if next_yield not in finished:
                break
            ep = finished.pop(next_yield)
            n_success += int(ep.success)
            next_yield += 1
            if on_episode is not None:
                on_episode(ep)
            yield ep
        if not live and not finished:
            return  # nothing running and nothing left to hand out (cannot happen with the checks above)
