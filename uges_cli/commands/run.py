"""``uges run``: execute a recipe into one run directory, step by step, resumably.

A recipe is a grid: its datasets (each ``[collect.*]`` entry, each output of the
mix), then its *cells*, one per dataset x sampler x seed (a training run and its
final evaluation), then the report. The datasets and cells are tasks of one
graph (:class:`uges_cli.run.graph.TaskGraph`: a mix after the collections it
draws from, a cell after its dataset, a matched control after its run) that an
executor runs one at a time in this process, or several at a time in worker
processes or as Ray tasks (:mod:`uges_cli.run.executors`), each as soon as
what it reads is complete. A human-teleoperated collection runs in this process
first (it needs the terminal). Each step first checks whether its output is
already there:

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
in the manifest with what each step did. A dataset that fails stops the run
(the tasks still running are stopped; everything complete stays complete).
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.commands.report import ReportResult, report
from uges_cli.commands.train import TrainConfig
from uges_cli.errors import UgesError, UsageError
from uges_cli.run.executors import Executor, InProcessExecutor
from uges_cli.run.graph import Grouping, TaskGraph, matched_run, waves
from uges_cli.run.recipes import Recipe
from uges_cli.run.run_dir import RunDir
from uges_cli.run.tasks import (
    CellGroup,
    CellMessage,
    CellOutcome,
    CellTask,
    DatasetTask,
    complete_outcome,
    dataset_status,
    fuse_key,
    fuse_limit,
    run_task,
    train_status,
)
from uges_cli.storage.atomic import atomic_write_json
from uges_cli.storage.shared import storage_token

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
    fuse: int = 1,
) -> RunOutcome:
    """Execute ``recipe`` into ``run``, skipping what is already complete (see the module docstring).

    Args:
        recipe: a validated recipe.
        run: the run directory.
        on_event: called at the start and end of every step, in this thread.
        on_train_progress: called with each training run's metrics records, in this thread.
        executor: runs the datasets and cells; default one after another in this
            process, at this process's torch thread count.
        fuse: at most this many ready cells of the same network shapes train in one
            process as one batched ensemble (``uges run --fuse``); 1: each cell alone.
            A cell's files are the same either way.

    Returns:
        What was done; ``failures`` lists the cells that failed (then the report
        is not rebuilt).

    Raises:
        UgesError, UsageError: the run is refused (nothing written), a dataset
            step failed, or the executor's local Ray instance did not start;
            completed steps stay complete.
    """
    import torch

    t_start = time.perf_counter()
    run = RunDir(os.path.abspath(run.path))  # every worker names it the same way, whatever its cwd
    outcome = RunOutcome(run.path)
    trains = recipe.train_configs()
    outcome.cells = len(trains)
    check_run(recipe, run)
    executor = executor or InProcessExecutor(torch.get_num_threads())

    def emit(ev: StepEvent) -> None:
        if ev.status not in ("start", "resumed"):
            outcome.steps.append(ev)
        if on_event:
            on_event(ev)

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
                plan = _Plan(recipe, run, executor.threads, token)
                total = plan.steps + 1
                on_message = _messages(plan, total, emit, on_train_progress)
                graph = TaskGraph(plan.tasks, plan.deps, plan.cost,
                                  lambda task, failed: _blocked(plan, task, failed, total, emit),
                                  in_order=executor.jobs == 1, fatal=[t.index for t in plan.datasets],
                                  grouping=Grouping(fuse_key, CellGroup, fuse, executor.jobs, fuse_limit))
                _finish_without_workers(plan, graph, on_message)
                if not graph.done:
                    try:
                        executor.run(graph, on_message)
                    finally:
                        # A worker stopped mid-write (SIGKILLed after its grace, or killed from outside) is gone
                        # now: what it left half-written goes at once, not at the next command.
                        run.clean_dead_writers()
                _raise_dataset_failure(plan, graph)
        except BaseException:
            if created and run.path.is_dir() and not any(run.path.iterdir()):
                run.path.rmdir()  # refused before anything was made: leave no empty folder behind
            raise
    cells = plan.cells
    outcome.failures = [CellFailure(t.name, r.failed_step, r.error or "")
                        for t in cells if not (r := graph.outcomes[t.index]).ok]

    def do_report() -> tuple[str, str]:
        if outcome.failures:
            return "skipped", f"{len(outcome.failures)} of {len(cells)} cells failed; rerun to finish them"
        outcome.report = report([run.path], recipe.report, force=True)
        return "done", str(outcome.report.out)

    emit(StepEvent(total, total, "report", "report", "start"))
    t0 = time.perf_counter()
    status, detail = do_report()
    emit(StepEvent(total, total, "report", "report", status, detail, time.perf_counter() - t0))
    outcome.seconds = time.perf_counter() - t_start
    run.record("run", recipe=recipe.resolved(), executor=executor.describe(),
               steps=[{"kind": s.kind, "label": s.label, "status": s.status, "seconds": round(s.seconds, 2)}
                      for s in outcome.steps],
               failures=[asdict(f) for f in outcome.failures],
               seconds=round(outcome.seconds, 2))
    return outcome


class _Plan:
    """The run's tasks: datasets first (collect entries, then mix outputs), then the cells in grid order.

    ``deps`` says what each task reads; ``cost`` (in training steps, where the
    work is) orders the ready tasks (see :class:`uges_cli.run.graph.TaskGraph`).
    """

    def __init__(self, recipe: Recipe, run: RunDir, threads: int, token: tuple[str, str] | None):
        path = str(run.path)
        collects = [DatasetTask(i, path, "collect", label, cfg, threads, token)
                    for i, (label, cfg) in enumerate(recipe.collect.items())]
        mixes = [DatasetTask(len(collects) + i, path, "mix", cfg.name, cfg, threads, token)
                 for i, cfg in enumerate(recipe.mix_configs())]
        self.datasets = collects + mixes
        first = len(self.datasets)
        ev = recipe.eval
        self.cells = [CellTask(first + i, path, cfg, ev.episodes, ev.video, threads, token)
                      for i, cfg in enumerate(recipe.train_configs())]
        self.tasks: list[Any] = self.datasets + self.cells
        self.steps = first + 2 * len(self.cells)
        self.deps: dict[int, list[int]] = {}
        made_by = {t.name: t.index for t in self.datasets}
        agent_users: dict[Any, int] = {}
        for t in collects:
            cfg = t.config
            if cfg.policy in ("soa", "expert") and cfg.agent is None:
                # Collections that train (or reuse) the agent in the same RUN/agents folder, in recipe order.
                key = cfg.agent_name
                if key in agent_users:
                    self.deps[t.index] = [agent_users[key]]
                agent_users[key] = t.index
        every_collect = [t.index for t in collects]
        for t in mixes:
            sources = [made_by.get(t.config.soa), made_by.get(t.config.expert)]
            self.deps[t.index] = every_collect if None in sources else sources  # a path or id: wait for all
        every_dataset = [t.index for t in self.datasets]
        run_of = {t.name: t.index for t in self.cells}
        for t in self.cells:
            data = made_by.get(t.config.dataset)
            self.deps[t.index] = every_dataset if data is None else [data]
            target = matched_run(t.config)
            if target is not None:
                self.deps[t.index].append(run_of[target])  # checked by waves() in check_run
        self.cost = {t.index: float(t.config.steps) for t in self.cells}
        self.cost.update({t.index: 1.0 for t in self.datasets})
        self.by_index = {t.index: t for t in self.tasks}

    def step_of(self, task: Any, step: str) -> int:
        """The step number of a task's step (a cell's training, then its evaluation)."""
        if isinstance(task, DatasetTask):
            return task.index + 1
        first = len(self.datasets)
        return first + 1 + 2 * (task.index - first) + (1 if step == "eval" else 0)


def _messages(plan: _Plan, total: int, emit: Callable[[StepEvent], None],
              on_train_progress: TrainProgressFn | None) -> Callable[[CellMessage], None]:
    """The driver's handler of task messages: step events, and training records for ``on_train_progress``."""

    def on_message(msg: CellMessage) -> None:
        task = plan.by_index[msg.cell]
        if msg.kind == "progress":
            if on_train_progress and msg.record is not None and isinstance(task, CellTask):
                on_train_progress(task.config, msg.record)
            return
        label = task.label if isinstance(task, DatasetTask) else task.name
        emit(StepEvent(plan.step_of(task, msg.step), total, msg.step, label, msg.status, msg.detail, msg.seconds,
                       msg.worker))

    return on_message


