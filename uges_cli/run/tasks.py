"""What a task of ``uges run`` is, wherever it runs: a dataset (collect, mix) or a cell, and :func:`run_task`.

A *cell* is everything ``uges run`` does for one dataset x sampler x seed: a
training run and its final evaluation. A *dataset task* is a recipe's
``[collect.*]`` entry or one output of its mix (one per swept amount and, with
``per_seed``, per seed). Both are self-contained, so any executor
(:mod:`uges_cli.run.executors`) can run them in any process that sees the run
directory: a task sets its own torch threads, decides from what is on disk
whether to make, resume or skip its output (:func:`train_status`,
:func:`dataset_status`, both through :mod:`uges_cli.run.current`), seeds
everything it draws from (a training run seeds torch and its sampler;
evaluations use fixed episode seeds), and reports through ``emit`` as
:class:`CellMessage` objects, which cross process and machine boundaries. Its
outputs are written atomically and recorded in the manifest under the
manifest's lock by the commands themselves, so tasks that run at the same time
in several processes lose nothing, and the bits of an output do not depend on
which process made it or when.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from uges_cli.commands.eval import (
    Checkpoint,
    EvalConfig,
    evaluate_checkpoint,
    is_current,
    result_path,
)
from uges_cli.commands.train import TrainConfig, train_group
from uges_cli.config.collect import recorded_collect_config
from uges_cli.config.saved_runs import read_training_config
from uges_cli.data.minari_ids import dataset_id_for
from uges_cli.errors import UgesError, UsageError
from uges_cli.report.metrics_log import read_metrics
from uges_cli.rollout.evaluation import success_text
from uges_cli.run.current import (
    DATASET_IGNORES,
    changed,
    describe,
    json_round_trip,
    training_run_ignores,
)
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling.setup import matched_target, matched_values
from uges_cli.storage.shared import check_token


@dataclass
class CellTask:
    """What a worker needs to run one cell (picklable; every path absolute).

    Attributes:
        index: the task's number in the run (the datasets first, then the cells in grid order).
        run_path: the run directory.
        config: the training run's config, as the recipe makes it.
        eval_episodes: episodes of the final evaluation.
        eval_video: also write a GIF of one evaluation episode.
        threads: torch CPU threads (results depend on it, so it is always explicit).
        token: ``(path, value)`` of the driver's storage token, checked before
            anything else; None where the worker shares the driver's file system.
    """

    index: int
    run_path: str
    config: TrainConfig
    eval_episodes: int
    eval_video: bool
    threads: int
    token: tuple[str, str] | None = None

    @property
    def name(self) -> str:
        return self.config.run_name(self.config.dataset)

    @property
    def gpus(self) -> int:
        """GPUs the cell needs: one when it trains on cuda."""
        return 1 if str(self.config.device).startswith("cuda") else 0


@dataclass
class CellMessage:
    """What a running cell tells the driver.

    Attributes:
        cell: the cell's index.
        kind: ``step`` (a step started or ended) or ``progress`` (a metrics record).
        step: ``train`` or ``eval``.
        status: ``start`` / ``resumed`` at a step's start; ``done``, ``skipped``
            or ``failed`` at its end.
        detail: a few words (the result, why it was skipped, the error).
        seconds: the step's wall time (at its end).
        record: with ``progress``, the training run's metrics record.
        worker: where the cell runs (``host pid N``), with a step's start.
    """

    cell: int
    kind: str
    step: str = "train"
    status: str = ""
    detail: str = ""
    seconds: float = 0.0
    record: dict[str, Any] | None = None
    worker: str = ""


@dataclass
class CellOutcome:
    """How a task ended: ``error`` is None on success, else its one-line message.

    ``usage`` marks an error in what the user asked for (exit code 2, as ``UsageError``).
    """

    cell: int
    error: str | None = None
    failed_step: str = ""
    steps: list[CellMessage] = field(default_factory=list)
    usage: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None


Emit = Callable[[CellMessage], None]


def one_line(exc: BaseException) -> str:
    """An exception as the one line a user sees (uges's own errors as they are)."""
    if isinstance(exc, UgesError):
        return str(exc)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"unexpected {type(exc).__name__}: {first}" if first else f"unexpected {type(exc).__name__}"


def worker_label() -> str:
    """Where this code runs, for messages: ``host pid N``."""
    return f"{socket.gethostname()} pid {os.getpid()}"


# --------------------------------------------------------------------------- what is on disk


def train_status(run: RunDir, cfg: TrainConfig) -> tuple[str, int]:
    """What a training run needs: ``("new", 0)``, ``("restart", 0)``, ``("resume", step)`` or ``("done", step)``.

    Raises:
        UgesError: it exists with another config, has more steps than asked, or
            its ``last.pt`` cannot be read.
    """
    out = run.train_dir(cfg.run_name(cfg.dataset))
    if not out.exists():
        return "new", 0
    cfg_path = out / "config.json"
    if cfg_path.exists():
        try:
            saved = read_training_config(cfg_path)  # a JSON object of the right types (storage.textfiles)
        except UgesError as exc:
            raise UgesError(f"{exc}; remove {out} to train that cell again") from None
        # Options left to the learner's default (None, algo "auto") are resolved in config.json,
        # which also records what the run derived (the dataset's hash, the env): only what is wanted counts.
        want = {k: v for k, v in json_round_trip(asdict(cfg)).items()
                if v is not None and not (k == "algo" and v == "auto")}
        diff = changed(saved, want, training_run_ignores(cfg.sampler), wanted_only=True)
        if diff:
            raise UgesError(f"training run {out} exists with another config ({describe(saved, want, diff)}); "
                            f"use another --run-dir or remove it")
        _check_matched_target(run, cfg, saved, out)
    last = out / "last.pt"
    if not last.exists():
        return "restart", 0  # killed before its first checkpoint: nothing to resume
    # Truncated, foreign or tensors-only: never unpickled unsafely; the error says which.
    from uges_cli.storage.checkpoints import load_checkpoint

    step = int(load_checkpoint(last, required=("step", "config"), hint=f"remove {out} to train that cell again")["step"])
    if step > cfg.steps:
        raise UgesError(f"training run {out} is at step {step}, beyond the recipe's {cfg.steps} steps")
    if step == cfg.steps and _has_eval_at(out / "metrics.jsonl", step):
        return "done", step
    return "resume", step


def _check_matched_target(run: RunDir, cfg: TrainConfig, saved: dict[str, Any], out: Path) -> None:
    """A matched control whose target run has changed since it was trained is stale: refuse it.

    Runs made before controls recorded what they matched (no ``matched_*`` key) are not checked.
    """
    recorded = {k: saved[k] for k in ("matched_share", "matched_expert_batches") if k in saved}
    target = matched_target(cfg)
    if not recorded or target is None:
        return

    try:
        now = matched_values(cfg, lambda sampler: run.train_dir(cfg.sibling_run_name(sampler, cfg.dataset)))
    except UgesError:
        now = {}  # the target is gone or not trained yet: what this control matched no longer exists
    if now != recorded:
        raise UgesError(f"training run {out} was matched to the {target} run of the same dataset and seed, "
                        f"which has been trained again since ({recorded} then, {now or 'no decisions yet'} now); "
                        f"remove {out} to train it again")


def _has_eval_at(path: Path, step: int) -> bool:
    """Whether the metrics log has the evaluation at ``step``; a damaged log is an error naming it
    (a cut last line is not damage: :func:`uges_cli.report.metrics_log.read_metrics`)."""
    if not path.exists():
        return False
    return any(r["kind"] == "eval" and r["step"] == step for r in read_metrics(path, required=True))


# --------------------------------------------------------------------------- running a cell


def _check_shared(token: tuple[str, str] | None) -> None:
    """Refuse to run where the driver's storage token is not seen (see :mod:`uges_cli.storage.shared`)."""
    problem = check_token(*token) if token is not None else None
    if problem:
        raise UgesError(problem)


def set_threads(threads: int) -> None:
    """Torch CPU threads for this process (the float results depend on the count)."""
    import torch

    if threads > 0 and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


@dataclass
class CellGroup:
    """Cells trained in one process as one batched ensemble (``uges run --fuse``), then each evaluated.

    The members share a run directory, thread count and storage token; which of them
    really train together is decided where they run (:func:`uges_cli.commands.train.train_group`
    groups the fusable ones), so any cells may be handed out together.
    """

    cells: list[CellTask]

    @property
    def index(self) -> int:
        return self.cells[0].index

    @property
    def name(self) -> str:
        return f"{self.cells[0].name} and {len(self.cells) - 1} more cell(s)"

    @property
    def threads(self) -> int:
        return self.cells[0].threads

    @property
    def gpus(self) -> int:
        return max(c.gpus for c in self.cells)

    @property
    def indices(self) -> list[int]:
        return [c.index for c in self.cells]


def fuse_key(task: Any) -> tuple | None:
    """Cells that may train as one group have equal keys (the shapes their networks will have, as far as
    the recipe says; the worker checks the learners themselves); None for a task that runs alone."""
    if not isinstance(task, CellTask):
        return None
    c = task.config
    conservative = c.alpha is None or c.alpha > 0  # None: the learner's default weight, never 0
    return (c.algo, c.n_critics, c.n_quantiles, tuple(c.hidden or ()), c.batch_size, conservative, str(c.device),
            c.n_action_samples, c.actor_reduction, c.precision, task.threads, task.token, task.run_path)


def fuse_limit(task: Any) -> int:
    """The most cells of ``task``'s kind in one group: :data:`uges_cli.algos.cql_sac_group.MAX_GROUP` for
    CQL-SAC named in the recipe (``algo = "cql-sac"``; cells left at ``auto`` are split by the worker);
    ``uges run --fuse`` alone limits the others."""
    from uges_cli.algos.cql_sac_group import MAX_GROUP

    return MAX_GROUP if isinstance(task, CellTask) and task.config.algo == "cql-sac" else 1 << 30


def run_cell(task: CellTask, emit: Emit) -> CellOutcome:
    """Train (or resume, or skip) one cell and evaluate it; never raises for the cell's own errors."""
    return run_group(CellGroup([task]), emit)[0]


def run_group(group: CellGroup, emit: Emit) -> list[CellOutcome]:
    """Train (or resume, or skip) a group's cells together, then evaluate each; never raises for a cell's own errors.

    Returns:
        Each cell's outcome, in the group's order; a failure carries the one-line error of
        the step that failed. Interruptions (KeyboardInterrupt, SystemExit) propagate.
    """
    outcomes = [CellOutcome(t.index) for t in group.cells]
    where = worker_label()
    t0 = time.perf_counter()

    def end(i: int, step: str, status: str, detail: str, since: float) -> None:
        msg = CellMessage(group.cells[i].index, "step", step, status, detail, time.perf_counter() - since)
        outcomes[i].steps.append(msg)
        emit(msg)

    def fail(i: int, step: str, exc: BaseException, since: float) -> None:
        outcomes[i].error, outcomes[i].failed_step = one_line(exc), step
        end(i, step, "failed", outcomes[i].error, since)

    try:
        _check_shared(group.cells[0].token)
        set_threads(group.threads)
        run = RunDir(group.cells[0].run_path)
    except Exception as exc:
        for i in range(len(group.cells)):
            fail(i, "train", exc, t0)
        return outcomes
    to_train: list[tuple[int, TrainConfig, str, int]] = []
    for i, task in enumerate(group.cells):
        try:
            state, at = train_status(run, task.config)
        except Exception as exc:
            fail(i, "train", exc, t0)
            continue
        if state == "resume":
            emit(CellMessage(task.index, "step", "train", "resumed", f"from step {at}", worker=where))
        else:
            emit(CellMessage(task.index, "step", "train", "start", worker=where))
        if state == "done":
            end(i, "train", "skipped", f"complete at step {at}", t0)
        else:
            to_train.append((i, replace(task.config, resume=state == "resume", force=state == "restart"), state, at))
    if to_train:
        results = train_group([cfg for _, cfg, _, _ in to_train], run, on_progress=[
            (lambda rec, cell=group.cells[i].index: emit(CellMessage(cell, "progress", record=rec)))
            for i, _, _, _ in to_train])
        for (i, _, state, at), res in zip(to_train, results):
            if isinstance(res, Exception):
                fail(i, "train", res, t0)
                continue
            f = res.final_eval or {}
            how = f"resumed from step {at}; " if state == "resume" else ""
            nan = float("nan")
            end(i, "train", "done", f"{how}final return {f.get('return_mean', nan):.3f}, "
                                    f"success {success_text(f.get('success_rate'))}, {res.steps_per_s:.0f} steps/s", t0)
    for i, task in enumerate(group.cells):
        if outcomes[i].error is not None:
            continue
        t1 = time.perf_counter()
        emit(CellMessage(task.index, "step", "eval", "start", worker=where))
        try:
            end(i, "eval", *_evaluate(run, task), t1)
        except Exception as exc:
            fail(i, "eval", exc, t1)
    return outcomes


def _eval_paths(run: RunDir, task: CellTask) -> tuple[Checkpoint, Path, Path | None]:
    tdir = run.train_dir(task.name)
    ck = Checkpoint(tdir / "last.pt", tdir, run.path, periodic=False)
    dest = result_path(ck)
    return ck, dest, dest.with_suffix(".gif") if task.eval_video else None


def _eval_current(task: CellTask, dest: Path, video: Path | None) -> bool:
    return is_current(dest, task.config.steps, task.eval_episodes) and (video is None or video.exists())


def complete_outcome(run: RunDir, task: CellTask) -> CellOutcome | None:
    """The outcome of a cell that has nothing left to do (trained and evaluated), else None.

    Lets the driver skip finished cells without handing them to a worker.
    """
    state, at = train_status(run, task.config)
    _, dest, video = _eval_paths(run, task)
    if state != "done" or not _eval_current(task, dest, video):
        return None
    steps = [CellMessage(task.index, "step", "train", "skipped", f"complete at step {at}"),
             CellMessage(task.index, "step", "eval", "skipped", f"{dest.name} is current")]
    return CellOutcome(task.index, steps=steps)


def _evaluate(run: RunDir, task: CellTask) -> tuple[str, str]:
    ck, dest, video = _eval_paths(run, task)
    if _eval_current(task, dest, video):
        return "skipped", f"{dest.name} is current"
    ecfg = EvalConfig(target=str(ck.path), episodes=task.eval_episodes, force=True, device=task.config.device)
    r = evaluate_checkpoint(ck, ecfg, video=video).result
    return "done", f"return {r.return_mean:.3f} +- {r.return_std:.3f}, success {success_text(r.success_rate)}"


# --------------------------------------------------------------------------- datasets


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
    if recorded is not None and command == "collect":
        recorded = recorded_collect_config(recorded)
    if recorded is None:
        if command == "mix":
            # Written, then interrupted before the manifest recorded it: mix() keeps it and records it
            # when its own metadata shows exactly this mix, and refuses anything else under that name.
            return None
        raise UgesError(f"dataset {run.path / rel} exists but this run's manifest has no {command} entry for it; "
                        f"use another --run-dir")
    diff = changed(recorded, want, DATASET_IGNORES)
    if diff:
        raise UgesError(f"dataset {run.path / rel} was made with another config ({describe(recorded, want, diff)}); "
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
        _check_shared(task.token)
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


def run_task(task: CellTask | CellGroup | DatasetTask, emit: Emit) -> CellOutcome | list[CellOutcome]:
    """Run a cell, a group of cells or a dataset task (what every worker calls); a group gives a list."""
    if isinstance(task, DatasetTask):
        return run_dataset(task, emit)
    if isinstance(task, CellGroup):
        return run_group(task, emit)
    return run_cell(task, emit)


#: What a task imports on first use: the local pool's fork server imports these once, so that
#: the workers it forks start warm (otherwise each would import torch's compiler stack, which
#: the optimizers load lazily, and the data commands again). Importing starts no thread, so
#: forking afterwards is safe.
WARM_MODULES = ("uges_cli.run.tasks", "uges_cli.commands.collect", "uges_cli.commands.mix",
                "uges_cli.commands.train", "uges_cli.commands.eval", "torch.optim", "torch._dynamo", "minari")


__all__ = ["CellTask", "CellGroup", "fuse_key", "fuse_limit", "run_group", "CellMessage", "CellOutcome", "DatasetTask", "Emit", "one_line", "worker_label", "set_threads",
           "train_status", "complete_outcome", "run_cell", "dataset_status", "make_dataset", "run_dataset", "run_task",
           "WARM_MODULES"]
