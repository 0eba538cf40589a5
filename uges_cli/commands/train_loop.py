"""The training loop of ``uges train``, for one training run or a group trained as one ensemble.

:class:`TrainingRun` is one prepared run (its data, sampler, learner, logs and
checkpoint writer, made by :func:`uges_cli.commands.train.prepare_run`);
:func:`train_runs` steps a list of them. Discrete CQL on state vectors
(:class:`~uges_cli.algos.cql_group.DiscreteCQLGroup`), CQL-SAC at the shapes
where its passes are batched (:class:`~uges_cli.algos.cql_sac_group.CQLSACGroup`)
and behaviour cloning (:class:`~uges_cli.algos.bc_group.BCGroup`) always train
as a group, a single run as a group of one, so that a run's files are the same
whether it was trained alone (``uges train``) or fused with others (``uges run``).
Runs in one group may start (resume) and end at different steps: a run joins at
its first step and drops out after its last. Every other learner (images, CQL-SAC
at full scale) trains one run at a time with its own update.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from uges_cli.algos import bc_group, cql_group, cql_sac_group
from uges_cli.algos.bc_group import BCGroup
from uges_cli.algos.cql_group import DiscreteCQLGroup
from uges_cli.algos.cql_sac_group import CQLSACGroup
from uges_cli.rollout.evaluation import evaluate
from uges_cli.storage.atomic import atomic_save

CHECKPOINT_FORMAT = 1


@dataclass
class TrainingRun:
    """One training run, prepared to train from ``start`` to ``cfg.steps``.

    ``torch_rng`` is the run's own torch generator where it trains in a group (its
    state goes into the checkpoints, as a run alone saves torch's global state);
    None where the run trains by itself on torch's global generator.
    """

    cfg: Any
    name: str
    out: Path
    resolved: dict[str, Any]
    data: Any
    sampler: Any
    learner: Any
    probe: Any
    decisions: Any
    log: Any
    live: Any
    eval_envs: list
    env_id: str
    env_options: dict[str, Any]
    refs: Any
    start: int
    on_progress: Callable[[dict[str, Any]], None] | None
    pending: dict[str, Any] = field(default_factory=dict)
    final_eval_kept: dict[str, Any] | None = None
    torch_rng: torch.Generator | None = None
    first_eval: dict[str, Any] | None = None
    last_eval: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.last_eval = self.final_eval_kept
        self.acc: dict[str, float] = dict(self.pending.get("acc", {}))
        self.acc_n = int(self.pending.get("n", 0))
        self.share_sum = float(self.pending.get("share_sum", 0.0))
        self.steps_since = 0
        self.t_last = time.perf_counter()

    # ------------------------------------------------------------------ pieces
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.learner.act(torch.as_tensor(obs, device=self.cfg.device)).cpu().numpy()

    def emit(self, rec: dict[str, Any]) -> None:
        self.log.write(rec)
        self.live.log(rec)
        if self.on_progress:
            self.on_progress(rec)

    def run_eval(self, step: int) -> dict[str, Any]:
        res = evaluate(self.act, self.env_id, self.env_options, self.cfg.eval_episodes, envs=self.eval_envs,
                       refs=self.refs).to_dict()
        rec = {"kind": "eval", "step": step, **res}
        self.emit(rec)
        return rec

    def save(self, step: int) -> None:
        rng = self.torch_rng.get_state() if self.torch_rng is not None else torch.get_rng_state()
        state = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "config": json.dumps(self.resolved),
            "learner": self.learner.state_dict(),
            "sampler": json.dumps(self.sampler.state_dict()),
            "torch_rng": rng,
            # The running sums of the metrics line in progress: a resume between two
            # log steps writes the same averages as an uninterrupted run.
            "metrics_pending": json.dumps({"acc": self.acc, "n": self.acc_n, "share_sum": self.share_sum}),
        }
        self.decisions.save()  # before last.pt, so that a resumable checkpoint always has its decisions
        # The periodic checkpoint first, then last.pt: both complete or absent.
        atomic_save(self.out / "checkpoints" / f"{step:07d}.pt", lambda tmp: torch.save(state, tmp))
        atomic_save(self.out / "last.pt", lambda tmp: torch.save(state, tmp))

    def decided(self, step: int) -> None:
        """Record the sampler's decision for ``step`` (after its ``next_batch``)."""
        s = self.sampler
        self.share_sum += s.last_expert_share
        self.decisions.append(step, s.last_expert_share, s.last_signal, s.last_eps)

    def trained(self, step: int, metrics: dict[str, float]) -> None:
        """After the update of ``step``: the sampler's feedback, the metrics line, evaluation, checkpoint."""
        cfg = self.cfg
        self.sampler.observe(metrics["sigma"])
        for k, v in metrics.items():
            self.acc[k] = self.acc.get(k, 0.0) + float(v)
        self.acc_n += 1
        self.steps_since += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            dt = time.perf_counter() - self.t_last
            rec = {"kind": "train", "step": step, **{k: v / self.acc_n for k, v in self.acc.items()},
                   "expert_share": self.share_sum / self.acc_n,
                   **{k: v for k, v in self.sampler.metrics().items() if k != "expert_share"},
                   "steps_per_s": self.steps_since / dt if dt > 0 else float("nan")}
            self.emit(rec)
            self.acc, self.acc_n, self.share_sum, self.steps_since = {}, 0, 0.0, 0
            self.t_last = time.perf_counter()
        if cfg.eval_every and step % cfg.eval_every == 0 and step != cfg.steps:
            self.last_eval = self.run_eval(step)
            self.t_last = time.perf_counter()
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            self.save(step)
            self.t_last = time.perf_counter()

    def finish(self) -> None:
        """The final evaluation (unless a stopped run already wrote it)."""
        if self.start < self.cfg.steps or self.last_eval is None:
            self.last_eval = self.run_eval(self.cfg.steps)


