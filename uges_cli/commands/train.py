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

from uges_cli.data.replay import ReplayData
from uges_cli.errors import UgesError, UsageError
from uges_cli.evaluation import evaluate
from uges_cli.envs.make import make_env
from uges_cli.fsutil import atomic_save, atomic_write_json, atomic_write_text, to_json
from uges_cli.runs import RunDir, resolve_dataset
from uges_cli.sampling import SAMPLERS, Threshold, make_sampler

CHECKPOINT_FORMAT = 1
ALGOS = ("auto", "discrete-cql", "cql-sac")
#: Per-learner defaults of the options left at None (paper: Monolith; MuJoCo).
ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "discrete-cql": {"batch_size": 32, "lr": 1e-4, "alpha": 4.0},
    "cql-sac": {"batch_size": 256, "lr": 3e-4, "actor_lr": 1e-4, "alpha": 5.0},
}
#: Options that only one learner reads (a non-default value for the other is an error).
DISCRETE_ONLY = ("n_quantiles", "target_update_interval")
CONTINUOUS_ONLY = ("actor_lr", "n_action_samples", "auto_alpha", "alpha_threshold", "actor_reduction", "precision")
#: Config fields that may differ between a run and its resume.
RESUMABLE_CHANGES = ("steps", "resume", "force")


