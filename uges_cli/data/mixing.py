"""Which episodes go into a mix, counted in successful trajectories (no I/O here).

The paper sizes a mix by its successful trajectories: at a ratio of 5:1, N
successful trajectories from the sub-optimal agent (SOA) and N/5 from the
expert. This module holds that arithmetic and the seeded choice of episodes, as
plain functions of per-episode success flags, so it can be tested on hand-made
lists and reused by anything that reads datasets.

Selection. Each source's episodes are walked in one seeded shuffled order
(:func:`shuffled_order`) and the first ``n`` successful ones met are chosen:
a uniform, seeded choice among the successful episodes. With
``include_unsuccessful`` every unsuccessful episode met before the ``n``-th
successful one is kept too: the failures "it took" to collect the successes.
Because both modes walk the same order, they choose the same successful
episodes, and a smaller size chooses a subset of a larger one (the mixes of an
``--expert-trajectories 10,20,30`` sweep are nested).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uges_cli.errors import UgesError, UsageError

#: The paper's ratio, used when none is given.
DEFAULT_RATIO = "5:1"
#: The two sides of a mix, in the order they are written. The trainer splits
#: D_SOA and D_H by the per-episode ``role`` attribute, which takes these values.
ROLES = ("soa", "expert")
_VERSION_RE = re.compile(r"-v(\d+)$")


@dataclass(frozen=True)
class Ratio:
    """A SOA:expert ratio in successful trajectories, reduced by its gcd.

    Attributes:
        soa: SOA trajectories per unit (``a`` in ``a:b``).
        expert: expert trajectories per unit (``b``).
        text: the ratio as the user wrote it (``"10:2"``), for the record.
    """

    soa: int
    expert: int
    text: str

    def __str__(self) -> str:
        return f"{self.soa}:{self.expert}"

    @property
    def value(self) -> float:
        """SOA trajectories per expert trajectory."""
        return self.soa / self.expert


def parse_ratio(text: str) -> Ratio:
    """Parse ``"SOA:expert"`` (two positive integers) and reduce it: ``"10:2"`` -> 5:1.

    Raises:
        UsageError: anything else (``5``, ``5:0``, ``0:1``, ``-1:5``, ``a:b``, ``1.5:1``).
    """
    hint = "give two positive whole numbers SOA:expert, e.g. 5:1"
    parts = [p.strip() for p in str(text).split(":")]
    if len(parts) != 2:
        raise UsageError(f"bad ratio {text!r}: {hint}")
    sides = []
    for side in parts:
        if not re.fullmatch(r"[+-]?\d+", side):
            raise UsageError(f"bad ratio {text!r}: {side!r} is not a whole number; {hint}")
        n = int(side)
        if n <= 0:
            raise UsageError(f"bad ratio {text!r}: both sides must be at least 1; {hint}")
        sides.append(n)
    a, b = sides
    g = math.gcd(a, b)
    return Ratio(a // g, b // g, f"{a}:{b}")


@dataclass(frozen=True)
class MixSize:
    """How many successful trajectories each side contributes.

    Attributes:
        soa: successful SOA trajectories.
        expert: successful expert trajectories.
    """

    soa: int
    expert: int

    @property
    def ratio_value(self) -> float:
        """Achieved SOA:expert ratio as one number."""
        return self.soa / self.expert

    @property
    def ratio_text(self) -> str:
        """Achieved ratio as counts, ``"10:2"``."""
        return f"{self.soa}:{self.expert}"


def mix_size(
    ratio: Ratio,
    available_soa: int,
    available_expert: int,
    *,
    soa_trajectories: int | None = None,
    expert_trajectories: int | None = None,
    soa_name: str = "soa",
    expert_name: str = "expert",
) -> MixSize:
    """The size of one mix, in successful trajectories per side.

    With neither size given: the largest mix the ratio allows, i.e. the largest
    ``u`` with ``u * ratio.soa <= available_soa`` and ``u * ratio.expert <=
    available_expert``. With one size given, the other follows from the ratio.
    (Both sizes at once are :class:`MixSize` directly: the ratio is then theirs.)

    Args:
        ratio: the reduced ratio.
        available_soa, available_expert: successful trajectories in each source.
        soa_trajectories, expert_trajectories: at most one of them, a fixed size.
        soa_name, expert_name: how errors name the sources (e.g. their ids).

    Raises:
        UsageError: both sizes, a size that is not positive, or one that the
            ratio does not turn into a whole number for the other side.
        UgesError: a source has fewer successful trajectories than needed (the
            message says how many it has).
    """
    if soa_trajectories is not None and expert_trajectories is not None:
        raise UsageError("give at most one of soa_trajectories and expert_trajectories with a ratio")
    for flag, v in (("--soa-trajectories", soa_trajectories), ("--expert-trajectories", expert_trajectories)):
        if v is not None and v <= 0:
            raise UsageError(f"{flag} must be a positive number, got {v}")
    if expert_trajectories is not None:
        k = expert_trajectories
        if (k * ratio.soa) % ratio.expert:
            raise UsageError(
                f"--expert-trajectories {k} at ratio {ratio.text} gives {k * ratio.soa / ratio.expert:g} "
                f"SOA trajectories: use a multiple of {ratio.expert}"
            )
        size = MixSize(k * ratio.soa // ratio.expert, k)
    elif soa_trajectories is not None:
        n = soa_trajectories
        if (n * ratio.expert) % ratio.soa:
            raise UsageError(
                f"--soa-trajectories {n} at ratio {ratio.text} gives {n * ratio.expert / ratio.soa:g} "
                f"expert trajectories: use a multiple of {ratio.soa}"
            )
        size = MixSize(n, n * ratio.expert // ratio.soa)
    else:
        u = min(available_soa // ratio.soa, available_expert // ratio.expert)
        if u == 0:
            raise UgesError(
                f"not enough successful trajectories for ratio {ratio.text}: need at least {ratio.soa} "
                f"in {soa_name} (has {available_soa}) and {ratio.expert} in {expert_name} (has {available_expert})"
            )
        return MixSize(u * ratio.soa, u * ratio.expert)
    check_available(size, available_soa, available_expert, soa_name=soa_name, expert_name=expert_name)
    return size


def check_available(
    size: MixSize, available_soa: int, available_expert: int, *, soa_name: str = "soa", expert_name: str = "expert"
) -> None:
    """Raise UgesError, saying how many there are, when a source cannot supply ``size``."""
    short = [
        f"{name} has {have} successful trajectories, the mix needs {need}"
        for name, need, have in ((soa_name, size.soa, available_soa), (expert_name, size.expert, available_expert))
        if need > have
    ]
    if short:
        raise UgesError("; ".join(short) + f" ({size.soa} SOA : {size.expert} expert)")


def shuffled_order(n_episodes: int, seed: int, role: str) -> np.ndarray:
    """The seeded order in which one source's episodes are considered, ``[n_episodes]`` int64.

    The two roles draw from independent streams of the same seed, so the SOA
    choice does not change when the expert source does.
    """
    if seed < 0:
        raise UsageError(f"--seed must be 0 or more, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, ROLES.index(role)]))
    return rng.permutation(n_episodes)


@dataclass(frozen=True)
class Selection:
    """The episodes one source contributes.

    Attributes:
        indices: ``[n]`` int64 original episode indices, increasing (the write order).
        successful: how many of them are successful.
        unsuccessful: how many are not (0 unless ``include_unsuccessful``).
    """

    indices: np.ndarray
    successful: int
    unsuccessful: int

    def __len__(self) -> int:
        return len(self.indices)


def select_episodes(
    success: Sequence[bool] | np.ndarray,
    n_successful: int,
    *,
    seed: int,
    role: str,
    include_unsuccessful: bool = False,
) -> Selection:
    """Choose ``n_successful`` successful episodes of one source (see the module docstring).

    Args:
        success: ``[n_episodes]`` success flag of each episode of the source.
        n_successful: how many successful episodes to choose.
        seed: the mix's seed.
        role: ``soa`` or ``expert`` (picks the random stream).
        include_unsuccessful: also keep the unsuccessful episodes met on the way.

    Raises:
        UgesError: the source has fewer successful episodes than ``n_successful``.
    """
    flags = np.asarray(success, dtype=bool)
    have = int(flags.sum())
    if n_successful > have:
        raise UgesError(f"{role} source has {have} successful trajectories, {n_successful} asked for")
    order = shuffled_order(len(flags), seed, role)
    ok_in_order = flags[order]  # [n_episodes] success flag along the walk
    if n_successful == 0:
        return Selection(np.empty(0, dtype=np.int64), 0, 0)
    # Position along the walk where the n-th successful episode is met.
    stop = int(np.flatnonzero(ok_in_order)[n_successful - 1]) + 1
    walked = order[:stop]
    chosen = walked if include_unsuccessful else walked[ok_in_order[:stop]]
    indices = np.sort(chosen).astype(np.int64)
    return Selection(indices, n_successful, len(indices) - n_successful)


def sweep_name(name: str, expert_trajectories: int) -> str:
    """The name of one output of an ``--expert-trajectories`` sweep: ``mix`` -> ``mix-e10``.

    A versioned name keeps its version last: ``mix-v2`` -> ``mix-e10-v2``.
    """
    m = _VERSION_RE.search(name)
    if m:
        return f"{name[: m.start()]}-e{expert_trajectories}{m.group(0)}"
    return f"{name}-e{expert_trajectories}"