def _finish_without_workers(plan: _Plan, graph: TaskGraph, on_message: Callable[[CellMessage], None]) -> None:
    """What needs no worker: skip complete datasets and cells, and collect human demonstrations (a terminal)."""
    run = RunDir(plan.tasks[0].run_path) if plan.tasks else None
    for task in plan.datasets:
        if task.kind == "collect" and task.config.policy == "human":
            graph.finish(task.index, run_task(task, on_message))
        elif dataset_status(run, task.kind, task.config.name, task.config) == "done":
            msg = CellMessage(task.index, "step", task.kind, "skipped", "exists with the same config")
            on_message(msg)
            graph.finish(task.index, CellOutcome(task.index, steps=[msg]))
        if graph.stopped:
            return
    for task in plan.cells:
        done = complete_outcome(run, task)
        if done is not None:
            for msg in done.steps:
                on_message(msg)
            graph.finish(task.index, done)


def _raise_dataset_failure(plan: _Plan, graph: TaskGraph) -> None:
    """A dataset that failed stops the run with its error (exit 2 when it is the user's input)."""
    for task in plan.datasets:
        out = graph.outcomes.get(task.index)
        if out is not None and not out.ok:
            raise (UsageError if out.usage else UgesError)(out.error or f"{task.kind} {task.label} failed")
    if graph.stopped:
        raise UgesError("the run stopped before its datasets were made; run it again")


def _blocked(plan: _Plan, task: CellTask, failed: str, total: int, emit: Callable[[StepEvent], None]) -> CellOutcome:
    """The outcome of a cell not started (the run it is matched to failed), reported as its failed training."""
    why = f"not started: the run it is matched to, {failed}, did not finish; rerun to train both"
    emit(StepEvent(plan.step_of(task, "train"), total, "train", task.name, "failed", why))
    return CellOutcome(task.index, why, "train", [CellMessage(task.index, "step", "train", "failed", why)])
