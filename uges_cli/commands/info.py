"""``uges info``: what is in a dataset or a run directory."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uges_cli.data.dataset_stats import DatasetStats
from uges_cli.data.minari_ids import is_dataset_dir
from uges_cli.data.minari_read import open_dataset
from uges_cli.errors import UgesError
from uges_cli.run.run_dir import RunDir, resolve_dataset


@dataclass
class DatasetSummary:
    """A dataset's identity, spaces, counts and provenance."""

    path: Path
    dataset_id: str
    env_id: str | None
    env_options: dict[str, Any]
    observation_space: str
    action_space: str
    algorithm_name: str
    author: str
    content_hash: str
    stats: DatasetStats
    ref_scores: tuple[float, float] | None
    composition: dict[str, Any] = field(default_factory=dict)
    combined_from: list[str] = field(default_factory=list)
    labels_hint: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "dataset_id": self.dataset_id,
            "env_id": self.env_id,
            "env_options": self.env_options,
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "algorithm_name": self.algorithm_name,
            "author": self.author,
            "content_hash": self.content_hash,
            "stats": self.stats.to_dict(),
            "ref_scores": list(self.ref_scores) if self.ref_scores else None,
            "composition": self.composition,
            "combined_from": self.combined_from,
            "labels_hint": self.labels_hint,
        }


@dataclass
class RunSummary:
    """The datasets (and later trainings) of a run directory."""

    path: Path
    datasets: list[DatasetSummary]
    entries: int

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "manifest_entries": self.entries,
                "datasets": [d.to_dict() for d in self.datasets]}


def summarize_dataset(path: Path) -> DatasetSummary:
    """Read a dataset folder's metadata and per-episode labels."""
    ds = open_dataset(path)
    meta = ds.metadata
    spec = ds.env_spec
    author = meta.get("author", "")
    if isinstance(author, (list, set, tuple)):
        author = ", ".join(sorted(map(str, author)))
    refs = None
    if "ref_min_score" in meta and "ref_max_score" in meta:
        refs = (float(meta["ref_min_score"]), float(meta["ref_max_score"]))
    return DatasetSummary(
        path=ds.path,
        dataset_id=ds.dataset_id,
        env_id=spec.id if spec is not None else None,
        env_options=dict(spec.kwargs) if spec is not None else {},
        observation_space=str(ds.observation_space),
        action_space=str(ds.action_space),
        algorithm_name=str(meta.get("algorithm_name", "")),
        author=str(author),
        content_hash=ds.content_hash,
        stats=ds.stats(),
        ref_scores=refs,
        composition=dict(ds.uges.get("composition", {})),
        combined_from=ds.combined_from,
        labels_hint=ds.lost_labels_hint(),
    )


def info(ref: str, run: RunDir | None = None) -> DatasetSummary | RunSummary:
    """Describe ``ref``: a run directory, or a dataset (name in ``run``, id, or path).

    Raises:
        UgesError: ``ref`` is neither.
    """
    p = Path(ref)
    if p.is_dir() and not is_dataset_dir(p) and RunDir(p).is_run():
        r = RunDir(p)
        datasets = [summarize_dataset(r.datasets_dir / i) for i in r.dataset_ids()]
        return RunSummary(p, datasets, len(r.manifest().get("entries", [])))
    if p.is_dir() and not is_dataset_dir(p) and not (p / "metadata.json").is_file():
        raise UgesError(f"{ref} is neither a run directory nor a Minari dataset")
    return summarize_dataset(resolve_dataset(ref, run))
