"""``uges run``: execute a recipe into one run directory, step by step, resumably.

A recipe is a grid. Its datasets are made first, one after another in this
process (collect, then mix); then its *cells*, one per dataset x sampler x seed
(a training run and its final evaluation), go to an executor that runs them one
at a time, in worker processes or as Ray tasks (:mod:`uges_cli.commands.executors`);
then the report. Each step first checks whether its output is already there:

- a dataset is skipped when it exists and the manifest's entry for it records the
  same config (an existing dataset made with another config is an error: the run
  directory belongs to another experiment);
- a mix with a sweep is made one output at a time, so a sweep killed half-way
  redoes only the missing datasets;
- a training run is skipped when its ``last.pt`` is at the final step and its
  metrics hold the final evaluation; one with a ``last.pt`` below that resumes
  (``resume=True``: exactly the uninterrupted result); one killed before its first
  checkpoint starts over; one whose config.json differs from the recipe's is an error;
- an evaluation is skipped when ``RUN/eval/<name>.json`` is for the final step with
  the recipe's episode count;
- the report is rebuilt when every cell is complete (it is cheap and reads
  everything above).

Everything that can refuse the run (a changed configuration, an unreadable
checkpoint, workers that do not see the run directory) is checked before
anything is written, so a refused run leaves the run directory as it was. Then
the resolved recipe (after ``--set`` overrides) is saved as ``RUN/recipe.json``.
A cell that fails does not stop the others: the outcome lists each failure with
its one-line error, and a rerun redoes only what is missing. The run is recorded
in the manifest with what each step did.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.commands.report import ReportResult, report
from uges_cli.commands.train import TrainConfig
from uges_cli.data.minari_io import dataset_id_for
from uges_cli.errors import UgesError
from uges_cli.commands.executors import (CellMessage, CellOutcome, CellTask, Executor, InProcessExecutor,
                                         train_status)
from uges_cli.commands.executors.cell import complete_outcome
from uges_cli.commands.executors.storage import storage_token
from uges_cli.fsutil import atomic_write_json, to_json
from uges_cli.grid_order import run_in_waves, waves
from uges_cli.recipes import Recipe
from uges_cli.runs import RunDir

RECIPE_FILE = "recipe.json"


@dataclass
class StepEvent:
    """What ``run_recipe`` reports about a step.

    Attributes:
        index, total: the step's position (1-based) and the number of steps.
        kind: ``collect``, ``mix``, ``train``, ``eval`` or ``report``.
        label: what the step makes (a dataset, a training run...).
        status: ``start`` or ``resumed`` (a training run continued from its
            checkpoint) at the start; ``done``, ``skipped`` or ``failed`` at the end.
        detail: a few words (why it was skipped, the result, the error).
        seconds: wall time of the step (at the end).
        worker: where a cell's step runs (``host pid N``), at its start.
    """

    index: int
    total: int
    kind: str
    label: str
    status: str
    detail: str = ""
    seconds: float = 0.0
    worker: str = ""


@dataclass
class CellFailure:
    """A cell that did not finish: its training run's name, the step that failed, the error."""

    name: str
    step: str
    error: str


@dataclass
class RunOutcome:
    """What ``run_recipe`` did (``report`` is None when a cell failed)."""

    run_dir: Path
    steps: list[StepEvent] = field(default_factory=list)
    report: ReportResult | None = None
    seconds: float = 0.0
    failures: list[CellFailure] = field(default_factory=list)
    cells: int = 0

    def count(self, status: str, kind: str | None = None) -> int:
        return sum(1 for s in self.steps if s.status == status and (kind is None or s.kind == kind))


EventFn = Callable[[StepEvent], None]
TrainProgressFn = Callable[[TrainConfig, dict[str, Any]], None]


def _plain(d: Any) -> Any:
    """JSON round trip: what a manifest entry holds for the same data."""
    return json.loads(to_json(d))


def _manifest_config(run: RunDir, command: str, dataset_dir: str) -> dict[str, Any] | None:
    """The config of the latest manifest entry of ``command`` that wrote ``dataset_dir``."""
    found = None
    for e in run.manifest().get("entries", []):
        if e.get("command") == command and (e.get("outputs") or {}).get("dataset") == dataset_dir:
            found = e.get("config")
    return found


