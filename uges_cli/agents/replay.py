"""The replay buffer of the online trainer: a preallocated ring of (n-step) transitions.

One buffer serves both learners: QR-DQN stores 3-step returns of integer actions
with their per-sample ``discount``; SAC stores 1-step float32 transitions of Box
actions and no discount (its learner then uses its own gamma).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch


class ReplayBuffer:
    """Preallocated ring buffer of n-step transitions; a batch is one indexing op per field.

    ``add`` takes one env step at a time and folds the last ``n`` steps of the
    running episode into n-step transitions::

        obs_t, a_t, R = sum_{k<K} gamma^k r_{t+k}, next_obs = obs_{t+K},
        terminated, discount = gamma^K

    with ``K = n``, or fewer where the episode ended first (``terminated``: no
    bootstrap; truncated by the time limit: bootstrap from the last observation
    with gamma^K). Observations are stored as ``obs_dtype`` (uint8 images stay
    uint8). Memory: ``2 x capacity x obs bytes`` (obs and next_obs).

    Args:
        capacity: transitions kept (the oldest are overwritten).
        obs_shape, obs_dtype: how observations are stored.
        n_step: steps summed into one transition.
        gamma: the discount of the sums; None (1-step only): no ``discount`` field.
        action_shape, action_dtype: ``()`` and int64 for discrete actions, ``(A,)`` and float32 for Box ones.
    """

    def __init__(self, capacity: int, obs_shape: Sequence[int], obs_dtype: np.dtype, n_step: int = 1,
                 gamma: float | None = None, action_shape: Sequence[int] = (), action_dtype: np.dtype = np.int64):
        if gamma is None and n_step != 1:
            raise ValueError("n-step returns need a gamma")
        self.capacity = int(capacity)
        self.n_step = int(n_step)
        self.gamma = gamma
        shape = (self.capacity, *obs_shape)
        self.obs = np.zeros(shape, dtype=obs_dtype)
        self.next_obs = np.zeros(shape, dtype=obs_dtype)
        self.actions = np.zeros((self.capacity, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        self.discount = np.zeros(self.capacity, dtype=np.float32) if gamma is not None else None
        self.pos = 0  # next row to write
        self.size = 0
        self._pending: list[tuple[np.ndarray, object, float]] = []  # (obs, action, reward) of the running episode
        self._powers = float(gamma if gamma is not None else 1.0) ** np.arange(self.n_step + 1)
        self._discrete = np.dtype(action_dtype).kind in "iu"

    @property
    def _arrays(self) -> tuple[str, ...]:
        names = ("obs", "next_obs", "actions", "rewards", "terminated")
        return names + ("discount",) if self.discount is not None else names

    def __len__(self) -> int:
        return self.size

    def _write(self, obs, action, ret: float, next_obs, terminated: bool, k: int) -> None:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = ret
        self.terminated[i] = float(terminated)
        if self.discount is not None:
            self.discount[i] = self._powers[k]
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _emit_first(self, next_obs, terminated: bool) -> None:
        k = len(self._pending)
        ret = sum(self._powers[j] * r for j, (_, _, r) in enumerate(self._pending))
        obs, action, _ = self._pending.pop(0)
        self._write(obs, action, ret, next_obs, terminated, k)

    def add(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool = False) -> None:
        """Record one env step (``obs`` is the observation the action was taken in).

        ``terminated`` is a true termination only: a time-limit cut (``truncated``)
        ends the n-step sums but still bootstraps.
        """
        self._pending.append((obs, int(action) if self._discrete else action, float(reward)))
        if terminated or truncated:
            while self._pending:
                self._emit_first(next_obs, terminated)
        elif len(self._pending) == self.n_step:
            self._emit_first(next_obs, False)

    def end_episode(self) -> None:
        """Drop the running episode's unfinished steps (an episode cut by the trainer)."""
        self._pending.clear()

    def clear(self) -> None:
        """Forget every transition (a fresh start of training)."""
        self.size = self.pos = 0
        self._pending.clear()

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A uniform batch (with replacement) for a learner's ``update``: CPU tensors."""
        idx = rng.integers(0, self.size, size=batch_size)
        return {k: torch.from_numpy(getattr(self, k)[idx]) for k in self._arrays}

    def state_dict(self) -> dict:
        """The stored transitions (up to ``size``) as tensors; the running episode is not kept."""
        n = self.size
        return {"pos": self.pos, "size": n,
                **{k: torch.from_numpy(np.ascontiguousarray(getattr(self, k)[:n])) for k in self._arrays}}

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        if n > self.capacity:
            raise ValueError(f"saved buffer holds {n} transitions, capacity is {self.capacity}")
        for k in self._arrays:
            getattr(self, k)[:n] = state[k].numpy()
        self.size, self.pos = n, int(state["pos"])
        self._pending.clear()