#: The learners that train in groups, each with the module that groups it (``fusable``, ``fuse_key``).
GROUPED = (cql_group, cql_sac_group, bc_group)


def _grouping(learner: Any, batch_size: int) -> Any:
    return next((g for g in GROUPED if g.fusable(learner, batch_size)), None)


def trains_in_group(learner: Any, cfg: Any) -> bool:
    """Whether a run with this learner trains through a group (:class:`DiscreteCQLGroup`,
    :class:`CQLSACGroup`, :class:`BCGroup`), alone or fused."""
    return _grouping(learner, cfg.batch_size) is not None


def partition(runs: list[TrainingRun]) -> list[list[TrainingRun]]:
    """The runs that train together: per fuse key (in first-seen order), in groups of at most the
    learner's ``MAX_GROUP``; every other run by itself."""
    groups: dict[object, list[TrainingRun]] = {}
    for i, r in enumerate(runs):
        how = _grouping(r.learner, r.cfg.batch_size)
        key = how.fuse_key(r.learner, r.cfg.batch_size) if how is not None else ("alone", i)
        groups.setdefault(key, []).append(r)
    out = []
    for together in groups.values():
        how = _grouping(together[0].learner, together[0].cfg.batch_size)
        most = (how.MAX_GROUP if how is not None else None) or len(together)
        out += [together[j:j + most] for j in range(0, len(together), most)]
    return out


def _make_group(runs: list[TrainingRun]) -> Any:
    """The group that trains ``runs`` (all of one fuse key); each draws from its own generator."""
    learners, batch = [r.learner for r in runs], runs[0].cfg.batch_size
    how = _grouping(learners[0], batch)
    if how is cql_sac_group:
        return CQLSACGroup(learners, batch, [r.torch_rng for r in runs])
    return BCGroup(learners, batch) if how is bc_group else DiscreteCQLGroup(learners, batch)


def train_runs(runs: list[TrainingRun]) -> None:
    """Train ``runs`` to their last step: as one group where they are fusable, else (a single run) alone."""
    grouped = all(trains_in_group(r.learner, r.cfg) for r in runs)
    if len(runs) > 1 and not grouped:
        raise ValueError("only runs that train in a group can be trained together")
    for r in runs:
        if r.start == 0:
            r.first_eval = r.run_eval(0)
        r.t_last = time.perf_counter()
    group = _make_group(runs) if grouped else None
    for step in range(min(r.start for r in runs) + 1, max(r.cfg.steps for r in runs) + 1):
        active = [i for i, r in enumerate(runs) if r.start < step <= r.cfg.steps]
        if group is None:
            metrics = [_alone_step(runs[active[0]], step)]
        else:
            metrics = _group_step(group, runs, active, step)
        for i, m in zip(active, metrics):
            runs[i].trained(step, m)
    for r in runs:
        r.finish()


def _alone_step(r: TrainingRun, step: int) -> dict[str, float]:
    idx = r.sampler.next_batch(probe=r.probe)
    r.decided(step)
    return r.learner.update(r.data.batch(idx))


def _group_step(group: Any, runs: list[TrainingRun], active: list[int], step: int) -> list[dict[str, float]]:
    """One step of the active runs: one forward pass on their first batches (a probing sampler's
    candidate, any other sampler's batch), the probing samplers' decisions, one update."""
    cells = [runs[i] for i in active]
    candidates = [r.sampler.propose() for r in cells]
    first_idx = [c if c is not None else r.sampler.next_batch(probe=r.probe) for r, c in zip(cells, candidates)]
    first = [r.data.batch(idx) for r, idx in zip(cells, first_idx)]
    z = group.first_pass(active, first)  # [C, M, B, ...], with autograd
    probing = [j for j, c in enumerate(candidates) if c is not None]
    idx = list(first_idx)
    if probing:
        measured = group.uncertainty(z[probing], [first[j] for j in probing])
        for j, u in zip(probing, measured):
            idx[j] = cells[j].sampler.next_batch(probe=lambda _candidate, u=u: u)
    for r in cells:
        r.decided(step)
    kept = [a is b or np.array_equal(a, b) for a, b in zip(idx, first_idx)]
    batches = [b if k else r.data.batch(i) for r, b, k, i in zip(cells, first, kept, idx)]
    return group.update(active, batches, z, kept)
