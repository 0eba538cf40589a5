"""The one rollout core: a policy acting in one or several envs, one :class:`EpisodeRecorder` per episode.

Collection (:func:`collect_episodes`), evaluation (:func:`uges_cli.rollout.evaluation.evaluate`),
videos and the reference scores all run their episodes through :func:`run_episodes`,
so the seeding and recording rules live in one place:

* episode ``i`` resets with ``episode_seed(seed, i)``, and a policy's own draws for
  it come from that seed (``reset(seed)`` of a per-step policy, or a
  ``default_rng(seed)`` handed to ``act_batch``), so an episode depends on its
  index only, not on which env ran it or which episodes shared its batch;
* with several envs the policy is called once per step on the stacked
  observations of all live episodes (one batched forward pass for a network);
* finished episodes are handed out in index order with the stopping rules of a
  single env, so the episodes are those one env would give (up to float rounding
  in batched matrix products, which could only flip an argmax on an exact tie);
  at most ``len(envs) - 1`` episodes are run and dropped at the end.

Gymnasium's vector envs are not used: they reset a finished sub-env without a
seed of ours (or, with autoreset off, need a masked reset whose seeds are drawn
for every sub-env), and they stack every sub-env each step, also the ones whose
episode is over; keeping per-episode seeds exact is what makes collection and
evaluation reproducible and paired, so the core steps a plain list of envs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol, Sequence, TypeVar

import gymnasium as gym
import numpy as np

from uges_cli.data.dataset_facts import infos_arrays, numeric_infos
from uges_cli.data.episodes import Episode
from uges_cli.envs.make import max_episode_steps
from uges_cli.errors import UgesError

T = TypeVar("T")


class TooFewSuccesses(UgesError):
    """``max_episodes`` ran out before ``successful`` episodes succeeded (the user raises it or changes policy)."""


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
    an episode succeeds when its return reaches ``min_return``; a dense task (no
    ``is_success`` info, e.g. HalfCheetah) with no threshold has no success rule, so
    its episodes' success is undefined (None), not "every complete episode".
    """

    min_return: float | None = None

    def describe(self) -> str:
        if self.min_return is not None:
            return f"return >= {self.min_return:g}"
        return "info['is_success'] where the env reports it, else not defined (dense task; set --success-return)"

    def __call__(self, episode_return: float, last_info: dict, complete: bool) -> bool | None:
        """Whether the episode succeeded; None where no rule defines it (a dense task, no threshold)."""
        if self.min_return is not None:
            return episode_return >= self.min_return
        if "is_success" in last_info:
            return bool(last_info["is_success"])
        return None


class EpisodeRecorder:
    """Records one episode into buffers preallocated for the env's time limit.

    Every rollout (the core here and the teleop recorder) records through this
    class, so the recording rules live in one place: T+1 observations, and a step
    that ends the MDP is terminal even when the time limit falls on it too
    (recording both would make tools such as d3rlpy reject the data).
    ``running_return`` adds the rewards up step by step, in the order evaluation
    has always summed them (a pairwise sum can differ in the last bit).
    """

    def __init__(self, env: gym.Env, first_obs: np.ndarray, seed: int | None, index: int = 0,
                 first_info: dict | None = None):
        self.limit = max_episode_steps(env)
        first_obs = np.asarray(first_obs)
        space = env.action_space
        act_shape = space.shape or ()
        act_dtype = space.dtype if space.dtype is not None else np.int64
        self.seed = seed
        self.index = index
        self.observations = np.empty((self.limit + 1, *first_obs.shape), dtype=first_obs.dtype)
        self.actions = np.empty((self.limit, *act_shape), dtype=act_dtype)
        self.rewards = np.zeros(self.limit, dtype=np.float64)
        self.terminations = np.zeros(self.limit, dtype=bool)
        self.truncations = np.zeros(self.limit, dtype=bool)
        self.observations[0] = first_obs
        self.t = 0
        self.running_return = 0.0
        self.done = False
        self.complete = False  # ended by the env (terminated or truncated), not cut by us
        self.last_info: dict = {}
        # The env's numeric infos, T+1 of them as Minari keeps them: the reset's, then each step's.
        self.step_infos: list[dict] = [numeric_infos(first_info or {})]

    @property
    def obs(self) -> np.ndarray:
        """The latest observation."""
        return self.observations[self.t]

    def add(self, action: Any, obs: Any, reward: float, terminated: bool, truncated: bool, info: dict) -> bool:
        """Record one step; returns whether the episode is over."""
        t = self.t
        self.actions[t] = action
        self.rewards[t] = reward
        self.running_return += float(reward)  # float64 whatever the env's reward dtype
        self.terminations[t] = terminated
        self.truncations[t] = truncated and not terminated
        self.t = t + 1
        self.observations[self.t] = obs
        self.last_info = info
        self.step_infos.append(numeric_infos(info))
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
            infos=infos_arrays(self.step_infos[: n + 1]),
        )


# --------------------------------------------------------------------------- how a policy is called


class Actor(Protocol):
    """What the core calls: ``begin`` when env slot ``k`` starts an episode, ``act`` each step."""

    def begin(self, k: int, seed: int) -> None: ...

    def act(self, obs: np.ndarray, slots: list[int]) -> Sequence[Any]: ...


class BatchFunction:
    """A deterministic batch policy ``obs [k, *obs_shape] -> actions [k, ...]`` (evaluation, videos)."""

    def __init__(self, fn: Callable[[np.ndarray], Any]):
        self.fn = fn

    def begin(self, k: int, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray, slots: list[int]) -> Any:
        return self.fn(obs)


