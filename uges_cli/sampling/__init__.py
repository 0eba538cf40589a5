"""Batch samplers: which transitions the learner trains on next.

A sampler knows two index pools, D_SOA (sub-optimal agent data) and D_H (human or
expert data), and nothing about networks: the learner hands it the ensemble's
uncertainty, either of the batch just trained on (:meth:`Sampler.observe`) or,
before the update, of candidate transitions through a probe callable
(:data:`Probe`, passed to :meth:`Sampler.next_batch`); the sampler answers with
the indices of the next batch. Samplers are seeded and resumable through
``state_dict`` / ``load_state_dict``; no torch is imported here.

Samplers (``--sampler``):

- ``naive``: uniform over the whole mixed dataset (the paper's baseline).
- ``uges``: Algorithm 1 of the paper and its rules, see :mod:`uges_cli.sampling.uges`.
- ``soa-only``, ``expert-only``: one pool only.
- ``ratio``: a fixed share of expert transitions in every batch (0.5 is RLPD's
  symmetric sampling); at a UGES run's share it is the matched-share control.
- ``shuffled``: as many whole expert batches as a UGES run, at random steps (the
  matched-timing control), see :mod:`uges_cli.sampling.controls`.
- ``schedule``: as many whole expert batches as a UGES run, front-loaded or on a
  decaying density (:mod:`uges_cli.sampling.schedules`): timing without the signal.
- ``failures-removed``: uniform over D_SOA's successful episodes and all of D_H.
- ``return-weighted``: Hong et al. 2023's label-free return-weighted trajectory
  sampling over both pools.
- ``uncertainty-weighted``: transitions of both pools drawn by the ensemble's spread
  at the policy's action, with an expert floor (:mod:`uges_cli.sampling.per_transition`).

Each step's decision goes to the run's decisions log (:mod:`uges_cli.sampling.decisions`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from uges_cli.errors import UsageError
from uges_cli.sampling.base import (
    ExpertOnlySampler,
    NaiveSampler,
    Probe,
    RatioSampler,
    Sampler,
    SoaOnlySampler,
    Uncertainty,
)
from uges_cli.sampling.controls import (
    FailuresRemovedSampler,
    ReturnWeightedSampler,
    ScheduledTimingSampler,
    ShuffledTimingSampler,
    return_weights,
    successful_soa,
)
from uges_cli.sampling.per_transition import UncertaintyWeightedSampler, spread_weights
from uges_cli.sampling.schedules import SCHEDULES
from uges_cli.sampling.uges import RULES, Threshold, UgesSampler, relative_sigma

SAMPLERS = ("naive", "uges", "soa-only", "expert-only", "ratio", "shuffled", "schedule", "failures-removed",
            "return-weighted", "uncertainty-weighted")
#: Controls that place the expert batches of another run (``--match``) at steps of their own.
EXPERT_BATCH_CONTROLS = ("shuffled", "schedule")
#: The pools each sampler draws from and so needs non-empty ("naive" and
#: "return-weighted" ignore the labels and draw from whatever the dataset holds).
POOLS_NEEDED: dict[str, tuple[str, ...]] = {
    "naive": (), "uges": ("soa", "expert"), "ratio": ("soa", "expert"), "soa-only": ("soa",),
    "expert-only": ("expert",), "shuffled": ("soa", "expert"), "schedule": ("soa", "expert"),
    "failures-removed": ("soa", "expert"), "return-weighted": (), "uncertainty-weighted": ("soa", "expert"),
}
#: Samplers that read the ensemble's uncertainty (refused without one: one critic, behaviour cloning).
NEEDS_ENSEMBLE = ("uges", "uncertainty-weighted")
#: Samplers that ignore the D_SOA/D_H labels (a dataset without roles is one pool for them).
LABEL_FREE = ("naive", "return-weighted")
#: ``expert_ratio = "match:<sampler>"``: the share of that sampler's run of the same dataset and seed.
MATCH_PREFIX = "match:"


def parse_expert_ratio(value: float | str) -> float | str:
    """A share in [0, 1], or the name of the sampler to match (``"match:uges"`` -> ``"uges"``).

    Raises:
        UsageError: anything else.
    """
    if isinstance(value, str) and value.strip().lower().startswith(MATCH_PREFIX):
        target = value.strip()[len(MATCH_PREFIX):].strip()
        if target not in SAMPLERS:
            raise UsageError(f"--expert-ratio {value}: {target!r} is not a sampler (known: {', '.join(SAMPLERS)})")
        return target
    try:
        share = float(value)
    except (TypeError, ValueError):
        share = float("nan")
    if not 0.0 <= share <= 1.0:
        raise UsageError(f"--expert-ratio must be a share in [0, 1] or match:<sampler> (e.g. match:uges), "
                         f"got {value!r}")
    return share


def make_sampler(
    name: str,
    soa: np.ndarray,
    expert: np.ndarray,
    batch_size: int,
    seed: int,
    threshold: Threshold | None = None,
    expert_ratio: float = 0.5,
    *,
    n_critics: int | None = None,
    total_steps: int | None = None,
    n_expert_batches: int | None = None,
    probabilities: np.ndarray | None = None,
    schedule: str = "decaying",
    episode_of: np.ndarray | None = None,
    episode_success: Sequence[bool | None] | None = None,
    uw_temperature: float = 1.0,
    expert_floor: float = 0.1,
    uw_refresh_every: int = 100,
) -> Sampler:
    """Build the sampler ``name`` over the two pools.

    Args:
        threshold: ``uges``: its rule and eps.
        expert_ratio: ``ratio``: the expert share of each batch (a number here;
            ``match:`` specs are resolved by the trainer).
        n_critics: the ensemble size, when known: ``uges`` needs at least 2.
        total_steps, n_expert_batches: ``shuffled``, ``schedule``: the run's length and its expert batches.
        schedule: ``schedule``: ``front-loaded`` or ``decaying``.
        episode_of, episode_success: ``failures-removed``: each transition's episode and each
            episode's success (True, False, or None where not recorded).
        probabilities: ``return-weighted``: per-transition weights (:func:`return_weights`).
        uw_temperature, expert_floor, uw_refresh_every: ``uncertainty-weighted``: the softmax
            temperature over the standardised spread, the least D_H share of each batch, and the
            steps between two measurements of the spread.

    Raises:
        UsageError: unknown sampler, a pool it needs is empty, or a needed option is missing.
    """
    if name not in SAMPLERS:
        raise UsageError(f"unknown sampler {name!r} (known: {', '.join(SAMPLERS)})")
    if name in NEEDS_ENSEMBLE and n_critics is not None and n_critics < 2:
        raise UsageError(f"--sampler {name} needs an ensemble (--critics 2 or more): with {n_critics} critic "
                         f"sigma is 0 on every transition")
    needs_soa = "soa" in POOLS_NEEDED[name]
    needs_expert = "expert" in POOLS_NEEDED[name]
    if name in LABEL_FREE and len(soa) + len(expert) == 0:
        raise UsageError("the dataset has no transitions")
    if needs_soa and len(soa) == 0:
        raise UsageError(f"--sampler {name} needs D_SOA transitions (episodes with role 'soa'), the dataset has none")
    if needs_expert and len(expert) == 0:
        raise UsageError(
            f"--sampler {name} needs D_H transitions (episodes with role 'expert'), the dataset has none")
    if name == "naive":
        return NaiveSampler(soa, expert, batch_size, seed)
    if name == "soa-only":
        return SoaOnlySampler(soa, expert, batch_size, seed)
    if name == "expert-only":
        return ExpertOnlySampler(soa, expert, batch_size, seed)
    if name == "ratio":
        return RatioSampler(soa, expert, batch_size, seed, float(expert_ratio))
    if name == "shuffled":
        if total_steps is None or n_expert_batches is None:
            raise UsageError("--sampler shuffled needs the UGES run to match (its expert batches)")
        return ShuffledTimingSampler(soa, expert, batch_size, seed, n_expert_batches, total_steps)
    if name == "schedule":
        if total_steps is None or n_expert_batches is None:
            raise UsageError("--sampler schedule needs the UGES run to match (its expert batches)")
        return ScheduledTimingSampler(soa, expert, batch_size, seed, n_expert_batches, total_steps, schedule)
    if name == "failures-removed":
        if episode_of is None or episode_success is None:
            raise UsageError("--sampler failures-removed needs the dataset's episodes and their success")
        return FailuresRemovedSampler(successful_soa(soa, episode_of, episode_success), expert, batch_size, seed)
    if name == "return-weighted":
        if probabilities is None:
            raise UsageError("--sampler return-weighted needs the trajectories' returns")
        return ReturnWeightedSampler(soa, expert, batch_size, seed, probabilities)
    if name == "uncertainty-weighted":
        return UncertaintyWeightedSampler(soa, expert, batch_size, seed, uw_temperature, expert_floor,
                                          uw_refresh_every)
    return UgesSampler(soa, expert, batch_size, seed, threshold)


__all__ = [
    "SAMPLERS", "POOLS_NEEDED", "LABEL_FREE", "NEEDS_ENSEMBLE", "MATCH_PREFIX", "RULES", "SCHEDULES", "EXPERT_BATCH_CONTROLS", "Sampler",
    "NaiveSampler", "SoaOnlySampler", "ExpertOnlySampler", "RatioSampler", "UgesSampler", "ShuffledTimingSampler",
    "ScheduledTimingSampler", "FailuresRemovedSampler", "ReturnWeightedSampler", "UncertaintyWeightedSampler", "Threshold", "Uncertainty", "Probe",
    "make_sampler", "parse_expert_ratio", "relative_sigma", "return_weights", "spread_weights",
    "successful_soa",
]
