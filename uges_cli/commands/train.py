"""``uges train``: offline CQL on a Q-ensemble with naive, UGES or baseline sampling.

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
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from uges_cli.data.replay import ReplayData
from uges_cli.errors import UgesError, UsageError
from uges_cli.evaluation import evaluate
from uges_cli.envs.make import make_env
from uges_cli.fsutil import atomic_save, atomic_write_json, atomic_write_text, to_json
from uges_cli.runs import RunDir, resolve_dataset
from uges_cli.sampling import SAMPLERS, Threshold, make_sampler

CHECKPOINT_FORMAT = 1
#: Config fields that may differ between a run and its resume.
RESUMABLE_CHANGES = ("steps", "resume", "force")


@dataclass
class TrainConfig:
    """Options of ``uges train`` (defaults: the paper's Monolith parameters).

    Attributes:
        dataset: dataset name in the run, id or path.
        sampler: naive | uges | soa-only | expert-only | ratio.
        threshold: UGES's eps: ``auto`` or a positive number (units of Q).
        threshold_scale: with ``auto``, expert when sigma > scale x running mean of sigma.
        expert_ratio: with ``ratio``, the expert share of each batch.
        steps: gradient steps.
        seed: seeds network init and the sampler.
        batch_size, n_critics (M), n_quantiles, lr, gamma, alpha (CQL weight),
        target_update_interval, hidden: the learner's parameters.
        eval_every, eval_episodes: online evaluation schedule (0 = only at start and end).
        checkpoint_every: periodic checkpoints (``last.pt`` is written at each).
        log_every: steps per ``train`` metrics line.
        name: training run name; default ``<dataset>-<sampler>-s<seed>``.
        device: ``cpu`` or ``cuda``.
    """

    dataset: str = "mix"
    sampler: str = "uges"
    threshold: str = "auto"
    threshold_scale: float = 1.0
    expert_ratio: float = 0.5
    steps: int = 50_000
    seed: int = 0
    batch_size: int = 32
    n_critics: int = 10
    n_quantiles: int = 200
    lr: float = 1e-4
    gamma: float = 0.99
    alpha: float = 4.0
    target_update_interval: int = 500
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    eval_every: int = 5000
    eval_episodes: int = 20
    checkpoint_every: int = 5000
    log_every: int = 500
    name: str | None = None
    device: str = "cpu"
    resume: bool = False
    force: bool = False

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        if self.sampler not in SAMPLERS:
            raise UsageError(f"unknown sampler {self.sampler!r} (known: {', '.join(SAMPLERS)})")
        Threshold.parse(self.threshold, self.threshold_scale)
        positive = ("steps", "batch_size", "n_critics", "n_quantiles", "target_update_interval",
                    "checkpoint_every", "log_every", "eval_episodes")
        for key in positive:
            if getattr(self, key) <= 0:
                raise UsageError(f"--{key.replace('_', '-')} must be a positive number, got {getattr(self, key)}")
        if self.eval_every < 0:
            raise UsageError(f"--eval-every must be >= 0, got {self.eval_every}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UsageError(f"--lr must be a positive number, got {self.lr}")
        if not 0 < self.gamma <= 1:
            raise UsageError(f"--gamma must be in (0, 1], got {self.gamma}")
        if self.alpha < 0:
            raise UsageError(f"--alpha must be >= 0, got {self.alpha}")
        if not 0 <= self.expert_ratio <= 1:
            raise UsageError(f"--expert-ratio must be in [0, 1], got {self.expert_ratio}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise UsageError(f"--device {self.device}: no CUDA device here")

    def run_name(self, dataset_name: str) -> str:
        return self.name or f"{dataset_name}-{self.sampler}-s{self.seed}"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise UsageError(f"unknown train option(s): {', '.join(sorted(unknown))}")
        return cls(**d)


@dataclass
class TrainResult:
    """What a training run produced."""

    path: Path
    steps: int
    final_eval: dict[str, Any]
    first_eval: dict[str, Any]
    steps_per_s: float


ProgressFn = Callable[[dict[str, Any]], None]


def _learner_config(cfg: TrainConfig):
    from uges_cli.algos.cql import DiscreteCQLConfig

    return DiscreteCQLConfig(
        n_critics=cfg.n_critics, n_quantiles=cfg.n_quantiles, lr=cfg.lr, gamma=cfg.gamma,
        alpha=cfg.alpha, target_update_interval=cfg.target_update_interval, hidden_sizes=tuple(cfg.hidden),
        seed=cfg.seed, device=cfg.device,
    )


def _make_learner(cfg: TrainConfig, data: ReplayData, n_actions: int):
    from uges_cli.algos.cql import DiscreteCQLLearner

    obs_shape = tuple(data.observations.shape[1:])
    return DiscreteCQLLearner(obs_shape, n_actions, _learner_config(cfg))


def _comparable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k not in RESUMABLE_CHANGES}


class _MetricsLog:
    """Appends JSON lines to metrics.jsonl; on resume, drops lines past the checkpoint."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    keep.append(line)
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by the interruption
        atomic_write_text(self.path, "".join(k + "\n" for k in keep))

    def write(self, record: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=float) + "\n")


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
    if not hasattr(reader.action_space, "n"):
        raise UsageError(f"{ds_path.name} has continuous actions; the discrete CQL learner needs Discrete actions")
    env_spec = reader.env_spec
    if env_spec is None:
        raise UgesError(f"{ds_path.name} records no env spec, so it cannot be evaluated online")
    name = cfg.run_name(reader.dataset_id.rsplit("-v", 1)[0])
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

    needs = {"uges": ("soa", "expert"), "ratio": ("soa", "expert"), "soa-only": ("soa",),
             "expert-only": ("expert",)}.get(cfg.sampler, ())
    pools = {"soa": ("D_SOA (role 'soa')", data.roles.soa), "expert": ("D_H (role 'expert')", data.roles.expert)}
    missing = [pools[k][0] for k in needs if len(pools[k][1]) == 0]
    if missing:
        raise UsageError(
            f"--sampler {cfg.sampler} needs {' and '.join(pools[k][0] for k in needs)} transitions, but "
            f"{ds_path.name} has no {' and no '.join(missing)} ({data.roles.unassigned} transitions have no role; "
            f"roles come from `uges mix --soa ... --expert ...`)"
        )
    sampler = make_sampler(
        cfg.sampler, data.roles.soa, data.roles.expert, cfg.batch_size, cfg.seed,
        threshold=Threshold.parse(cfg.threshold, cfg.threshold_scale), expert_ratio=cfg.expert_ratio,
    )
    torch.manual_seed(cfg.seed)
    learner = _make_learner(cfg, data, int(reader.action_space.n))
    log = _MetricsLog(out / "metrics.jsonl")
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

    def run_eval(step: int) -> dict[str, Any]:
        res = evaluate(act, env_id, env_options, cfg.eval_episodes, envs=eval_envs).to_dict()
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
        first_eval = _first_eval_from_log(out / "metrics.jsonl")
    sps = _mean_steps_per_s(out / "metrics.jsonl")
    return TrainResult(out, cfg.steps, last_eval, first_eval, sps)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """All records of a metrics.jsonl file."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def _first_eval_from_log(path: Path) -> dict[str, Any]:
    evals = [r for r in read_metrics(path) if r["kind"] == "eval"]
    return evals[0] if evals else {}


def _mean_steps_per_s(path: Path) -> float:
    rates = [r["steps_per_s"] for r in read_metrics(path) if r["kind"] == "train"]
    return float(np.median(rates)) if rates else float("nan")


__all__ = ["TrainConfig", "TrainResult", "train", "read_metrics", "to_json"]
