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

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from uges_cli.algos.factory import algo_for, make_learner
from uges_cli.data.env_fit import check_dataset_fits_env
from uges_cli.data.minari_io import base_name
from uges_cli.data.replay import ReplayData
from uges_cli.config.train import (ALGOS, CONTINUOUS_ONLY, DISCRETE_ONLY, RESUMABLE_CHANGES, TrainConfig,
                                    algo_defaults)
from uges_cli.errors import UgesError, UsageError
from uges_cli.evaluation import evaluate
from uges_cli.envs.make import make_env
from uges_cli.fsutil import atomic_save, atomic_write_json
from uges_cli.metrics_log import MetricsLog, median_steps_per_s, read_metrics
from uges_cli.metrics_log import first_eval as first_eval_in
from uges_cli.scoring import dataset_reference_scores
from uges_cli.runs import RunDir, resolve_dataset
from uges_cli.sampling import POOLS_NEEDED, SAMPLERS, Threshold, make_sampler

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


def _comparable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k not in RESUMABLE_CHANGES}


def train(cfg: TrainConfig, run: RunDir, on_progress: ProgressFn | None = None) -> TrainResult:
    """Train an offline agent on a dataset of ``run``; see the module docstring for outputs.

    Raises:
        UsageError: bad options, or the sampler needs D_SOA/D_H that the dataset lacks.
        UgesError: the run exists (without --resume or --force), or the resume does not match.
    """
    cfg.validate()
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
    resolved = asdict(cfg)
    resolved["dataset_path"] = str(ds_path)
    resolved["dataset_hash"] = reader.content_hash
    resolved["env_id"] = env_spec.id
    resolved["env_options"] = dict(env_spec.kwargs)
    # Float results depend on the thread count, so a resume must use the same one.
    resolved["torch_threads"] = torch.get_num_threads()

    if out.exists() and not cfg.resume:
        if not cfg.force:
            raise UgesError(f"training run {out} already exists (use --resume to continue it or --force to restart)")
    ckpt_path = out / "last.pt"
    checkpoint = None
    if cfg.resume:
        if not ckpt_path.exists():
            raise UgesError(f"nothing to resume: {ckpt_path} does not exist")
        checkpoint = torch.load(ckpt_path, weights_only=True, map_location=cfg.device)
        saved = json.loads(checkpoint["config"])
        diff = sorted(k for k in set(_comparable(saved)) | set(_comparable(resolved))
                      if _comparable(saved).get(k) != _comparable(resolved).get(k))
        if diff:
            raise UgesError(f"cannot resume {out}: the config differs in {', '.join(diff)}")
    elif out.exists() and cfg.force:
        import shutil

        shutil.rmtree(out)

    needs = POOLS_NEEDED[cfg.sampler]
    pools = {"soa": ("D_SOA (role 'soa')", data.roles.soa), "expert": ("D_H (role 'expert')", data.roles.expert)}
    missing = [pools[k][0] for k in needs if len(pools[k][1]) == 0]
    if missing:
        raise UsageError(
            f"--sampler {cfg.sampler} needs {' and '.join(pools[k][0] for k in needs)} transitions, but "
            f"{ds_path.name} has no {' and no '.join(missing)} ({data.roles.unassigned} transitions have no role; "
            f"roles come from `uges mix --soa ... --expert ...`)"
        )
    soa_pool = data.roles.soa
    if cfg.sampler == "naive" and data.roles.unassigned:
        # Naive sampling is uniform over the whole dataset, role or no role (a
        # dataset not made by `uges mix`, e.g. one collected or imported directly).
        assigned = np.concatenate([data.roles.soa, data.roles.expert])
        soa_pool = np.sort(np.concatenate([data.roles.soa, np.setdiff1d(np.arange(data.n), assigned)]))
    sampler = make_sampler(
        cfg.sampler, soa_pool, data.roles.expert, cfg.batch_size, cfg.seed,
        threshold=Threshold.parse(cfg.threshold, cfg.threshold_scale), expert_ratio=cfg.expert_ratio,
    )
    torch.manual_seed(cfg.seed)
    learner = make_learner(cfg, tuple(data.observations.shape[1:]), reader.action_space)
    log = MetricsLog(out / "metrics.jsonl")
    start = 0
    if checkpoint is not None:
        learner.load_state_dict(checkpoint["learner"])
        sampler.load_state_dict(json.loads(checkpoint["sampler"]))
        torch.set_rng_state(checkpoint["torch_rng"])
        start = int(checkpoint["step"])
        log.truncate_after(start)
    else:
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "config.json", resolved)
        run.record("train", config=resolved, inputs={"dataset": str(ds_path), "content_hash": reader.content_hash},
                   outputs={"train_dir": str(out.relative_to(run.path))})

    env_id, env_options = env_spec.id, dict(env_spec.kwargs)
    eval_envs = [make_env(env_id, **env_options) for _ in range(cfg.eval_episodes)]

    def act(obs: np.ndarray) -> np.ndarray:
        return learner.act(torch.as_tensor(obs, device=cfg.device)).cpu().numpy()

    refs = dataset_reference_scores(reader.metadata, env_id)

    def run_eval(step: int) -> dict[str, Any]:
        res = evaluate(act, env_id, env_options, cfg.eval_episodes, envs=eval_envs, refs=refs).to_dict()
        rec = {"kind": "eval", "step": step, **res}
        log.write(rec)
        if on_progress:
            on_progress(rec)
        return rec

    def save(step: int) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "config": json.dumps(resolved),
            "learner": learner.state_dict(),
            "sampler": json.dumps(sampler.state_dict()),
            "torch_rng": torch.get_rng_state(),
        }
        # The periodic checkpoint first, then last.pt: both complete or absent.
        atomic_save(out / "checkpoints" / f"{step:07d}.pt", lambda tmp: torch.save(state, tmp))
        atomic_save(ckpt_path, lambda tmp: torch.save(state, tmp))

    first_eval = None
    last_eval = None
    try:
        if start == 0:
            first_eval = run_eval(0)
        acc: dict[str, float] = {}
        acc_n = 0
        share_sum = 0.0
        t_last = time.perf_counter()
        steps_done_since = 0
        for step in range(start + 1, cfg.steps + 1):
            idx = sampler.next_batch()
            share_sum += sampler.last_expert_share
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
                if on_progress:
                    on_progress(rec)
                acc, acc_n, share_sum, steps_done_since, t_last = {}, 0, 0.0, 0, time.perf_counter()
            if cfg.eval_every and step % cfg.eval_every == 0 and step != cfg.steps:
                last_eval = run_eval(step)
                t_last = time.perf_counter()
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save(step)
                t_last = time.perf_counter()
        last_eval = run_eval(cfg.steps) if start < cfg.steps or last_eval is None else last_eval
    finally:
        for e in eval_envs:
            e.close()
    if first_eval is None:
        first_eval = first_eval_in(out / "metrics.jsonl")
    sps = median_steps_per_s(out / "metrics.jsonl")
    return TrainResult(out, cfg.steps, last_eval, first_eval, sps)


__all__ = ["TrainConfig", "TrainResult", "train", "read_metrics", "ALGOS", "ALGO_DEFAULTS"]
