"""The counts of a dataset's episodes (episodes, steps, successes, returns, per source and operator label).

Kept while :func:`uges_cli.data.minari_write.write_dataset` writes (and stored in
``metadata.json``), recomputed by :meth:`uges_cli.data.minari_read.DatasetReader.stats`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class SourceCount:
    """How much one source label contributes to a dataset."""

    episodes: int = 0
    successful: int = 0
    steps: int = 0


@dataclass
class DatasetStats:
    """Counts over a dataset's episodes, kept while writing and recomputed when reading."""

    episodes: int = 0
    steps: int = 0
    successful: int = 0
    returns_sum: float = 0.0
    sources: dict[str, SourceCount] = field(default_factory=dict)
    #: Episodes whose success is not defined (no label, no ``is_success`` info): counted as
    #: not successful. In :meth:`to_dict` (what is written into metadata.json) only when nonzero.
    success_undefined: int = 0
    #: The same counts per ``operator`` label (who drove a human or modelled-human episode); in
    #: :meth:`to_dict` only when some episode has one.
    operators: dict[str, SourceCount] = field(default_factory=dict)

    def add(self, source: str, success: bool | None, steps: int, episode_return: float,
            operator: str | None = None) -> None:
        """Count one episode (``success`` None: not defined, counted in :attr:`success_undefined`)."""
        self.success_undefined += int(success is None)
        self.episodes += 1
        self.steps += steps
        self.successful += int(bool(success))
        self.returns_sum += episode_return
        groups = [self.sources.setdefault(source, SourceCount())]
        if operator is not None:
            groups.append(self.operators.setdefault(operator, SourceCount()))
        for s in groups:
            s.episodes += 1
            s.successful += int(bool(success))
            s.steps += steps

    @property
    def success_rate(self) -> float:
        return self.successful / self.episodes if self.episodes else 0.0

    @property
    def success_defined(self) -> bool:
        """False when no episode has a defined success (a dense task without a threshold)."""
        return self.success_undefined < self.episodes

    @property
    def success_text(self) -> str:
        """The success rate as printed: a percentage, or why there is none."""
        if self.success_defined:
            return f"{self.success_rate:.1%}"
        return "not defined (dense task; set --success-return)"

    @property
    def mean_return(self) -> float:
        return self.returns_sum / self.episodes if self.episodes else 0.0

    @property
    def mean_length(self) -> float:
        return self.steps / self.episodes if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "steps": self.steps,
            "successful": self.successful,
            "success_rate": self.success_rate if self.success_defined else None,
            "mean_return": self.mean_return,
            "sources": {k: vars(v) for k, v in sorted(self.sources.items())},
            **({"success_undefined": self.success_undefined} if self.success_undefined else {}),
            **({"operators": {k: vars(v) for k, v in sorted(self.operators.items())}} if self.operators else {}),
        }
