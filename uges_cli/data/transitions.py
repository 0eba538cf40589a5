"""Episodes -> flat transition arrays, the form learners sample batches from.

Observations are stored once per episode (its T+1 rows, back to back) and each
transition points at its row: ``obs = observations[obs_index]`` and
``next_obs = observations[obs_index + 1]``. That keeps image datasets at one
copy of each frame instead of two, and makes a batch one indexing operation.

Termination versus truncation: ``terminated`` is 1 only where the MDP ended
(no bootstrap from ``next_obs``). A step cut by a time limit, or the last step
of an episode that a collector stopped early, keeps ``terminated = 0`` and its
true ``next_obs``, so learners bootstrap there as they should.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from uges_cli.data.episodes import Episode


@dataclass
class Transitions:
    """Flat transitions of many episodes.

    Attributes:
        observations: ``[sum(T_i + 1), *obs_shape]`` every episode's observations, concatenated.
        obs_index: ``[N]`` row of each transition's observation in ``observations``.
        actions: ``[N, *action_shape]``.
        rewards: ``[N]`` float32.
        terminated: ``[N]`` float32, 1 where the episode ended in a terminal state.
        truncated: ``[N]`` float32, 1 at the last step of an episode that did not terminate.
        episode: ``[N]`` int32 index of the episode each transition comes from.
        source: ``[N]`` int16 index into ``source_names``.
        source_names: the source labels, in order of first appearance.
    """

    observations: np.ndarray
    obs_index: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    source: np.ndarray
    source_names: list[str]

    def __len__(self) -> int:
        return len(self.obs_index)

    @property
    def obs(self) -> np.ndarray:
        """``[N, *obs_shape]`` observation at each transition (a copy)."""
        return self.observations[self.obs_index]

    @property
    def next_obs(self) -> np.ndarray:
        """``[N, *obs_shape]`` observation after each transition (a copy)."""
        return self.observations[self.obs_index + 1]

    def source_mask(self, name: str) -> np.ndarray:
        """Boolean ``[N]`` mask of the transitions from source ``name``."""
        if name not in self.source_names:
            return np.zeros(len(self), dtype=bool)
        return self.source == self.source_names.index(name)


def flatten(episodes: Iterable[Episode]) -> Transitions:
    """Concatenate episodes into :class:`Transitions` (see the module docstring)."""
    eps = list(episodes)
    if not eps:
        raise ValueError("no episodes to flatten")
    lengths = np.array([e.length for e in eps], dtype=np.int64)
    n = int(lengths.sum())
    rows = int((lengths + 1).sum())
    first = eps[0]
    observations = np.empty((rows, *first.observations.shape[1:]), dtype=first.observations.dtype)
    actions = np.empty((n, *first.actions.shape[1:]), dtype=first.actions.dtype)
    rewards = np.empty(n, dtype=np.float32)
    terminated = np.zeros(n, dtype=np.float32)
    truncated = np.zeros(n, dtype=np.float32)
    obs_index = np.empty(n, dtype=np.int64)
    episode = np.empty(n, dtype=np.int32)
    source = np.empty(n, dtype=np.int16)
    source_names: list[str] = []

    row = 0
    t = 0
    for i, ep in enumerate(eps):
        T = ep.length
        observations[row : row + T + 1] = ep.observations
        obs_index[t : t + T] = np.arange(row, row + T)
        actions[t : t + T] = ep.actions
        rewards[t : t + T] = ep.rewards
        terminated[t : t + T] = ep.terminations
        if T and not ep.terminations[-1]:
            truncated[t + T - 1] = 1.0  # time limit or a collector's cut: bootstrap from next_obs
        episode[t : t + T] = i
        if ep.source not in source_names:
            source_names.append(ep.source)
        source[t : t + T] = source_names.index(ep.source)
        row += T + 1
        t += T
    return Transitions(
        observations=observations,
        obs_index=obs_index,
        actions=actions,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        episode=episode,
        source=source,
        source_names=source_names,
    )