def _diff(a: dict[str, Any], b: dict[str, Any], ignore: tuple[str, ...]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))


def dataset_status(run: RunDir, command: str, name: str, cfg: Any) -> str | None:
    """``"done"`` if the dataset exists with this config, None if it does not exist.

    Raises:
        UgesError: it exists but was made with another config (or outside this run).
    """
    rel = f"datasets/{dataset_id_for(name)}"
    if not (run.path / rel).exists():
        return None
    recorded = _manifest_config(run, command, rel)
    want = _plain(asdict(cfg))
    if recorded is None:
        raise UgesError(f"dataset {run.path / rel} exists but this run's manifest has no {command} entry for it; "
                        f"use another --run-dir")
    diff = _diff(recorded, want, ("force", "author"))
    if diff:
        detail = ", ".join(f"{k}: {recorded.get(k)!r} -> {want.get(k)!r}" for k in diff)
        raise UgesError(f"dataset {run.path / rel} was made with another config ({detail}); "
                        f"use another --run-dir or remove it")
    return "done"


def check_run(recipe: Recipe, run: RunDir) -> None:
    """Everything that refuses ``recipe`` in ``run``, checked before anything is written.

    Raises:
        UgesError: a dataset or training run in ``run`` was made with another
            configuration, or a checkpoint there cannot be read.
    """
    for ccfg in recipe.collect.values():
        dataset_status(run, "collect", ccfg.name, ccfg)
    for mcfg in recipe.mix_configs():
        dataset_status(run, "mix", mcfg.name, mcfg)
    waves(recipe.train_configs())  # every matched control's run is in the grid
    for tcfg in recipe.train_configs():
        train_status(run, tcfg)


def run_recipe(
    recipe: Recipe,
    run: RunDir,
    on_event: EventFn | None = None,
    on_train_progress: TrainProgressFn | None = None,
    executor: Executor | None = None,
) -> RunOutcome:
    """Execute ``recipe`` into ``run``, skipping what is already complete (see the module docstring).

    Args:
        recipe: a validated recipe.
        run: the run directory.
        on_event: called at the start and end of every step, in this thread.
        on_train_progress: called with each training run's metrics records, in this thread.
        executor: runs the cells; default one after another in this process, at
            this process's torch thread count.

    Returns:
        What was done; ``failures`` lists the cells that failed (then the report
        is not rebuilt).

    Raises:
        UgesError, UsageError: the run is refused (nothing written), or a dataset
            step failed; completed steps stay complete.
    """
    import torch

    t_start = time.perf_counter()
    run = RunDir(os.path.abspath(run.path))  # every worker names it the same way, whatever its cwd
    outcome = RunOutcome(run.path)
    mixes = recipe.mix_configs()
    trains = recipe.train_configs()
    total = len(recipe.collect) + len(mixes) + 2 * len(trains) + 1
    outcome.cells = len(trains)
    check_run(recipe, run)
    executor = executor or InProcessExecutor(torch.get_num_threads())
    counter = [0]

    def emit(ev: StepEvent) -> None:
        if ev.status not in ("start", "resumed"):
            outcome.steps.append(ev)
        if on_event:
            on_event(ev)

    def step(kind: str, label: str, fn: Callable[[], tuple[str, str]]) -> None:
        counter[0] += 1
        emit(StepEvent(counter[0], total, kind, label, "start"))
        t0 = time.perf_counter()
        status, detail = fn()
        emit(StepEvent(counter[0], total, kind, label, status, detail, time.perf_counter() - t0))

    created = not run.path.exists()
    with executor:
        shared = executor.storage_token_needed()
        try:
            run.path.mkdir(parents=True, exist_ok=True)
            run.prepare_to_write()  # removes what killed cells left half-written (never a live writer's)
            with storage_token(run.path) if shared else contextlib.nullcontext() as token:
                if shared:
                    executor.check_storage(token)
                atomic_write_json(run.path / RECIPE_FILE, recipe.resolved())
                _make_datasets(recipe, run, step)
                first_cell = counter[0] + 1
                ev = recipe.eval
                tasks = [CellTask(i, str(run.path), cfg, ev.episodes, ev.video, executor.threads, token)
                         for i, cfg in enumerate(trains)]
                # Matched controls (ratio at UGES's share, shuffled timing) wait for their run.
                results = run_in_waves(
                    tasks, lambda wave: _run_cells(executor, wave, first_cell, total, emit, on_train_progress),
                    lambda task, why: _blocked(task, why, first_cell, total, emit))
        except BaseException:
            if created and run.path.is_dir() and not any(run.path.iterdir()):
                run.path.rmdir()  # refused before anything was made: leave no empty folder behind
            raise
    counter[0] += 2 * len(tasks)
    outcome.failures = [CellFailure(tasks[r.cell].name, r.failed_step, r.error or "") for r in results if not r.ok]

    def do_report() -> tuple[str, str]:
        if outcome.failures:
            return "skipped", f"{len(outcome.failures)} of {len(tasks)} cells failed; rerun to finish them"
        outcome.report = report([run.path], recipe.report, force=True)
        return "done", str(outcome.report.out)

    step("report", "report", do_report)
    outcome.seconds = time.perf_counter() - t_start
    run.record("run", recipe=recipe.resolved(), executor=executor.describe(),
               steps=[{"kind": s.kind, "label": s.label, "status": s.status, "seconds": round(s.seconds, 2)}
                      for s in outcome.steps],
               failures=[asdict(f) for f in outcome.failures],
               seconds=round(outcome.seconds, 2))
    return outcome


