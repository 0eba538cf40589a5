"""Control samplers for judging UGES: its timing shuffled, and label-free return weighting.

- ``shuffled``: the same number of whole expert batches as a UGES run, at steps
  drawn uniformly at random (seeded): the share is held fixed and only *when* the
  expert batches come changes. With ``ratio`` at the UGES run's share (expert
  transitions mixed into every batch), the two are the matched controls a claim
  about UGES's timing must beat.
- ``return-weighted``: Hong et al. (ICLR 2023), "Harnessing Mixed Offline RL
  Datasets via Trajectory Weighting", the RW sampler: it ignores the D_SOA/D_H
  labels and samples transitions over both pools with weights from their
  trajectory's return.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uges_cli.errors import UsageError
from uges_cli.sampling.base import Sampler


class ShuffledTimingSampler(Sampler):
    """Whole expert batches at ``n_expert_batches`` random steps out of ``total_steps``.

    The schedule is drawn once from the seed when the sampler is made (so a resumed
    run rebuilds the same one); every other step takes a D_SOA batch.

    Args:
        n_expert_batches: expert batches over the run (e.g. a UGES run's count).
        total_steps: the run's gradient steps.
    """

    name = "shuffled"

    def __init__(self, soa, expert, batch_size, seed, n_expert_batches: int, total_steps: int):
        super().__init__(soa, expert, batch_size, seed)
        if total_steps < 1:
            raise UsageError(f"the shuffled-timing control needs a positive number of steps, got {total_steps}")
        if not 0 <= n_expert_batches <= total_steps:
            raise UsageError(f"the shuffled-timing control needs 0..{total_steps} expert batches, "
                             f"got {n_expert_batches}")
        self._schedule_args = (int(seed), int(n_expert_batches), int(total_steps))
        self.schedule = self._draw_schedule(*self._schedule_args)

    @staticmethod
    def _draw_schedule(seed: int, n_expert_batches: int, total_steps: int) -> np.ndarray:
        """Which steps (0-based) take an expert batch; a generator of its own, apart from the batch draws."""
        gen = np.random.Generator(np.random.PCG64([seed, 0x5EED]))
        schedule = np.zeros(total_steps, dtype=bool)
        schedule[gen.choice(total_steps, size=n_expert_batches, replace=False)] = True
        return schedule

    def _choose(self, probe):
        # Steps past the schedule (a run extended on resume) take D_SOA.
        expert = self.steps < len(self.schedule) and bool(self.schedule[self.steps])
        if expert:
            return self._draw(self.expert, self.batch_size), 1.0
        return self._draw(self.soa, self.batch_size), 0.0

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "schedule": list(self._schedule_args)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self._schedule_args = tuple(int(x) for x in state["schedule"])
        self.schedule = self._draw_schedule(*self._schedule_args)


def return_weights(episode_of: np.ndarray, rewards: np.ndarray, temperature: float) -> np.ndarray:
    """Hong et al.'s return-weighted (RW) sampling probabilities, one per transition.

    With G_i the (undiscounted) return of trajectory i and
    ``G^_i = (G_i - min_j G_j) / (max_j G_j - min_j G_j)`` (0 when all returns are
    equal), every transition of trajectory i gets the weight
    ``w_i = exp((G^_i - 1) / temperature)``, i.e. ``exp((G^_i - max G^) / T)``,
    and the weights are normalised over all transitions: a trajectory is drawn
    with probability proportional to its length times ``w_i``, and a transition
    uniformly within it. This is the paper's RW weighting as in the authors'
    reference code (softmax over transitions of the min-max normalised return
    divided by the temperature; their default temperature is 0.1). A large
    temperature tends to uniform sampling.

    Args:
        episode_of: ``[N]`` the episode index of each transition.
        rewards: ``[N]`` the reward of each transition.
        temperature: the softmax temperature, > 0.
    """
    if not temperature > 0:
        raise UsageError(f"--rw-temperature must be a positive number, got {temperature}")
    episode_of = np.asarray(episode_of, dtype=np.int64)
    n_ep = int(episode_of.max()) + 1 if len(episode_of) else 0
    returns = np.bincount(episode_of, weights=np.asarray(rewards, dtype=np.float64), minlength=n_ep)
    present = np.bincount(episode_of, minlength=n_ep) > 0
    lo, hi = returns[present].min(), returns[present].max()
    norm = (returns - lo) / (hi - lo) if hi > lo else np.ones_like(returns)
    w = np.exp((norm[episode_of] - 1.0) / temperature)
    return w / w.sum()


class ReturnWeightedSampler(Sampler):
    """Transitions of both pools, drawn by their trajectory's return (:func:`return_weights`).

    Args:
        probabilities: ``[N]`` sampling probability of every transition of the
            dataset (index = transition index); only those in the two pools are
            drawn (renormalised).
    """

    name = "return-weighted"

    def __init__(self, soa, expert, batch_size, seed, probabilities: np.ndarray):
        super().__init__(soa, expert, batch_size, seed)
        self.pool = np.concatenate([self.soa, self.expert])
        p = np.asarray(probabilities, dtype=np.float64)[self.pool]
        if not (np.all(np.isfinite(p)) and p.sum() > 0):
            raise UsageError("return-weighted sampling: no transition has a positive weight")
        self._cdf = np.cumsum(p / p.sum())
        self._cdf[-1] = 1.0
        self._is_expert = np.concatenate([np.zeros(len(self.soa), bool), np.ones(len(self.expert), bool)])

    def _choose(self, probe):
        k = np.searchsorted(self._cdf, self.rng.random(self.batch_size), side="right")
        k = np.minimum(k, len(self.pool) - 1)
        return self.pool[k], float(self._is_expert[k].mean())
