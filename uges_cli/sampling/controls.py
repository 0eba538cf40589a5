"""Control samplers for judging UGES: its timing shuffled or scheduled, failures removed, return weighting.

- ``shuffled``: the same number of whole expert batches as a UGES run, at steps
  drawn uniformly at random (seeded): the share is held fixed and only *when* the
  expert batches come changes. With ``ratio`` at the UGES run's share (expert
  transitions mixed into every batch), the two are the matched controls a claim
  about UGES's timing must beat.
- ``schedule``: the same count on a schedule unrelated to the signal,
  ``front-loaded`` or ``decaying`` (:mod:`uges_cli.sampling.schedules`; issue 26,
  part C). Where ``shuffled`` asks "does the timing matter at all?", this asks
  "does the uncertainty choose *when* better than a plain early-heavy schedule?",
  and the answer can come out either way.
- ``failures-removed``: uniform over the D_SOA transitions of successful episodes
  and all D_H transitions: what UGES gains by steering away from D_SOA could be
  had by dropping D_SOA's failures once. Filtering a dataset to its best
  trajectories before cloning it is filtered (percentile) behaviour cloning
  (Chen et al. 2021, Decision Transformer, "%BC"; Emmons et al. 2022, RvS,
  "Filtered BC"); here the filter is the paper's own notion of a successful
  trajectory (one that reaches a positive reward, Kumar & Kuzovkin 2022, section
  4), applied to D_SOA only, as issue 26 part D asks. With ``--algo bc`` it is
  filtered BC itself.
- ``return-weighted``: Hong et al. (ICLR 2023), "Harnessing Mixed Offline RL
  Datasets via Trajectory Weighting", the RW sampler: it ignores the D_SOA/D_H
  labels and samples transitions over both pools with weights from their
  trajectory's return.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from uges_cli.errors import UsageError
from uges_cli.sampling.base import NaiveSampler, Sampler
from uges_cli.sampling.schedules import SCHEDULES, expert_steps


class TimedExpertSampler(Sampler):
    """Whole expert batches at ``n_expert_batches`` of ``total_steps`` steps placed by ``kind``
    (:func:`~uges_cli.sampling.schedules.expert_steps`); every other step takes a D_SOA batch.

    The placement is built once from its arguments when the sampler is made (so a
    resumed run rebuilds the same one). Steps past it (a run extended on resume) take D_SOA.

    Args:
        n_expert_batches: expert batches over the run (e.g. a UGES run's count).
        total_steps: the run's gradient steps.
        kind: ``random``, ``front-loaded`` or ``decaying``.
    """

    name = "timed"

    def __init__(self, soa, expert, batch_size, seed, n_expert_batches: int, total_steps: int, kind: str):
        super().__init__(soa, expert, batch_size, seed)
        self.kind = kind
        self._schedule_args = (int(seed), int(n_expert_batches), int(total_steps))
        self.schedule = expert_steps(kind, *self._schedule_args)

    def _choose(self, probe):
        expert = self.steps < len(self.schedule) and bool(self.schedule[self.steps])
        if expert:
            return self._draw(self.expert, self.batch_size), 1.0
        return self._draw(self.soa, self.batch_size), 0.0

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "schedule": list(self._schedule_args), "schedule_kind": self.kind}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self._schedule_args = tuple(int(x) for x in state["schedule"])
        self.kind = str(state.get("schedule_kind", self.kind))  # checkpoints before the schedule control: random
        self.schedule = expert_steps(self.kind, *self._schedule_args)


class ShuffledTimingSampler(TimedExpertSampler):
    """``shuffled``: the matched run's expert batches at uniform random steps (seeded)."""

    name = "shuffled"

    def __init__(self, soa, expert, batch_size, seed, n_expert_batches: int, total_steps: int):
        super().__init__(soa, expert, batch_size, seed, n_expert_batches, total_steps, "random")


class ScheduledTimingSampler(TimedExpertSampler):
    """``schedule``: the matched run's expert batches on a fixed schedule, ``front-loaded`` or ``decaying``."""

    name = "schedule"

    def __init__(self, soa, expert, batch_size, seed, n_expert_batches: int, total_steps: int,
                 schedule: str = "decaying"):
        if schedule not in SCHEDULES:
            raise UsageError(f"--schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
        super().__init__(soa, expert, batch_size, seed, n_expert_batches, total_steps, schedule)


def successful_soa(soa: np.ndarray, episode_of: np.ndarray, success: Sequence[bool | None]) -> np.ndarray:
    """The D_SOA transitions whose episode succeeded (``failures-removed``'s share of D_SOA).

    An episode whose success is not recorded (None) counts as failed, as in the
    dataset's own counts (:class:`~uges_cli.data.dataset_stats.DatasetStats`).

    Args:
        soa: ``[n]`` transition indices of D_SOA.
        episode_of: ``[N]`` the episode index of every transition of the dataset.
        success: one entry per episode of the dataset: True, False or None.

    Raises:
        UsageError: no D_SOA episode records its success, or none succeeded.
    """
    soa = np.asarray(soa, dtype=np.int64)
    flags = np.array([np.nan if s is None else float(bool(s)) for s in success], dtype=np.float64)
    soa_episodes = np.unique(np.asarray(episode_of, dtype=np.int64)[soa])
    if len(flags) <= (soa_episodes.max() if len(soa_episodes) else -1):
        raise UsageError(f"--sampler failures-removed: success is known for {len(flags)} episodes, "
                         f"but D_SOA has transitions of episode {int(soa_episodes.max())}")
    known = flags[soa_episodes]
    if not np.isfinite(known).any():
        raise UsageError("--sampler failures-removed needs each episode's success, but none of the dataset's "
                         "D_SOA episodes records one (a dense task collected without --success-return?)")
    if not (known == 1.0).any():
        raise UsageError(f"--sampler failures-removed: none of the {len(soa_episodes)} D_SOA episodes succeeded, "
                         f"so it would train on D_H alone (that is --sampler expert-only)")
    kept = flags[np.asarray(episode_of, dtype=np.int64)[soa]] == 1.0
    return soa[kept]


class FailuresRemovedSampler(NaiveSampler):
    """Uniform over the D_SOA transitions of successful episodes and all D_H transitions.

    Built with ``soa`` already filtered by :func:`successful_soa`; otherwise it draws
    as ``naive`` does, so the expert share of a batch is D_H's share of what is left.
    """

    name = "failures-removed"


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