def _make_datasets(recipe: Recipe, run: RunDir, step: Callable[..., None]) -> None:
    """The collect and mix steps, in order (each cell reads their outputs)."""
    for name, ccfg in recipe.collect.items():
        def do_collect(ccfg: CollectConfig = ccfg) -> tuple[str, str]:
            if dataset_status(run, "collect", ccfg.name, ccfg) == "done":
                return "skipped", "exists with the same config"
            s = collect(ccfg, run).stats
            return "done", f"{s.episodes} episodes, {s.successful} successful, {s.steps} steps"

        step("collect", name, do_collect)

    for mcfg in recipe.mix_configs():
        def do_mix(mcfg: MixConfig = mcfg) -> tuple[str, str]:
            if dataset_status(run, "mix", mcfg.name, mcfg) == "done":
                return "skipped", "exists with the same config"
            (res,) = mix(mcfg, run)
            return "done", f"ratio {res.composition['ratio_achieved_counts']}, {res.stats.episodes} episodes"

        step("mix", mcfg.name, do_mix)


def _blocked(task: CellTask, why: str, first: int, total: int, emit: Callable[[StepEvent], None]) -> CellOutcome:
    """The outcome of a cell not started (the run it is matched to failed), reported as its failed training."""
    emit(StepEvent(first + 2 * task.index, total, "train", task.name, "failed", why))
    return CellOutcome(task.index, why, "train", [CellMessage(task.index, "step", "train", "failed", why)])


def _run_cells(executor: Executor, tasks: list[CellTask], first: int, total: int, emit: Callable[[StepEvent], None],
               on_train_progress: TrainProgressFn | None) -> list[CellOutcome]:
    """Hand the cells to ``executor``, turning their messages into step events.

    Cell ``i`` is steps ``first + 2i`` (its training run) and ``first + 2i + 1``
    (its evaluation), whatever order the cells finish in; ``tasks`` may be any
    subset of the grid (one wave of :func:`uges_cli.grid_order.waves`).
    """
    by_cell = {t.index: t for t in tasks}

    def on_message(msg: CellMessage) -> None:
        task = by_cell[msg.cell]
        if msg.kind == "progress":
            if on_train_progress and msg.record is not None:
                on_train_progress(task.config, msg.record)
            return
        index = first + 2 * msg.cell + (1 if msg.step == "eval" else 0)
        emit(StepEvent(index, total, msg.step, task.name, msg.status, msg.detail, msg.seconds, msg.worker))

    outcomes: dict[int, CellOutcome] = {}
    todo = []
    for task in tasks:  # finished cells are skipped here, without a worker
        done = complete_outcome(RunDir(task.run_path), task)
        if done is None:
            todo.append(task)
            continue
        outcomes[task.index] = done
        for msg in done.steps:
            on_message(msg)
    for out in executor.run(todo, on_message) if todo else []:
        outcomes[out.cell] = out
    return [outcomes[t.index] for t in tasks]
