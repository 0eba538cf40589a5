"""The dataset steps of a recipe as tasks an executor runs like cells, and :func:`run_task` for either.

A recipe's ``[collect.*]`` entries and each output of its mix (one per swept
amount and, with ``per_seed``, per seed) are :class:`DatasetTask` objects. Like
a cell, a dataset task is self-contained: it sets its torch threads, decides
from the run directory whether its dataset is already there with the same
config (then it is skipped; with another config it fails, which
:func:`uges_cli.commands.run.check_run` refuses before anything is written),
and reports through ``emit``. Its dataset is written atomically and recorded in
the manifest under the manifest's lock by ``collect``/``mix`` themselves, so
tasks that run at the same time in several processes lose nothing, and the
bits of a dataset do not depend on which process made it or when.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

from uges_cli.run.executors.cell import (CellMessage, CellOutcome, CellTask, Emit, json_round_trip, one_line,
                                              run_cell, set_threads, worker_label)
from uges_cli.run.executors.storage import check_token
from uges_cli.data.minari_ids import dataset_id_for
from uges_cli.errors import UgesError, UsageError
from uges_cli.run.run_dir import RunDir


@dataclass
class DatasetTask:
    """What a worker needs to make one dataset of a recipe (picklable; every path absolute).

    Attributes:
        index: the task's number in the run (the datasets come first).
        run_path: the run directory.
        kind: ``collect`` or ``mix``.
        label: the recipe's collect entry, or the mix output's name.
        config: a ``CollectConfig`` or a ``MixConfig`` (of exactly one output).
        threads: torch CPU threads (an agent's training depends on the count).
        token: as :attr:`CellTask.token`.
    """

    index: int
    run_path: str
    kind: str
    label: str
    config: Any
    threads: int
    token: tuple[str, str] | None = None

    @property
    def name(self) -> str:
        return self.config.name or self.label

    @property
    def gpus(self) -> int:
        """GPUs the task needs: one when it trains an agent on cuda."""
        return 1 if str(getattr(self.config, "device", "") or "").startswith("cuda") else 0


def _manifest_config(run: RunDir, command: str, dataset_dir: str) -> dict[str, Any] | None:
    """The config of the latest manifest entry of ``command`` that wrote ``dataset_dir``."""
    found = None
    for e in run.manifest().get("entries", []):
        if e.get("command") == command and (e.get("outputs") or {}).get("dataset") == dataset_dir:
            found = e.get("config")
    return found


def dataset_status(run: RunDir, command: str, name: str, cfg: Any) -> str | None:
    """``"done"`` if the dataset exists with this config, None if it is to be made.

    None also for a mix on disk that the manifest does not record (a run interrupted
    between writing it and recording it): ``mix`` keeps it if it is exactly this mix.

    Raises:
        UgesError: it exists but was made with another config (or outside this run).
    """
    rel = f"datasets/{dataset_id_for(name)}"
    if not (run.path / rel).exists():
        return None
    recorded = _manifest_config(run, command, rel)
    want = json_round_trip(asdict(cfg))
    if recorded is None:
        if command == "mix":
            # Written, then interrupted before the manifest recorded it: mix() keeps it and records it
            # when its own metadata shows exactly this mix, and refuses anything else under that name.
            return None
        raise UgesError(f"dataset {run.path / rel} exists but this run's manifest has no {command} entry for it; "
                        f"use another --run-dir")
    diff = sorted(k for k in set(recorded) | set(want)
                  if k not in ("force", "author") and recorded.get(k) != want.get(k))
    if diff:
        detail = ", ".join(f"{k}: {recorded.get(k)!r} -> {want.get(k)!r}" for k in diff)
        raise UgesError(f"dataset {run.path / rel} was made with another config ({detail}); "
                        f"use another --run-dir or remove it")
    return "done"


def make_dataset(run: RunDir, kind: str, cfg: Any) -> tuple[str, str]:
    """Collect or mix one dataset unless it is there: ``(status, detail)`` for the step line."""
    from uges_cli.commands.collect import collect
    from uges_cli.commands.mix import mix

    if dataset_status(run, kind, cfg.name, cfg) == "done":
        return "skipped", "exists with the same config"
    if kind == "collect":
        s = collect(cfg, run).stats
        return "done", f"{s.episodes} episodes, {s.successful} successful, {s.steps} steps"
    (res,) = mix(cfg, run)
    return "done", f"ratio {res.composition['ratio_achieved_counts']}, {res.stats.episodes} episodes"


def run_dataset(task: DatasetTask, emit: Emit) -> CellOutcome:
    """Make (or skip) one dataset; never raises for its own errors (they are in the outcome)."""
    outcome = CellOutcome(task.index)
    t0 = time.perf_counter()
    emit(CellMessage(task.index, "step", task.kind, "start", worker=worker_label()))
    try:
        if task.token is not None:
            problem = check_token(*task.token)
            if problem:
                raise UgesError(problem)
        set_threads(task.threads)
        status, detail = make_dataset(RunDir(task.run_path), task.kind, task.config)
    except Exception as exc:
        outcome.error, outcome.failed_step = one_line(exc), task.kind
        outcome.usage = isinstance(exc, UsageError)
        status, detail = "failed", outcome.error
    msg = CellMessage(task.index, "step", task.kind, status, detail, time.perf_counter() - t0)
    outcome.steps.append(msg)
    emit(msg)
    return outcome


def run_task(task: CellTask | DatasetTask, emit: Emit) -> CellOutcome:
    """Run a cell or a dataset task (what every worker calls)."""
    if isinstance(task, DatasetTask):
        return run_dataset(task, emit)
    return run_cell(task, emit)


#: What a task imports on first use: a fork server imports these once, so that the
#: workers it forks start warm (otherwise each would import torch's compiler stack,
#: which the optimizers load lazily, and the data commands again). Importing
#: starts no thread, so forking afterwards is safe.
WARM_MODULES = ("uges_cli.run.executors.tasks", "uges_cli.commands.collect", "uges_cli.commands.mix",
                "uges_cli.commands.train", "uges_cli.commands.eval", "torch.optim", "torch._dynamo", "minari")


__all__ = ["DatasetTask", "dataset_status", "make_dataset", "run_dataset", "run_task", "WARM_MODULES"]
