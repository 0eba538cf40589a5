"""The data's own behaviour, beside the learners': the pools a mix was drawn from, and their score.

A report shows, for each pool a run's mix drew from, the score of the policy that made it on its
own collection starts (D_SOA: the sub-optimal agent as it collected): what an offline learner on
that data should at least reach.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

__all__ = ["Pool", "behaviour_lines"]


class Pool(NamedTuple):
    """The pool one side of a mix was drawn from, as the mix recorded it."""

    dataset: str
    successful: int
    episodes: int
    #: its mean episode return (and that normalised), where success is not defined (a dense task)
    mean_return: float | None = None
    normalized: float | None = None


def behaviour_lines(runs: Sequence[Any]) -> list[str]:
    """The data's own score beside the learners': each pool's success rate over the episodes it holds
    (on a dense task, where success is not defined, its mean return, normalised where the dataset has
    reference scores), i.e. its behaviour policy on its collection starts (D_SOA: the sub-optimal agent
    as it collected)."""
    seen: dict[tuple[str, str], Pool] = {}
    for r in runs:
        for role, pool in sorted(r.pools.items(), key=lambda kv: kv[0] != "soa"):  # D_SOA first
            seen.setdefault((role, pool.dataset), pool)
    names = {"soa": "D_SOA", "expert": "D_H"}
    lines = []
    for (role, ds), pool in seen.items():
        if not pool.episodes:
            continue
        if pool.mean_return is None:
            score = f"success {pool.successful / pool.episodes:.3f} ({pool.successful} of {pool.episodes} episodes)"
        else:
            norm = "" if pool.normalized is None else f", normalised {pool.normalized:.1f}"
            score = f"mean return {pool.mean_return:.1f}{norm} over {pool.episodes} episodes"
        lines.append(f"{names.get(role, role)} {ds}: {score}: the behaviour policy that made it, on its own "
                     f"collection starts")
    return lines
