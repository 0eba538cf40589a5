"""The in-memory episode that every part of uges passes around.

Minari's convention is kept: an episode of T steps holds T+1 observations (the
last one is the observation after the final step) and T actions, rewards,
terminations and truncations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uges_cli.errors import UgesError

#: Source labels that uges writes. Imports may bring other labels.
KNOWN_SOURCES = ("random", "scripted", "soa", "human", "expert")


class InvalidEpisode(UgesError, ValueError):
    """Arrays that cannot form an episode (counts that do not match). Exit code 1.

    A ValueError too, for callers that catch that. ``problem`` is the message
    without its subject, for readers that name the dataset and episode index
    (``f"{where}: episode {i} {exc.problem}"``).
    """

    def __init__(self, problem: str):
        super().__init__(f"an episode {problem}")
        self.problem = problem


@dataclass
class Episode:
    """One trajectory.

    Attributes:
        observations: ``[T+1, *obs_shape]``.
        actions: ``[T, *action_shape]``.
        rewards: ``[T]`` float.
        terminations: ``[T]`` bool; True at a step that ended the MDP (no bootstrap).
        truncations: ``[T]`` bool; True at a step cut by a time limit (bootstrap).
        source: which policy made it (``scripted``, ``random``, ``soa``, ``human``...).
        success: whether the episode reached the task's goal; None where the task defines
            no success (a dense task collected without ``--success-return``).
        seed: the ``reset`` seed, when known.
        extra: per-episode metadata kept as is (str/int/float/bool values).
        infos: the env's numeric per-step infos, ``{key: [T+1]}`` (the reset's, then each
            step's), e.g. Monolith's ``distance``; stored in the dataset's ``infos`` group.
            The success flags (``is_success``) are not here: they follow ``success``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    source: str
    success: bool | None
    seed: int | None = None
    extra: dict = field(default_factory=dict)
    infos: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.actions)
        if len(self.observations) != n + 1:
            raise InvalidEpisode(
                f"has {len(self.observations)} observations for {n} actions (needs {n + 1}: one after the last step)"
            )
        for name in ("rewards", "terminations", "truncations"):
            if len(getattr(self, name)) != n:
                raise InvalidEpisode(f"has {len(getattr(self, name))} {name} for {n} actions")
        for key, values in self.infos.items():
            if len(values) != n + 1:
                raise InvalidEpisode(f"has {len(values)} entries of infos/{key} for {n} actions (needs {n + 1})")

    @property
    def length(self) -> int:
        """Number of steps (transitions)."""
        return len(self.actions)

    @property
    def episode_return(self) -> float:
        """Undiscounted sum of rewards."""
        return float(np.sum(self.rewards, dtype=np.float64))
