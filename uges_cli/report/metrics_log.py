"""A training run's ``metrics.jsonl``: one JSON object per line, appended as training goes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from uges_cli.storage.textfiles import UnreadableFile, json_type, keep_jsonl_records, read_jsonl


class MetricsLog:
    """Appends JSON lines to metrics.jsonl; on resume, drops lines past the checkpoint."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, step: int) -> None:
        """Keep the records up to ``step`` (a resumed run rewrites what came after).

        Raises:
            UgesError: the log is damaged (binary, empty, a line that is not a record):
                nothing is rewritten, so nothing in it is lost. A last line cut by the
                interruption is dropped.
        """
        if not self.path.exists():
            return
        read_metrics(self.path, required=True)  # every record checked (a step of the right type) before any change
        keep_jsonl_records(self.path, lambda rec: rec["step"] <= step, "metrics log")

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


def read_metrics(path: Path, required: bool = False) -> list[dict[str, Any]]:
    """All records of a metrics.jsonl file, each with its ``kind`` (a string) and ``step`` (an integer).

    Args:
        required: the log must hold records (a training run with a checkpoint has its
            first evaluation in it): an empty one is damaged.

    Raises:
        UgesError: one line naming the file: binary, not UTF-8, a line that is not a
            JSON record (a cut last line is dropped), a record without its kind and step,
            or empty where ``required``.
    """
    path = Path(path)
    records = read_jsonl(path, "metrics log")
    for n, rec in enumerate(records, start=1):
        if not isinstance(rec.get("kind"), str) or isinstance(rec.get("step"), bool) \
                or not isinstance(rec.get("step"), int):
            raise UnreadableFile(f"metrics log {path}: record {n} has no kind and step (the file is damaged)")
        bad = next((k for k, v in rec.items() if k != "kind" and v is not None
                    and (isinstance(v, bool) or not isinstance(v, (int, float)))), None)
        if bad is not None:
            raise UnreadableFile(f"metrics log {path}: record {n}'s {bad!r} holds {json_type(rec[bad])}, "
                                 f"not a number (the file is damaged)")
    if required and not records:
        raise UnreadableFile(f"metrics log {path} is empty, but its training run has a checkpoint "
                             f"(the file is damaged)")
    return records


def first_eval(path: Path) -> dict[str, Any]:
    """The first ``eval`` record of a metrics file ({} when there is none)."""
    evals = [r for r in read_metrics(path) if r["kind"] == "eval"]
    return evals[0] if evals else {}


def median_steps_per_s(path: Path) -> float:
    """Median training speed over the run's ``train`` lines (NaN when there are none)."""
    rates = [r["steps_per_s"] for r in read_metrics(path) if r["kind"] == "train"]
    return float(np.median(rates)) if rates else float("nan")
