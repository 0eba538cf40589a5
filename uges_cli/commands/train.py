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
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from uges_cli.algos.factory import make_learner
from uges_cli.algos.probe import make_probe
from uges_cli.config.train import ALGOS, TrainConfig, algo_defaults, checkpoint_config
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
from uges_cli.rollout.evaluation import evaluate
from uges_cli.run.current import changed, training_run_ignores
from uges_cli.run.run_dir import TRAIN, RunDir, resolve_dataset
from uges_cli.sampling import LABEL_FREE, POOLS_NEEDED
from uges_cli.sampling.decisions import FILENAME as DECISIONS_FILE
from uges_cli.sampling.decisions import DecisionLog
from uges_cli.sampling.setup import build_sampler, matched_values, threshold_of
from uges_cli.storage.atomic import (
    atomic_save,
    atomic_write_json,
    exclusive_folder,
    folder_in_use,
    safe_rmtree,
)
from uges_cli.storage.checkpoints import CheckpointError, load_checkpoint
from uges_cli.storage.run_paths import run_relative
from uges_cli.storage.space import write_failure

CHECKPOINT_FORMAT = 1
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
    attempt: dict[str, Any] = {}
    try:
        with contextlib.ExitStack() as stack:
            attempt["stack"] = stack
            return _train(cfg, run, on_progress, attempt)
    except (OSError, RuntimeError, DiskError) as exc:
        reason = write_failure(exc) or getattr(exc, "reason", None)
        if reason is None:
            raise
        out, fresh = attempt.get("out"), attempt.get("fresh")
        what = f"training run {out.name}" if out is not None else "training run"
        if fresh is not None:
            safe_rmtree(fresh, run.path / TRAIN)
            raise DiskError(f"{reason} while writing {what}; nothing was kept") from None
        if out is not None and (out / "last.pt").exists():  # resumed: what earlier runs made stays
            raise DiskError(f"{reason} while writing {what}; it stays resumable from its last "
                            f"complete checkpoint") from None
        raise DiskError(f"{reason} while writing {what}; nothing was kept") from None


def _train(cfg: TrainConfig, run: RunDir, on_progress: ProgressFn | None, attempt: dict[str, Any]) -> TrainResult:
    """The body of :func:`train`; records in ``attempt`` what a failed write must clean up."""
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

    sampler = build_sampler(cfg, soa_pool, data.roles.expert, episode_of=data.transitions.episode,
                            rewards=data.transitions.rewards, run_dir_of=run_dir_of)
    if data.observations.ndim == 2:  # vector observations: freed step memory is kept (see uges_cli.nets.kernels.allocator)
        keep_freed_memory()
    torch.manual_seed(cfg.seed)
    learner = make_learner(cfg, tuple(data.observations.shape[1:]), reader.action_space)
    probe = make_probe(learner, data) if sampler.needs_probe else None
    decisions = DecisionLog(out / DECISIONS_FILE, cfg.sampler, threshold_of(cfg).describe())
    log = MetricsLog(out / "metrics.jsonl")
    start = 0
    final_eval_kept = None
    if checkpoint is not None:
        learner.load_state_dict(checkpoint["learner"])
        sampler.load_state_dict(json.loads(checkpoint["sampler"]))
        torch.set_rng_state(checkpoint["torch_rng"])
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

    attempt["stack"].enter_context(exclusive_folder(out, "training run"))  # one writer per training run
    env_id, env_options = env_spec.id, dict(env_spec.kwargs)
    eval_envs = [make_env(env_id, **env_options) for _ in range(cfg.eval_episodes)]

    def act(obs: np.ndarray) -> np.ndarray:
        return learner.act(torch.as_tensor(obs, device=cfg.device)).cpu().numpy()

    refs = dataset_reference_scores(reader.metadata, env_id)

    def run_eval(step: int) -> dict[str, Any]:
        res = evaluate(act, env_id, env_options, cfg.eval_episodes, envs=eval_envs, refs=refs).to_dict()
        rec = {"kind": "eval", "step": step, **res}
        log.write(rec)
        live.log(rec)
        if on_progress:
            on_progress(rec)
        return rec

    def save(step: int, pending: dict[str, Any]) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "config": json.dumps(resolved),
            "learner": learner.state_dict(),
            "sampler": json.dumps(sampler.state_dict()),
            "torch_rng": torch.get_rng_state(),
            # The running sums of the metrics line in progress: a resume between two
            # log steps writes the same averages as an uninterrupted run.
            "metrics_pending": json.dumps(pending),
        }
        decisions.save()  # before last.pt, so that a resumable checkpoint always has its decisions
        # The periodic checkpoint first, then last.pt: both complete or absent.
        atomic_save(out / "checkpoints" / f"{step:07d}.pt", lambda tmp: torch.save(state, tmp))
        atomic_save(ckpt_path, lambda tmp: torch.save(state, tmp))

    first_eval = None
    last_eval = final_eval_kept
    live = open_loggers(cfg.loggers, out, run_name=name, config=resolved,
                        resume_step=start if checkpoint is not None else None)
    try:
        if start == 0:
            first_eval = run_eval(0)
        pending = json.loads(checkpoint.get("metrics_pending", "{}")) if checkpoint is not None else {}
        acc: dict[str, float] = dict(pending.get("acc", {}))
        acc_n = int(pending.get("n", 0))
        share_sum = float(pending.get("share_sum", 0.0))
        t_last = time.perf_counter()
        steps_done_since = 0
        for step in range(start + 1, cfg.steps + 1):
            idx = sampler.next_batch(probe=probe)
            share_sum += sampler.last_expert_share
            decisions.append(step, sampler.last_expert_share, sampler.last_signal, sampler.last_eps)
            metrics = learner.update(data.batch(idx))
            sampler.observe(metrics["sigma"])
            for k, v in metrics.items():
                acc[k] = acc.get(k, 0.0) + float(v)
            acc_n += 1
            steps_done_since += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                dt = now - t_last
                rec = {"kind": "train", "step": step, **{k: v / acc_n for k, v in acc.items()},
                       "expert_share": share_sum / acc_n, **{k: v for k, v in sampler.metrics().items() if k != "expert_share"},
                       "steps_per_s": steps_done_since / dt if dt > 0 else float("nan"),}
                log.write(rec)
                live.log(rec)
                if on_progress:
                    on_progress(rec)
                acc, acc_n, share_sum, steps_done_since, t_last = {}, 0, 0.0, 0, time.perf_counter()
            if cfg.eval_every and step % cfg.eval_every == 0 and step != cfg.steps:
                last_eval = run_eval(step)
                t_last = time.perf_counter()
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save(step, {"acc": acc, "n": acc_n, "share_sum": share_sum})
                t_last = time.perf_counter()
        last_eval = run_eval(cfg.steps) if start < cfg.steps or last_eval is None else last_eval
    finally:
        live.close()
        for e in eval_envs:
            e.close()
    if first_eval is None:
        first_eval = first_eval_in(out / "metrics.jsonl")
    sps = median_steps_per_s(out / "metrics.jsonl")
    return TrainResult(out, cfg.steps, last_eval, first_eval, sps)


__all__ = ["TrainConfig", "TrainResult", "train", "read_metrics", "ALGOS", "ALGO_DEFAULTS"]
