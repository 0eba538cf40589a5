"""``uges train``: offline CQL on a Q-ensemble with naive, UGES or baseline sampling.

The learner follows the dataset's action space (``--algo auto``): Discrete
actions train discrete CQL on QR-DQN critics (:mod:`uges_cli.algos.cql`), Box
actions train CQL-SAC (:mod:`uges_cli.algos.cql_sac`). Options left at None take
the learner's defaults (:data:`ALGO_DEFAULTS`: the paper's Monolith and MuJoCo
parameters), and ``config.json`` records the resolved values.

A training run lives in ``RUN/train/<name>/``::

    config.json            the resolved configuration (everything needed to rerun it)
    metrics.jsonl          one JSON object per line (format below)
    checkpoints/NNNNNNN.pt periodic checkpoints (step number, zero-padded)
    last.pt                the latest checkpoint, written atomically

``metrics.jsonl`` lines carry ``"kind"``:

- ``"train"``: ``step``, ``loss``, ``td_loss``, ``cql_loss``, ``q_mean``, ``sigma``
  (the ensemble's spread of Q(s, a) on the batch), ``expert_share`` (share of expert
  transitions in the batches since the previous line), ``eps`` (UGES's threshold),
  ``steps_per_s`` (gradient steps per second over the interval, evaluation excluded);
  losses are means over the line's interval.
- ``"eval"``: ``step``, ``episodes``, ``return_mean``, ``return_std``,
  ``success_rate``, ``length_mean``, ``normalized_score``.

``--resume`` continues from ``last.pt`` to exactly the result of an uninterrupted
run on the same machine (networks, optimizer, target networks, sampler and RNG
states are all in the checkpoint; metrics past the checkpoint are dropped).
Checkpoints load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from uges_cli.algos.factory import make_learner
from uges_cli.algos.probe import make_probe
from uges_cli.commands.train_loop import (
    CHECKPOINT_FORMAT,
    TrainingRun,
    partition,
    train_runs,
    trains_in_group,
)
from uges_cli.config.saved_runs import checkpoint_config
from uges_cli.config.train import ALGOS, TrainConfig, algo_defaults
from uges_cli.data.env_fit import check_dataset_fits_env
from uges_cli.data.minari_ids import base_name
from uges_cli.data.replay import ReplayData
from uges_cli.envs.make import make_env
from uges_cli.errors import DiskError, UgesError, UsageError
from uges_cli.nets.kernels.allocator import keep_freed_memory
from uges_cli.report.loggers import check_available as check_loggers
from uges_cli.report.loggers import open_loggers
from uges_cli.report.metrics_log import MetricsLog, median_steps_per_s, read_metrics
from uges_cli.report.metrics_log import first_eval as first_eval_in
from uges_cli.report.scoring import dataset_reference_scores
from uges_cli.run.current import changed, training_run_ignores
from uges_cli.run.run_dir import TRAIN, RunDir, resolve_dataset
from uges_cli.sampling import LABEL_FREE, POOLS_NEEDED
from uges_cli.sampling.decisions import FILENAME as DECISIONS_FILE
from uges_cli.sampling.decisions import DecisionLog
from uges_cli.sampling.setup import build_sampler, matched_values, threshold_of
from uges_cli.storage.atomic import (
    atomic_write_json,
    exclusive_folder,
    folder_in_use,
    safe_rmtree,
)
from uges_cli.storage.checkpoints import CheckpointError, load_checkpoint
from uges_cli.storage.run_paths import run_relative
from uges_cli.storage.space import write_failure

#: Per-learner values of the options left at None (the learners' own defaults).
ALGO_DEFAULTS: dict[str, dict[str, Any]] = {a: algo_defaults(a) for a in ALGOS if a != "auto"}


@dataclass
class TrainResult:
    """What a training run produced."""

    path: Path
    steps: int
    final_eval: dict[str, Any]
    first_eval: dict[str, Any]
    steps_per_s: float


ProgressFn = Callable[[dict[str, Any]], None]


def _check_resume_state(checkpoint: dict[str, Any], path: Path, hint: str) -> None:
    """What a resume reads from a checkpoint besides its config, checked before anything is written.

    Raises:
        CheckpointError: the sampler state or the metrics in progress are not JSON objects,
            or the random state is not a tensor; the checkpoint was not loaded.
    """
    for key in ("sampler", "metrics_pending"):
        if key not in checkpoint and key == "metrics_pending":
            continue
        try:
            ok = isinstance(json.loads(checkpoint[key]), dict)
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise CheckpointError(f"checkpoint {path} has an unreadable {key.replace('_', ' ')}; it was not "
                                  f"loaded ({hint})")
    if not isinstance(checkpoint.get("torch_rng"), torch.Tensor):
        raise CheckpointError(f"checkpoint {path} has no random state; it was not loaded ({hint})")


def train(cfg: TrainConfig, run: RunDir, on_progress: ProgressFn | None = None) -> TrainResult:
    """Train an offline agent on a dataset of ``run``; see the module docstring for outputs.

    A training run killed before its first checkpoint is started again by a plain
    rerun (or ``--resume``). A full disk or read-only folder ends it with a
    :class:`~uges_cli.errors.DiskError`: a run started by this call is removed,
    a resumed one stays resumable from its last complete checkpoint.

    Raises:
        UsageError: bad options or name, or the sampler needs D_SOA/D_H that the dataset lacks.
        UgesError: the run exists (without --resume or --force), another process
            writes it, the resume does not match, or its checkpoint is unusable.
        DiskError: no room or no permission to write.
    """
    result = train_group([cfg], run, [on_progress])[0]
    if isinstance(result, BaseException):
        raise result
    return result


def train_group(cfgs: list[TrainConfig], run: RunDir,
                on_progress: list[ProgressFn | None] | None = None) -> list[TrainResult | Exception]:
    """Train several runs of ``run`` at once, as one stacked ensemble where they are fusable.

    Each run is prepared, checked and written exactly as :func:`train` does it alone,
    and its files are the same as alone (:mod:`uges_cli.commands.train_loop`). A run
    whose preparation fails fails by itself; a failure while training (a full disk)
    ends every run of the group, each as :func:`train` would end it.

    Returns:
        Per config, its :class:`TrainResult` or the exception that ended it (raise it
        to report it; unexpected exceptions keep their traceback).
    """
    progress = on_progress or [None] * len(cfgs)
    attempts: list[dict[str, Any]] = [{} for _ in cfgs]
    results: list[TrainResult | Exception | None] = [None] * len(cfgs)
    prepared: list[tuple[int, TrainingRun]] = []
    failure: Exception | None = None
    with contextlib.ExitStack() as outer:
        for i, cfg in enumerate(cfgs):
            stack = outer.enter_context(contextlib.ExitStack())
            attempts[i]["stack"] = stack
            try:
                prepared.append((i, _train(cfg, run, progress[i], attempts[i])))
            except Exception as exc:
                stack.close()  # its lock and envs go now, before its folder may be removed
                results[i] = _ended_by(exc, run, attempts[i])
        try:
            for together in partition([r for _, r in prepared]):
                train_runs(together)
            for i, r in prepared:
                results[i] = _result(r)
        except Exception as exc:
            failure = exc
    if failure is not None:  # after every lock is released, so that a fresh run's folder can go
        for i, _ in prepared:
            results[i] = _ended_by(failure, run, attempts[i])
    return results  # type: ignore[return-value]


def _ended_by(exc: Exception, run: RunDir, attempt: dict[str, Any]) -> Exception:
    """The error a run ends with: a write failure becomes a one-line DiskError (a run started
    by this call is removed, a resumed one stays resumable); anything else is returned as it is."""
    if not isinstance(exc, (OSError, RuntimeError, DiskError)):
        return exc
    reason = write_failure(exc) or getattr(exc, "reason", None)
    if reason is None:
        return exc
    out, fresh = attempt.get("out"), attempt.get("fresh")
    what = f"training run {out.name}" if out is not None else "training run"
    if fresh is not None:
        safe_rmtree(fresh, run.path / TRAIN)
        return DiskError(f"{reason} while writing {what}; nothing was kept")
    if out is not None and (out / "last.pt").exists():  # resumed: what earlier runs made stays
        return DiskError(f"{reason} while writing {what}; it stays resumable from its last complete checkpoint")
    return DiskError(f"{reason} while writing {what}; nothing was kept")


def _train(cfg: TrainConfig, run: RunDir, on_progress: ProgressFn | None, attempt: dict[str, Any]) -> TrainingRun:
    """A training run checked, created or loaded, ready to train; records in ``attempt`` what a failed write
    must clean up and in ``attempt["stack"]`` what to release after training."""
    cfg.validate()
    check_loggers(cfg.loggers)  # a missing extra fails before anything is written
    ds_path = resolve_dataset(cfg.dataset, run)
    data = ReplayData.from_dataset(ds_path, device=cfg.device)
    reader = data.reader
    cfg = cfg.resolved_for(reader.action_space)
    env_spec = reader.env_spec
    if env_spec is None:
        raise UgesError(f"{ds_path.name} records no env spec, so it cannot be evaluated online")
    check_dataset_fits_env(ds_path.name, data, env_spec.id, dict(env_spec.kwargs))
    name = cfg.run_name(base_name(reader.dataset_id))
    out = run.train_dir(name)
    attempt["out"] = out
    resolved = asdict(cfg)
    resolved["dataset_path"] = run_relative(ds_path, run.path)  # relative inside the run (storage.run_paths)
    resolved["dataset_hash"] = reader.content_hash
    resolved["env_id"] = env_spec.id
    resolved["env_options"] = dict(env_spec.kwargs)
    # Float results depend on the thread count, so a resume must use the same one.
    resolved["torch_threads"] = torch.get_num_threads()

    def run_dir_of(sampler: str) -> Path:
        """The training run of ``sampler`` on the same dataset and seed (matched controls read its decisions)."""
        return run.train_dir(cfg.sibling_run_name(sampler, base_name(reader.dataset_id)))

    # A matched control records what it took from its target, so a resume (here) or
    # `uges run` (uges_cli.run.tasks.train_status) notices when that target was trained again.
    resolved.update(matched_values(cfg, run_dir_of))

    run.prepare_to_write()  # a damaged manifest is refused; dead writers' temporary files go
    ckpt_path = out / "last.pt"
    checkpoint = None
    if out.exists() and folder_in_use(out):
        raise UgesError(f"training run {out} is being written by another uges process; wait for it to finish")
    # A folder without last.pt was killed before its first checkpoint: it holds nothing
    # to continue, so a plain rerun and --resume both start it again (same result).
    unfinished = out.exists() and not ckpt_path.exists()
    if out.exists() and not cfg.resume and not cfg.force and not unfinished:
        raise UgesError(f"training run {out} already exists (use --resume to continue it or --force to restart)")
    if cfg.resume and not unfinished:
        if not out.exists():
            raise UgesError(f"nothing to resume: {out} does not exist")
        hint = f"use --force to start training run {name} again"
        checkpoint = load_checkpoint(ckpt_path, map_location=cfg.device, hint=hint)
        saved = checkpoint_config(checkpoint, ckpt_path, hint)  # a JSON object of the right types
        _check_resume_state(checkpoint, ckpt_path, hint)
        diff = changed(saved, resolved, training_run_ignores(saved.get("sampler")))
        if diff:
            raise UgesError(f"cannot resume {out}: the config differs in {', '.join(diff)}")
    # --force, or an unfinished folder: removed only once every check below has passed.
    restart = out.exists() and checkpoint is None
    if cfg.resume and checkpoint is None:
        resolved["resume"] = False  # nothing was resumed: config.json reads as a fresh start's

    needs = POOLS_NEEDED[cfg.sampler]
    pools = {"soa": ("D_SOA (role 'soa')", data.roles.soa), "expert": ("D_H (role 'expert')", data.roles.expert)}
    missing = [pools[k][0] for k in needs if len(pools[k][1]) == 0]
    if missing:
        # A combined dataset whose parts predate the labels in infos: how to get them back.
        why = data.reader.lost_labels_hint() or (f"{data.roles.unassigned} transitions have no role; "
                                                 f"roles come from `uges mix --soa ... --expert ...`")
        raise UsageError(
            f"--sampler {cfg.sampler} needs {' and '.join(pools[k][0] for k in needs)} transitions, but "
            f"{ds_path.name} has no {' and no '.join(missing)} ({why})"
        )
    soa_pool = data.roles.soa
    if cfg.sampler in LABEL_FREE and data.roles.unassigned:
        # Label-free samplers draw from the whole dataset, role or no role (a
        # dataset not made by `uges mix`, e.g. one collected or imported directly).
        assigned = np.concatenate([data.roles.soa, data.roles.expert])
        soa_pool = np.sort(np.concatenate([data.roles.soa, np.setdiff1d(np.arange(data.n), assigned)]))

    # Success is an episode attribute, read only for the sampler that filters on it.
    success = ([m.get("success") for m in reader.episode_metadata()] if cfg.sampler == "failures-removed"
               else None)
    sampler = build_sampler(cfg, soa_pool, data.roles.expert, episode_of=data.transitions.episode,
                            rewards=data.transitions.rewards, episode_success=success, run_dir_of=run_dir_of)
    if data.observations.ndim == 2:  # vector observations: freed step memory is kept (see uges_cli.nets.kernels.allocator)
        keep_freed_memory()
    torch.manual_seed(cfg.seed)
    learner = make_learner(cfg, tuple(data.observations.shape[1:]), reader.action_space)
    grouped = trains_in_group(learner, cfg)
    # A run that may train in a group draws from a torch generator of its own (its update
    # draws nothing today; its checkpoints record that generator as a run alone records torch's).
    torch_rng = torch.Generator().manual_seed(cfg.seed) if grouped else None
    # (a grouped run's UGES sampler is probed by the group's own pass, train_loop._group_step;
    # this probe serves probing samplers that draw no candidate ahead, and uncertainty-weighted's
    # per-transition refreshes, which read the run's own learner in either path)
    probe = make_probe(learner, data, keep_pass=not grouped) if sampler.needs_probe else None
    decisions = DecisionLog(out / DECISIONS_FILE, cfg.sampler, threshold_of(cfg).describe())
    log = MetricsLog(out / "metrics.jsonl")
    start = 0
    final_eval_kept = None
    if checkpoint is not None:
        learner.load_state_dict(checkpoint["learner"])
        sampler.load_state_dict(json.loads(checkpoint["sampler"]))
        (torch_rng.set_state if grouped else torch.set_rng_state)(checkpoint["torch_rng"])
        start = int(checkpoint["step"])
        log.truncate_after(start)
        decisions.resume_from(start)
        if start >= cfg.steps:
            # The final evaluation comes after the last checkpoint, so a run stopped after its
            # last step may have written it already: reuse it rather than add a second line.
            final_eval_kept = log.record_at("eval", cfg.steps)
    else:
        if restart:
            safe_rmtree(out, run.path / TRAIN)
        attempt["fresh"] = out
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "config.json", resolved)
        run.record("train", config=resolved, inputs={"dataset": str(ds_path), "content_hash": reader.content_hash},
                   outputs={"train_dir": str(out.relative_to(run.path))})

    stack = attempt["stack"]
    stack.enter_context(exclusive_folder(out, "training run"))  # one writer per training run
    env_id, env_options = env_spec.id, dict(env_spec.kwargs)
    eval_envs = [make_env(env_id, **env_options) for _ in range(cfg.eval_episodes)]
    stack.callback(lambda: [e.close() for e in eval_envs])
    live = open_loggers(cfg.loggers, out, run_name=name, config=resolved,
                        resume_step=start if checkpoint is not None else None)
    stack.callback(live.close)
    pending = json.loads(checkpoint.get("metrics_pending", "{}")) if checkpoint is not None else {}
    return TrainingRun(cfg=cfg, name=name, out=out, resolved=resolved, data=data, sampler=sampler, learner=learner,
                       probe=probe, decisions=decisions, log=log, live=live, eval_envs=eval_envs, env_id=env_id,
                       env_options=env_options, refs=dataset_reference_scores(reader.metadata, env_id), start=start,
                       on_progress=on_progress, pending=pending, final_eval_kept=final_eval_kept,
                       torch_rng=torch_rng)


def _result(r: TrainingRun) -> TrainResult:
    first = r.first_eval if r.first_eval is not None else first_eval_in(r.out / "metrics.jsonl")
    return TrainResult(r.out, r.cfg.steps, r.last_eval, first, median_steps_per_s(r.out / "metrics.jsonl"))


__all__ = ["TrainConfig", "TrainResult", "train", "train_group", "CHECKPOINT_FORMAT", "read_metrics", "ALGOS", "ALGO_DEFAULTS"]