@dataclass
class TrainConfig:
    """Options of ``uges train`` (None: the learner's default, see ``ALGO_DEFAULTS``).

    Attributes:
        dataset: dataset name in the run, id or path.
        algo: ``auto`` (from the dataset's action space), ``discrete-cql`` or ``cql-sac``.
        sampler: naive | uges | soa-only | expert-only | ratio.
        threshold: UGES's eps: ``auto`` or a positive number (units of Q).
        threshold_scale: with ``auto``, expert when sigma > scale x running mean of sigma.
        expert_ratio: with ``ratio``, the expert share of each batch.
        steps: gradient steps.
        seed: seeds network init and the sampler.
        batch_size, n_critics (M), lr (critic), gamma, alpha (CQL weight), hidden:
            the learner's parameters.
        n_quantiles, target_update_interval: discrete CQL only.
        actor_lr, n_action_samples, auto_alpha (learn CQL's Lagrange multiplier),
        alpha_threshold, actor_reduction (``min`` | ``mean`` over the ensemble),
        precision (``auto`` | ``fp32`` | ``bf16``): CQL-SAC only.
        eval_every, eval_episodes: online evaluation schedule (0 = only at start and end).
        checkpoint_every: periodic checkpoints (``last.pt`` is written at each).
        log_every: steps per ``train`` metrics line.
        name: training run name; default ``<dataset>-<sampler>-s<seed>``.
        device: ``cpu`` or ``cuda``.
    """

    dataset: str = "mix"
    algo: str = "auto"
    sampler: str = "uges"
    threshold: str = "auto"
    threshold_scale: float = 1.0
    expert_ratio: float = 0.5
    steps: int = 50_000
    seed: int = 0
    batch_size: int | None = None
    n_critics: int = 10
    n_quantiles: int = 200
    lr: float | None = None
    gamma: float = 0.99
    alpha: float | None = None
    target_update_interval: int = 500
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    actor_lr: float | None = None
    n_action_samples: int = 10
    auto_alpha: bool = True
    alpha_threshold: float = 10.0
    actor_reduction: str = "min"
    precision: str = "auto"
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
        if self.algo not in ALGOS:
            raise UsageError(f"unknown algo {self.algo!r} (known: {', '.join(ALGOS)})")
        if self.sampler not in SAMPLERS:
            raise UsageError(f"unknown sampler {self.sampler!r} (known: {', '.join(SAMPLERS)})")
        Threshold.parse(self.threshold, self.threshold_scale)
        positive = ("steps", "batch_size", "n_critics", "n_quantiles", "target_update_interval",
                    "checkpoint_every", "log_every", "eval_episodes", "n_action_samples")
        for key in positive:
            v = getattr(self, key)
            if v is not None and v <= 0:
                raise UsageError(f"--{key.replace('_', '-')} must be a positive number, got {v}")
        if self.eval_every < 0:
            raise UsageError(f"--eval-every must be >= 0, got {self.eval_every}")
        for key in ("lr", "actor_lr"):
            v = getattr(self, key)
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise UsageError(f"--{key.replace('_', '-')} must be a positive number, got {v}")
        if not 0 < self.gamma <= 1:
            raise UsageError(f"--gamma must be in (0, 1], got {self.gamma}")
        if self.alpha is not None and not (self.alpha >= 0 and math.isfinite(self.alpha)):
            raise UsageError(f"--alpha must be >= 0, got {self.alpha}")
        if not math.isfinite(self.alpha_threshold):
            raise UsageError(f"--alpha-threshold must be a number, got {self.alpha_threshold}")
        if self.actor_reduction not in ("min", "mean"):
            raise UsageError(f"--actor-reduction must be min or mean, got {self.actor_reduction!r}")
        from uges_cli.algos.cql_sac import PRECISIONS

        if self.precision not in PRECISIONS:
            raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not 0 <= self.expert_ratio <= 1:
            raise UsageError(f"--expert-ratio must be in [0, 1], got {self.expert_ratio}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise UsageError(f"--device {self.device}: no CUDA device here")

    def resolved_for(self, action_space) -> "TrainConfig":
        """A copy for the dataset's ``action_space``: ``algo`` decided, Nones filled.

        Raises:
            UsageError: ``--algo`` does not fit the action space, or an option of
                the other learner was given.
        """
        algo = algo_for(action_space)
        if self.algo not in ("auto", algo):
            kind = "Discrete" if algo == "discrete-cql" else "continuous (Box)"
            raise UsageError(f"--algo {self.algo} does not fit this dataset: its actions are {kind}; "
                             f"use --algo {algo} (or auto)")
        other = CONTINUOUS_ONLY if algo == "discrete-cql" else DISCRETE_ONLY
        defaults = {f.name: f.default for f in fields(self)}
        given = [k for k in other if getattr(self, k) != defaults[k]]
        if given:
            raise UsageError(f"{', '.join('--' + k.replace('_', '-') for k in given)}: not an option of "
                             f"{algo} (the learner for this dataset's actions)")
        filled = {k: v for k, v in ALGO_DEFAULTS[algo].items() if getattr(self, k) is None}
        return replace(self, algo=algo, **filled)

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


def algo_for(action_space) -> str:
    """The learner for an action space: ``discrete-cql`` (Discrete) or ``cql-sac`` (1-D Box)."""
    if hasattr(action_space, "n"):
        return "discrete-cql"
    shape = getattr(action_space, "shape", None)
    if hasattr(action_space, "low") and shape is not None and len(shape) == 1:
        return "cql-sac"
    raise UsageError(f"uges trains on Discrete or 1-D Box actions, not {action_space}")


def make_learner(cfg: TrainConfig, obs_shape: tuple[int, ...], action_space):
    """The learner of a resolved config (see ``TrainConfig.resolved_for``) for these spaces."""
    if cfg.algo == "discrete-cql":
        from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner

        return DiscreteCQLLearner(obs_shape, int(action_space.n), DiscreteCQLConfig(
            n_critics=cfg.n_critics, n_quantiles=cfg.n_quantiles, lr=cfg.lr, gamma=cfg.gamma,
            alpha=cfg.alpha, target_update_interval=cfg.target_update_interval, hidden_sizes=tuple(cfg.hidden),
            seed=cfg.seed, device=cfg.device))
    from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner

    if len(obs_shape) != 1:
        raise UsageError(f"cql-sac trains on state vectors; these observations have shape {obs_shape}")
    return CQLSACLearner(obs_shape[0], action_space.low, action_space.high, CQLSACConfig(
        n_critics=cfg.n_critics, hidden_sizes=tuple(cfg.hidden), actor_lr=cfg.actor_lr, critic_lr=cfg.lr,
        alpha_lr=1e-4 if cfg.auto_alpha else 0.0, alpha_threshold=cfg.alpha_threshold,
        conservative_weight=cfg.alpha, n_action_samples=cfg.n_action_samples, gamma=cfg.gamma,
        actor_reduction=cfg.actor_reduction, precision=cfg.precision, seed=cfg.seed, device=cfg.device))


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
    cfg = cfg.resolved_for(reader.action_space)
    env_spec = reader.env_spec
    if env_spec is None:
        raise UgesError(f"{ds_path.name} records no env spec, so it cannot be evaluated online")
    check_dataset_fits_env(ds_path.name, data, env_spec.id, dict(env_spec.kwargs))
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
        first_eval = _first_eval_from_log(out / "metrics.jsonl")
    sps = _mean_steps_per_s(out / "metrics.jsonl")
    return TrainResult(out, cfg.steps, last_eval, first_eval, sps)


def dataset_reference_scores(metadata: dict[str, Any], env_id: str):
    """The env's reference scores where uges has them (Monolith), else the dataset's
    ``ref_min_score`` / ``ref_max_score`` (MuJoCo: the random policy and the expert
    the data was collected against), else None."""
    from uges_cli.envs.reference import ReferenceScores, reference_scores

    own = reference_scores(env_id)
    if own is not None:
        return own
    if metadata.get("ref_min_score") is None or metadata.get("ref_max_score") is None:
        return None
    return ReferenceScores(float(metadata["ref_min_score"]), float(metadata["ref_max_score"]),
                           "dataset ref_min_score", "dataset ref_max_score", 0)


def check_dataset_fits_env(name: str, data: ReplayData, env_id: str, env_options: dict[str, Any]) -> None:
    """Raise UsageError when the dataset's spaces or actions do not fit the env it records.

    Checked before anything is written: the same action space type and size,
    Box bounds equal to the env's, and every dataset action inside them.
    """
    env = make_env(env_id, **env_options)
    try:
        space = env.action_space
        obs_shape = tuple(env.observation_space.shape or ())
    finally:
        env.close()
    ds_space = data.reader.action_space
    if algo_for(space) != algo_for(ds_space):
        raise UsageError(f"{name} has {ds_space} actions but its env {env_id} has {space}")
    if tuple(data.observations.shape[1:]) != obs_shape:
        raise UsageError(f"{name} has observations of shape {tuple(data.observations.shape[1:])}, "
                         f"but {env_id} gives {obs_shape}")
    if hasattr(space, "n"):
        if int(ds_space.n) != int(space.n):
            raise UsageError(f"{name} has {ds_space.n} actions but {env_id} has {space.n}")
        bad = int(((data.actions < 0) | (data.actions >= int(space.n))).sum())
        if bad:
            raise UsageError(f"{name}: {bad} actions outside 0..{int(space.n) - 1}, the actions of {env_id}")
        return
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    if ds_space.shape != space.shape or not (np.allclose(ds_space.low, low) and np.allclose(ds_space.high, high)):
        raise UsageError(f"{name} records action bounds [{_fmt(ds_space.low)}, {_fmt(ds_space.high)}] but "
                         f"{env_id} has [{_fmt(low)}, {_fmt(high)}]")
    acts = data.actions.cpu().numpy()
    tol = 1e-6 * np.maximum(1.0, np.abs(high - low))
    outside = (acts < low - tol) | (acts > high + tol)
    if outside.any():
        i = int(np.flatnonzero(outside.any(axis=1))[0])
        raise UsageError(f"{name}: {int(outside.any(axis=1).sum())} actions outside {env_id}'s bounds "
                         f"[{_fmt(low)}, {_fmt(high)}] (first: transition {i}, {_fmt(acts[i])})")


def _fmt(x) -> str:
    """Bounds as text: one number when every dimension has the same, else all of them."""
    x = np.asarray(x, dtype=np.float64).ravel()
    vals = x[:1] if np.all(x == x[0]) else x
    return ", ".join(f"{v:g}" for v in vals)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """All records of a metrics.jsonl file."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def _first_eval_from_log(path: Path) -> dict[str, Any]:
    evals = [r for r in read_metrics(path) if r["kind"] == "eval"]
    return evals[0] if evals else {}


def _mean_steps_per_s(path: Path) -> float:
    rates = [r["steps_per_s"] for r in read_metrics(path) if r["kind"] == "train"]
    return float(np.median(rates)) if rates else float("nan")


__all__ = ["TrainConfig", "TrainResult", "train", "read_metrics", "to_json", "make_learner", "algo_for",
           "check_dataset_fits_env", "ALGOS", "ALGO_DEFAULTS"]