class SeededBatchPolicy:
    """A policy with ``act_batch(obs, rngs)``: one generator per episode, ``default_rng(seed)``."""

    def __init__(self, policy: Any, n_envs: int):
        self.policy = policy
        self.rngs: list[np.random.Generator | None] = [None] * n_envs

    def begin(self, k: int, seed: int) -> None:
        self.rngs[k] = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, slots: list[int]) -> Any:
        return self.policy.act_batch(obs, [self.rngs[k] for k in slots])


class PerStepPolicy:
    """A callable ``policy(obs) -> action`` with an optional ``reset(seed)``.

    One env only: such a policy's state (its seeded generator) is one episode's.
    """

    def __init__(self, policy: Any):
        self.policy = policy

    def begin(self, k: int, seed: int) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(seed)

    def act(self, obs: np.ndarray, slots: list[int]) -> list[Any]:
        return [self.policy(obs[0])]


def actor_for(policy: Any, n_envs: int) -> Actor:
    """The :class:`Actor` of a collection policy: batched when it has ``act_batch``, else per step (one env)."""
    if hasattr(policy, "act_batch"):
        return SeededBatchPolicy(policy, n_envs)
    if n_envs != 1:
        raise ValueError(f"a per-step policy ({type(policy).__name__}) runs in one env, not {n_envs}")
    return PerStepPolicy(policy)


# --------------------------------------------------------------------------- the core


def run_episodes(
    envs: Sequence[gym.Env],
    actor: Actor,
    finish: Callable[[EpisodeRecorder], T],
    succeeded: Callable[[T], bool],
    *,
    seed: int,
    episodes: int | None = None,
    successful: int | None = None,
    max_episodes: int | None = None,
    on_episode: Callable[[T], None] | None = None,
) -> Iterator[T]:
    """Yield ``finish(recorder)`` of each episode in index order until ``episodes`` ran or ``successful`` succeeded.

    Args:
        envs: the envs to run side by side (one is fine).
        actor: how the policy is called (see :func:`actor_for`, :class:`BatchFunction`).
        finish: turns a finished episode's recorder into what is yielded.
        succeeded: whether a yielded item counts towards ``successful``.
        seed: base seed; episode ``i`` resets with ``episode_seed(seed, i)``.
        episodes, successful, max_episodes: the stopping rules.
        on_episode: called with each item just before it is yielded.

    Raises:
        TooFewSuccesses: ``max_episodes`` reached before ``successful`` successes.
    """
    n_launched = 0
    n_finished_ok = 0  # successes among finished episodes, in any order
    finished: dict[int, T] = {}
    slots: list[EpisodeRecorder | None] = [None] * len(envs)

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
        actor.begin(k, s)
        obs, info = envs[k].reset(seed=s)
        slots[k] = EpisodeRecorder(envs[k], obs, s, index=i, first_info=info)

    for k in range(len(envs)):
        if may_launch():
            launch(k)
    next_yield = 0
    n_success = 0
    while True:
        live = [k for k, rec in enumerate(slots) if rec is not None]
        if live:
            obs = np.stack([slots[k].obs for k in live])
            actions = actor.act(obs, live)
            for k, action in zip(live, actions):
                rec = slots[k]
                if rec.add(action, *envs[k].step(action)):
                    item = finish(rec)
                    finished[rec.index] = item
                    n_finished_ok += int(succeeded(item))
                    slots[k] = None
                    if may_launch():
                        launch(k)
        # Hand out finished episodes in index order, with a single env's stopping checks.
        while True:
            if episodes is not None and next_yield >= episodes:
                return
            if successful is not None and n_success >= successful:
                return
            if max_episodes is not None and next_yield >= max_episodes:
                raise TooFewSuccesses(
                    f"only {n_success} successful trajectories after {next_yield} episodes "
                    f"(wanted {successful}); raise --max-episodes or use a better policy"
                )
            if next_yield not in finished:
                break
            item = finished.pop(next_yield)
            n_success += int(succeeded(item))
            next_yield += 1
            if on_episode is not None:
                on_episode(item)
            yield item
        if not live and not finished:
            return  # nothing running and nothing left to hand out (cannot happen with the checks above)


def collect_episodes(
    envs: gym.Env | Sequence[gym.Env],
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
    """Yield recorded :class:`Episode` objects of ``policy`` until ``episodes`` ran or ``successful`` succeeded.

    ``envs`` is one env or several; a policy with ``act_batch`` (a trained agent)
    runs in all of them side by side, any other policy in one. A policy with
    ``episode_labels(seed) -> dict`` (the modelled operators) labels each episode:
    the labels go into its ``extra`` (``operator``: who drove it).

    Raises:
        TooFewSuccesses: ``max_episodes`` reached before ``successful`` successes.
    """
    envs = [envs] if isinstance(envs, gym.Env) else list(envs)
    labels = getattr(policy, "episode_labels", None)

    def finish(rec: EpisodeRecorder) -> Episode:
        # From the episode's seed, not the policy's state: a batched policy may have begun the next episodes.
        return rec.episode(source, success_rule, extra=labels(rec.seed) if labels is not None else None)

    return run_episodes(envs, actor_for(policy, len(envs)), finish,
                        lambda ep: bool(ep.success), seed=seed, episodes=episodes, successful=successful,
                        max_episodes=max_episodes, on_episode=on_episode)
