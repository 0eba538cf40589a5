"""The sub-optimal agent (SOA): QR-DQN trained online until it reaches a band below optimal.

The paper's SOA is "a QR-DQN agent trained to about 60% of optimal performance".
Here that is made precise:

* **optimal** is a number with a stated meaning: for Monolith, the scripted
  expert's measured mean return (= its success rate, the reward being sparse)
  from :func:`uges_cli.envs.reference.reference_scores`, or a value the user gives
  (``--optimal``). Both the number and what it means go into the agent file and
  every dataset collected with it.
* **the band**: 60% of optimal is a band, not "at least": an agent that overshoots
  to 95% is not sub-optimal. Every ``eval_every`` env steps the agent's policy
  (epsilon-greedy with ``rollout_epsilon``, exactly as it will collect) is
  evaluated on ``eval_episodes`` fixed-seed episodes (batched
  :func:`uges_cli.rollout.evaluation.evaluate`). A checkpoint is a *candidate* when that
  mean return lies in ``[target, target + tolerance] x optimal`` (default
  0.60..0.75 x optimal), and is *accepted* when its mean on ``confirm_episodes``
  fresh episodes (other seeds) lies in the band too
  (:func:`uges_cli.agents.online.first_confirmed`); training stops at the first
  accepted checkpoint. The confirmation mean is the agent's recorded
  ``measured_success``.
* **snapshots**: on Monolith ``state`` the policy can jump across the band within
  a few hundred updates and back down, so a plain evaluation schedule steps over
  it. Between evaluations the learner is snapshotted ``snapshots_per_eval``
  times; once an evaluation (this one or the previous one) reaches
  ``(target - approach_margin) x optimal``, the snapshots are evaluated too and
  their candidates confirmed, the one closest to the target from above first.
  No evaluation or snapshot counts before ``min_updates`` updates (a barely
  trained network can land in the band by chance).
* **overshoot**: after ``overshoot_patience`` evaluations in a row above the band
  the agent has become too good (it rarely gets worse again), and training
  starts over (a new network init, an empty buffer, full exploration) within the
  same budget.
* **the budget**: if ``agent_steps`` env steps (all attempts together) pass
  without an accepted checkpoint, training stops with a one-line error giving
  the best evaluation reached and whether it was below or above the band; the
  training state is kept, and a larger ``--agent-steps`` continues from it.

Learning: :class:`uges_cli.algos.cql.DiscreteCQLLearner` with ``alpha = 0`` is
plain QR-DQN (the quantile network and quantile Huber loss are shared with the
offline learner, not written twice), ``n_critics = 1`` by default; n-step returns
go in through its per-sample ``discount`` (= gamma^k, k <= n the steps actually
summed). Exploration is epsilon-greedy with a linear decay. The env-step loop,
the replay buffer and the metrics log are the shared online trainer's
(:mod:`uges_cli.agents.online`).

Defaults follow the OffWorld authors' Monolith QR-DQN (Tianshou 0.4.3 example):
200 quantiles, lr 3e-4, gamma 0.95, n_step 3, target update every 200 updates,
buffer 25,000, batch 256 with one update every 10 env steps (Tianshou's
step_per_collect 10, update_per_step 0.1), eps 1.0 -> 0.1, the four-conv CNN for
images (``uges_cli.nets``) with an FC-64 head. Where uges differs, and why:

* epsilon decays over ``exploration_fraction`` (0.2) of the step budget, not a
  fixed 40k steps: the budget scales the schedule;
* the state-vector MLP is (256, 256), the learner's default;
* the agent collects with ``rollout_epsilon`` 0.1, not greedily (see that field).

Files, in ``RUN/agents/<name>/`` (all written atomically)::

    config.json    the resolved training config, what optimal means, the band,
                   the selection rule, the evaluation history, the outcome and
                   the wall time of training (``train_seconds``)
    agent.pt       the accepted agent (see :func:`uges_cli.agents.qrdqn_agent.load_agent`);
                   its presence marks a finished agent; no timings, so the same
                   seed gives the same bytes
    training.pt    the training state while training (learner, replay buffer,
                   RNG, counters, history), every ``checkpoint_every`` env steps,
                   on Ctrl-C and when the budget runs out; removed once agent.pt
                   is written
    metrics.jsonl  one JSON line per log interval, evaluation and restart

Resume continues from training.pt: networks, optimizer, target network, replay
buffer, RNG, epsilon schedule, counters and evaluation history are restored.
The running episode, the snapshots since the last evaluation and the count of
evaluations above the band are not kept, so a resumed run can differ from an
uninterrupted one from there on (the next episode starts from the next seeded
start pose). The replay buffer is small enough to be saved whole.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch

from uges_cli.agents.online import OnlineTrainer, config_diff, first_confirmed, torch_threads, trim_metrics
from uges_cli.agents.qrdqn_agent import AGENT_FILE, AGENT_FORMAT, AGENT_VERSION, CONFIG_FILE, SOAAgent, env_facts
from uges_cli.agents.qrdqn_config import LinearEpsilon, SOAConfig, SOAResult, resolve_optimal
from uges_cli.agents.replay import ReplayBuffer
from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.nets.kernels.allocator import keep_freed_memory
from uges_cli.rollout.core import episode_seed
from uges_cli.rollout.evaluation import EVAL_SEED, evaluate
from uges_cli.storage.atomic import atomic_write_json, to_json
from uges_cli.storage.checkpoints import atomic_torch_save, torch_load
from uges_cli.storage.textfiles import check_fields

TRAINING_FORMAT = "uges-soa-training"
TRAINING_FILE = "training.pt"
METRICS_FILE = "metrics.jsonl"
#: Base seed of training episodes (kept apart from collection seeds, which start at 0).
TRAIN_SEED = 2_000_003
#: Base seed of the confirmation episodes (unrelated to EVAL_SEED's through SeedSequence).
CONFIRM_SEED = EVAL_SEED + 1
#: Config fields that may change between a training run and its resume.
RESUMABLE_CHANGES = ("agent_steps",)

# --------------------------------------------------------------------------- training


def _config_dict(cfg: SOAConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["hidden_sizes"] = list(cfg.hidden_sizes) if cfg.hidden_sizes is not None else None
    return json.loads(to_json(d))  # plain JSON types, as config.json stores them


class _SOATrainer(OnlineTrainer):
    """QR-DQN in the online trainer: epsilon-greedy exploration, band checks as it trains, fresh starts."""

    def __init__(self, cfg: SOAConfig, agent_dir: Path, on_progress: Callable[[dict], None] | None):
        self.cfg = cfg
        self.optimal, self.optimal_means = resolve_optimal(cfg.env, cfg.optimal)
        self.band = (cfg.target * self.optimal, (cfg.target + cfg.tolerance) * self.optimal)
        super().__init__(make_env(cfg.env, **cfg.env_options), agent_dir, on_progress)
        env_id, self.obs_mode, self.obs_shape, self.obs_dtype = env_facts(self.env)
        if not isinstance(self.env.action_space, gym.spaces.Discrete):
            self.env.close()
            raise UsageError(f"the SOA (QR-DQN) needs a discrete action space; {cfg.env} has {self.env.action_space}")
        self.env_id = env_id or cfg.env
        self.n_actions = int(self.env.action_space.n)
        self.image = len(self.obs_shape) == 3
        if not self.image:  # vector observations: freed step memory is kept (see uges_cli.nets.kernels.allocator)
            keep_freed_memory()
        self.attempt = 0  # fresh starts after an overshoot (see after_step)
        self.lcfg = self.attempt_config(0)
        self.learner = DiscreteCQLLearner(self.obs_shape, self.n_actions, self.lcfg)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.obs_shape, np.dtype(self.obs_dtype), cfg.n_step, cfg.gamma)
        self.eps = LinearEpsilon(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps())
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 11]))
        self.batch_size, self.learning_starts, self.update_every = cfg.batch_size, cfg.learning_starts, cfg.update_every
        self.log_every, self.checkpoint_every, self.budget = cfg.log_every, cfg.checkpoint_every, cfg.agent_steps
        self.episode_base = TRAIN_SEED + cfg.seed
        self.epsilon = cfg.eps_start
        self.next_eval = cfg.eval_every
        self.eval_envs: list[gym.Env] | None = None
        self.probe: DiscreteCQLLearner | None = None
        self.resumed = False
        self.snapshots: list[tuple[int, float, dict]] = []  # (step, epsilon, learner state) since the last eval
        self.above = 0  # evaluations above the band in a row
        self.last_mean = -math.inf

    def attempt_config(self, attempt: int) -> DiscreteCQLConfig:
        """The learner config of attempt ``attempt``: attempt 0 is seeded with ``seed``, later ones apart."""
        lcfg = self.cfg.learner_config(self.image)
        if attempt > 0:
            lcfg.seed = int(np.random.SeedSequence([self.cfg.seed, attempt]).generate_state(1)[0] >> 1)
        return lcfg

    def start_attempt(self, attempt: int) -> None:
        """Start over (new network init, empty replay, full exploration) from the current env step."""
        self.attempt, self.attempt_start = attempt, self.step
        self.lcfg = self.attempt_config(attempt)
        self.learner = DiscreteCQLLearner(self.obs_shape, self.n_actions, self.lcfg)
        self.buffer.clear()
        self.next_eval = self.step + self.cfg.eval_every

    # ---- the online trainer's hooks
    def explore(self, obs: Any) -> int:
        eps = self.epsilon = self.eps(self.step - self.attempt_start)
        if self.rng.random() < eps:
            return int(self.rng.integers(self.n_actions))
        return int(self.learner.act(torch.as_tensor(obs)[None])[0])

    def train_record(self, metrics: dict[str, float]) -> dict[str, Any]:
        return {"epsilon": self.epsilon, "updates": self.learner.num_updates, "td_loss": metrics.get("td_loss"),
                "q_mean": metrics.get("q_mean")}

    def after_step(self) -> tuple[dict, dict | None] | None:
        """Evaluate every ``eval_every`` steps, screen the snapshots near the band, start over after overshoots."""
        cfg, learner = self.cfg, self.learner
        trained = learner.num_updates >= cfg.min_updates
        if self.step >= self.next_eval and not trained:
            self.next_eval = self.step + cfg.eval_every
        elif self.step >= self.next_eval:
            elapsed = self.elapsed()
            rec = self.check(learner, elapsed)
            accepted = (rec, None) if rec.get("accepted") else None
            near = self.band[0] - cfg.approach_margin * self.optimal  # screen snapshots once evaluations get here
            if accepted is None and self.snapshots and max(self.last_mean, rec["return_mean"]) >= near:
                accepted = self.screen(elapsed)
            if accepted is not None:
                return accepted
            self.last_mean = rec["return_mean"]
            self.above = self.above + 1 if self.last_mean > self.band[1] else 0
            if self.above >= cfg.overshoot_patience:
                # Too good, and it rarely gets worse again: start over with another
                # init while the budget lasts (the budget counts every attempt).
                self.log({"kind": "restart", "step": self.step, "attempt": self.attempt + 1,
                          "reason": f"{self.above} evaluations in a row above the band"})
                self.start_attempt(self.attempt + 1)
                self.above, self.last_mean = 0, -math.inf
            self.snapshots.clear()
            self.next_eval = self.step + cfg.eval_every
        elif self.step % max(1, cfg.eval_every // cfg.snapshots_per_eval) == 0 and trained:
            # Weights between evaluations, for screen (a deep copy: about 4x the critic's size).
            self.snapshots.append((self.step, self.epsilon, copy.deepcopy(learner.state_dict())))
        return None

    def save(self) -> None:
        atomic_torch_save(self.training_state(), self.dir / TRAINING_FILE)

    # ---- resumable state
    def training_state(self) -> dict:
        return {
            "format": TRAINING_FORMAT,
            "config": _config_dict(self.cfg),
            "eps_decay_steps": self.eps.steps,
            "learner": self.learner.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": json.dumps(self.rng.bit_generator.state),
            "step": self.step,
            "episode": self.episode,
            "seconds": self.seconds,
            "next_eval": self.next_eval,
            "attempt": self.attempt,
            "attempt_start": self.attempt_start,
            "history": json.dumps(self.history),
        }

    def restore(self, state: dict) -> None:
        self.attempt, self.attempt_start = int(state["attempt"]), int(state["attempt_start"])
        if self.attempt > 0:
            self.lcfg = self.attempt_config(self.attempt)
            self.learner = DiscreteCQLLearner(self.obs_shape, self.n_actions, self.lcfg)
        self.learner.load_state_dict(state["learner"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.eps = LinearEpsilon(self.cfg.eps_start, self.cfg.eps_end, int(state["eps_decay_steps"]))
        self.step, self.episode = int(state["step"]), int(state["episode"])
        self.seconds = float(state["seconds"])
        self.next_eval = int(state["next_eval"])
        self.history = json.loads(state["history"])
        self.last_mean = self.history[-1]["return_mean"] if self.history else -math.inf
        self.resumed = True

    # ---- evaluation
    def evaluate(self, learner: DiscreteCQLLearner, episodes: int, seed: int) -> float:
        """Mean return of ``learner``'s policy (``rollout_epsilon``) on ``episodes`` seeded episodes.

        Runs batched :func:`uges_cli.rollout.evaluation.evaluate` in chunks of ``eval_envs``
        env copies (making 200 camera envs at once would take long and much memory);
        chunk c has base seed ``episode_seed(seed, c)``, so the episode set is fixed.
        """
        cfg = self.cfg
        if self.eval_envs is None:
            self.eval_envs = [make_env(cfg.env, **cfg.env_options) for _ in range(cfg.eval_envs)]
        agent = SOAAgent(learner, {"n_actions": self.n_actions})
        total = 0.0
        for c, start in enumerate(range(0, episodes, cfg.eval_envs)):
            n = min(cfg.eval_envs, episodes - start)
            base = episode_seed(seed, c)
            rng = np.random.default_rng(np.random.SeedSequence([base, 17]))  # the epsilon draws
            res = evaluate(lambda o: agent.act_batch(o, cfg.rollout_epsilon, rng), cfg.env, cfg.env_options,
                           n, seed=base, envs=self.eval_envs[:n])
            total += float(res.return_mean) * n
        return total / episodes

    def close_eval_envs(self) -> None:
        for e in self.eval_envs or []:
            e.close()
        self.eval_envs = None

    def best(self) -> dict | None:
        return max(self.history, key=lambda h: h["return_mean"], default=None)

    def _probe(self, state: dict) -> DiscreteCQLLearner:
        """A second learner holding a snapshot, to evaluate it without touching the live one."""
        if self.probe is None:
            self.probe = DiscreteCQLLearner(self.obs_shape, self.n_actions, self.lcfg)
        self.probe.load_state_dict(state)
        return self.probe

    def _confirm(self, recs: list[dict], learner_of: Callable[[dict], DiscreteCQLLearner]) -> None:
        """The band rule over ``recs`` in their order; marks the confirmed ones in place."""
        lo, hi = self.band
        _, tried = first_confirmed(recs, lambda r: r["return_mean"],
                                   lambda r: self.evaluate(learner_of(r), self.cfg.confirm_episodes, CONFIRM_SEED),
                                   lo, hi)
        for rec, value, accepted in tried:
            rec["confirm_return_mean"] = value
            rec["accepted"] = accepted

    def check(self, learner: DiscreteCQLLearner, elapsed: float) -> dict:
        """Evaluate ``learner`` (the weights of this env step); confirm it when it is in the band."""
        cfg = self.cfg
        mean = self.evaluate(learner, cfg.eval_episodes, EVAL_SEED)
        rec = {"kind": "eval", "step": self.step, "return_mean": mean, "epsilon": self.epsilon,
               "band": list(self.band), "episodes": cfg.eval_episodes, "seconds": elapsed, "attempt": self.attempt}
        self._confirm([rec], lambda r: learner)
        self.history.append(rec)
        self.log(rec)
        return rec

    def screen(self, elapsed: float) -> tuple[dict, dict] | None:
        """Evaluate the snapshots since the last evaluation; confirm the in-band ones, closest to the target first.

        Between two evaluations the greedy policy can jump across the band and go
        back down, so every snapshot is screened, not bisected.
        """
        states = {}
        screened = []
        for step, eps, state in self.snapshots:
            mean = self.evaluate(self._probe(state), self.cfg.eval_episodes, EVAL_SEED)
            rec = {"kind": "eval", "step": step, "return_mean": mean, "epsilon": eps, "band": list(self.band),
                   "episodes": self.cfg.eval_episodes, "seconds": elapsed, "snapshot": True, "at_step": self.step,
                   "attempt": self.attempt}
            states[id(rec)] = state
            screened.append(rec)
        self._confirm(sorted(screened, key=lambda r: r["return_mean"]), lambda r: self._probe(states[id(r)]))
        for rec in screened:  # in step order
            self.history.append(rec)
            self.log(rec)
        return next(((rec, states[id(rec)]) for rec in screened if rec.get("accepted")), None)

    # ---- the accepted agent
    def finish(self, rec: dict, snapshot: dict | None) -> SOAResult:
        cfg = self.cfg
        measured = float(rec["confirm_return_mean"])
        learner_state = snapshot if snapshot is not None else self.learner.state_dict()
        facts = {
            "env_id": self.env_id,
            "env_options": dict(cfg.env_options),
            "obs_mode": self.obs_mode,
            "obs_shape": list(self.obs_shape),
            "obs_dtype": self.obs_dtype,
            "n_actions": self.n_actions,
            "measured_success": measured,
            "measured_success_means": (f"mean return of the agent (epsilon {cfg.rollout_epsilon:g}) over "
                                       f"{cfg.confirm_episodes} episodes not used to choose it "
                                       f"(seeds from {CONFIRM_SEED})"),
            "selection_success": float(rec["return_mean"]),
            "target": float(cfg.target),
            "tolerance": float(cfg.tolerance),
            "band": [float(b) for b in self.band],
            "optimal": self.optimal,
            "optimal_means": self.optimal_means,
            "optimal_given": cfg.optimal is not None,
            "rollout_epsilon": float(cfg.rollout_epsilon),
            "checkpoint_step": int(rec["step"]),
            "attempt": self.attempt,
            "attempt_start_step": self.attempt_start,
            "train_env_steps": self.step,
            "train_episodes": self.episode,
            "train_updates": int(learner_state["num_updates"]),
            "seed": cfg.seed,
        }
        config = {"soa_config": _config_dict(cfg), "eps_decay_steps": self.eps.steps,
                  "learner_config": {**asdict(self.lcfg), "hidden_sizes": list(self.lcfg.hidden_sizes)},
                  **facts, "train_seconds": self.seconds,  # the clock's facts: here, never in agent.pt
                  "selection_rule": selection_rule(), "history": self.history}
        atomic_write_json(self.dir / CONFIG_FILE, config)
        state = {"format": AGENT_FORMAT, "version": AGENT_VERSION, **facts,
                 "learner_config": config["learner_config"], "learner": learner_state}
        path = self.dir / AGENT_FILE
        atomic_torch_save(state, path)  # written last: its presence marks a finished agent
        with contextlib.suppress(FileNotFoundError):
            (self.dir / TRAINING_FILE).unlink()
        return SOAResult(path, measured, float(rec["return_mean"]), self.optimal, self.optimal_means,
                         float(cfg.target), self.band, self.step, self.seconds, checkpoint_step=int(rec["step"]),
                         resumed=self.resumed)

    def close(self) -> None:
        self.close_eval_envs()
        self.env.close()


def selection_rule() -> str:
    """The stopping / checkpoint rule in one sentence (stored with every agent)."""
    return ("evaluate the agent every eval_every env steps on eval_episodes fixed-seed episodes; the first "
            "checkpoint whose mean return lies in [target, target + tolerance] x optimal and whose mean on "
            "confirm_episodes fresh episodes does too is kept, and training stops; when an evaluation "
            "overshoots the band right after one below it, the snapshots taken in between are bisected for "
            "such a checkpoint; the confirmation mean is the measured success")


def train_soa(cfg: SOAConfig, agent_dir: Path | str,
              on_progress: Callable[[dict], None] | None = None) -> SOAResult:
    """Train the SOA in ``agent_dir`` (resuming its training state if there is one).

    Args:
        cfg: the options.
        agent_dir: ``RUN/agents/<name>/``.
        on_progress: called with each ``metrics.jsonl`` record: ``{"kind": "train",
            "step", "episodes", "epsilon", "updates", "td_loss", "q_mean",
            "env_steps_per_s"}`` every ``log_every`` steps and ``{"kind": "eval",
            "step", "return_mean", "epsilon", "band", ...}`` at each evaluation;
            ``{"kind": "start", "step", "agent_steps", "resumed", "band", "optimal"}`` first.

    Returns:
        The accepted agent.

    Raises:
        UsageError: bad options, or an env without discrete actions.
        UgesError: the budget ran out before an accepted checkpoint (the message
            gives the best evaluation; the training state is kept for a larger
            budget), or a training state there is for a different setup.
    """
    cfg.validate()
    agent_dir = Path(agent_dir)
    if (agent_dir / AGENT_FILE).exists():
        raise UgesError(f"{agent_dir / AGENT_FILE} exists already; load it instead of training")
    agent_dir.mkdir(parents=True, exist_ok=True)
    saved = None
    if (agent_dir / TRAINING_FILE).exists():
        saved = torch_load(agent_dir / TRAINING_FILE, "SOA training state", cfg.device,
                           hint="; remove it to train from scratch")
        if not isinstance(saved, dict) or saved.get("format") != TRAINING_FORMAT:
            raise UgesError(f"{agent_dir / TRAINING_FILE} is not a uges SOA training state; remove it")
        check_fields(saved, agent_dir / TRAINING_FILE, "SOA training state", config=dict, step=int, history=str,
                     rng=str, learner=dict, buffer=dict)
        diff = config_diff(saved["config"], _config_dict(cfg), ignore=RESUMABLE_CHANGES)
        if diff:
            raise UgesError(f"{agent_dir} holds an unfinished training for another setup ({'; '.join(diff)}); "
                            f"use another agent name, or remove {agent_dir / TRAINING_FILE} to start over")
    with torch_threads(cfg.threads):
        trainer = _SOATrainer(cfg, agent_dir, on_progress)
        try:
            trim_metrics(agent_dir / METRICS_FILE, int(saved["step"]) if saved is not None else 0, "SOA metrics log")
            if saved is not None:
                trainer.resume_from(saved, agent_dir / TRAINING_FILE, "SOA training state")
                if trainer.step >= cfg.agent_steps:
                    raise UgesError(_budget_message(trainer, cfg, resumed_over=True))
            if on_progress is not None:
                on_progress({"kind": "start", "step": trainer.step, "agent_steps": cfg.agent_steps,
                             "resumed": trainer.resumed, "band": list(trainer.band), "optimal": trainer.optimal})
            try:
                accepted = trainer.run()
            finally:
                trainer.close_eval_envs()
            if accepted is None:
                raise UgesError(_budget_message(trainer, cfg))
            return trainer.finish(*accepted)
        finally:
            trainer.close()


def _budget_message(trainer: _SOATrainer, cfg: SOAConfig, resumed_over: bool = False) -> str:
    lo, hi = trainer.band
    band = f"{lo:.3f}..{hi:.3f} (target {cfg.target:g} x optimal {trainer.optimal:g})"
    best = trainer.best()
    if best is None:
        reached = "no evaluation ran"
    else:
        m = best["return_mean"]
        where = "below" if m < lo else ("above" if m > hi else "in (not confirmed by fresh episodes)")
        reached = f"best evaluation {m:.3f} at step {best['step']:,}, {where} the band"
        if trainer.attempt:
            reached += (f"; {trainer.attempt} attempt(s) overshot it and started over (the last one "
                        f"from step {trainer.attempt_start:,})")
    head = (f"the SOA has used its budget of {cfg.agent_steps:,} env steps" if not resumed_over else
            f"the saved training already used {trainer.step:,} env steps, the budget is {cfg.agent_steps:,}")
    return (f"{head} without reaching {band}; {reached}; the training state is kept in "
            f"{trainer.dir / TRAINING_FILE}: rerun with a larger --agent-steps to continue")
