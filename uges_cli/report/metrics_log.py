"""A training run's ``metrics.jsonl``: one JSON object per line, appended as training goes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from uges_cli.storage.atomic import atomic_write_text
from uges_cli.storage.textfiles import read_jsonl


class MetricsLog:
    """Appends JSON lines to metrics.jsonl; on resume, drops lines past the checkpoint."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, step: int) -> None:
        """Keep the lines up to ``step`` (a resumed run rewrites what came after)."""
        if not self.path.exists():
            return
        keep = []
        # Bytes decoded leniently: a damaged line is dropped like a cut one, never a UnicodeDecodeError.
        for line in self.path.read_bytes().decode("utf-8", "replace").splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    keep.append(line)
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by the interruption
        atomic_write_text(self.path, "".join(k + "\n" for k in keep))

    def record_at(self, kind: str, step: int) -> dict[str, Any] | None:
        """The last ``kind`` record at ``step``, or None when there is none."""
        if not self.path.exists():
            return None
        found = [r for r in read_metrics(self.path) if r.get("kind") == kind and r.get("step") == step]
        return found[-1] if found else None

    def write(self, record: dict[str, Any]) -> None:
        """Append one record."""
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=float) + "\n")


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """All records of a metrics.jsonl file."""
    # A damaged line is a one-line error naming the file and line (a cut last line is dropped).
    return read_jsonl(Path(path), "metrics log")


def first_eval(path: Path) -> dict[str, Any]:
    """The first ``eval`` record of a metrics file ({} when there is none)."""
    evals = [r for r in read_metrics(path) if r["kind"] == "eval"]
    return evals[0] if evals else {}


def median_steps_per_s(path: Path) -> float:
    """Median training speed over the run's ``train`` lines (NaN when there are none)."""
    rates = [r["steps_per_s"] for r in read_metrics(path) if r["kind"] == "train"]
    return float(np.median(rates)) if rates else float("nan")
