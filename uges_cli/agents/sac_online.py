"""SAC trained online on a MuJoCo task: one training run gives the expert and the sub-optimal agent.

D4RL's MuJoCo datasets come from SAC agents: ``expert`` is a fully trained
policy, ``medium`` an earlier policy of the same kind at about a third of the
expert's score, both rolled out with sampled (stochastic) actions. uges does the
same with one training run:

* **training**: standard SAC (:class:`uges_cli.algos.cql_sac.CQLSACLearner` with
  the conservative term off, SAC's soft backup, two critics, Adam 3e-4, batch
  256, gamma 0.99, tau 0.005, temperature tuned to entropy -A) in the shared
  online trainer (:mod:`uges_cli.agents.online`). The first ``start_steps`` env
  steps take uniformly random actions, then one gradient step follows every env
  step. The replay buffer keeps every transition of the budget (capacity
  ``min(buffer_size, agent_steps)``, 1M by default); ``terminated`` is stored for
  true terminations only, never for time-limit truncations, so the critic
  bootstraps through a cut episode.
* **snapshots**: every ``eval_every`` env steps (after learning has started) and
  at the end of the budget the deterministic policy ``tanh(mu)`` is evaluated on
  ``eval_episodes`` fixed-seed episodes, and its actor is saved with that mean
  return in ``snapshots/NNNNNNN.pt``.
* **the reference, the expert and the SOA** are chosen from the snapshots after
  training: see :mod:`uges_cli.agents.sac_agent`. ``R_random`` is measured here,
  on ``random_episodes`` seeded episodes, before training starts.

Files, in ``RUN/agents/<name>/`` (default name ``sac``)::

    agent.json       env, env options, seed, budget, the SAC and training config,
                     the random policy's return, every snapshot (step, return,
                     file), the expert's confirmed return, the return of zero
                     actions on the same episodes (``still``: on Ant the
                     healthy reward of a body that only stands), the selections made;
                     written last: its presence marks a finished agent
    snapshots/       NNNNNNN.pt: {"format", "step", "return_mean", "episodes",
                     "policy": CQLSACLearner.save_policy()} (torch.load with
                     weights_only=True reads them)
    training.pt      the training state while training: learner (networks,
                     targets, optimizers, temperature), the whole replay buffer,
                     numpy's and torch's generator states, counters, snapshot
                     history, R_random; saved at the first episode end after
                     every ``checkpoint_every`` env steps, removed once
                     agent.json is written
    metrics.jsonl    one JSON line per log interval and evaluation

**Resuming.** A training stopped for any reason (Ctrl-C, a killed worker, a
machine that went away) continues from its last ``training.pt`` when it is
started again with the same options (only ``threads``, ``log_every`` and
``checkpoint_every`` may change): the metrics past the saved step are dropped,
and the run goes on from the next seeded episode, so that on the same machine and
thread count it ends with the same snapshots, the same agent and the same
metrics (timings aside) as a run that was never stopped. A save holds the whole
replay buffer (for Ant-v5 at 300k steps about 250 MB), which is why saves are
thousands of env steps apart; what was trained since the last one is done again.

Cost: training is dominated by the gradient steps (a critic, an actor and a
temperature step per env step), so the default budget of 1M env steps is a GPU
or a long CPU run; recipes and tests pass small budgets (see the README for
measured speeds). Training uses one torch thread unless ``threads`` says
otherwise. Random draws: numpy's for random actions and replay indices, torch's
global generator (seeded from ``seed`` inside ``torch.random.fork_rng``, so the
caller's generator is left as it was) for SAC's samples: the same seed gives the
same snapshots on the same machine and thread count.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch

from uges_cli.agents.online import METRICS_FILE, OnlineTrainer, config_diff, torch_threads, trim_metrics
from uges_cli.agents.replay import ReplayBuffer
from uges_cli.agents.sac_agent import (
    AGENT_FORMAT,
    AGENT_JSON,
    AGENT_VERSION,
    CONFIRM_SEED,
    SNAPSHOT_FORMAT,
    SACAgent,
    env_id_of,
    load_sac_agent,
    plain,
    resolve_reference,
    space_facts,
)
from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.evaluation import EVAL_SEED, evaluate
from uges_cli.storage.atomic import atomic_write_json, to_json
from uges_cli.storage.checkpoints import atomic_torch_save, torch_load
from uges_cli.storage.textfiles import check_fields

SNAPSHOTS_DIR = "snapshots"
TRAINING_FILE = "training.pt"
TRAINING_FORMAT = "uges-sac-training"
#: Options that may change between a training and its resume (they change no number of the agent).
RESUMABLE_CHANGES = ("threads", "log_every", "checkpoint_every")
#: What an unfinished training leaves in its folder (a resume, or a fresh start, takes them over).
OWN_FILES = (METRICS_FILE, SNAPSHOTS_DIR, TRAINING_FILE)
#: Base seed of training episodes (apart from collection seeds, which start at 0).
TRAIN_SEED = 3_000_017
#: Base seed of the random policy's reference episodes.
RANDOM_SEED = 12_345


# --------------------------------------------------------------------------- config


@dataclass
class SACAgentConfig:
    """Options of online SAC training (defaults: see the module docstring)."""

    env: str = "HalfCheetah-v5"
    """Gymnasium env id (a Box action space and a state-vector observation are required)."""
    env_options: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the env (``max_episode_steps`` shortens episodes)."""
    seed: int = 0
    """Seeds the network init, random actions, replay sampling, SAC's samples and training episodes."""
    agent_steps: int = 1_000_000
    """Budget of env steps; the final snapshot is the expert."""
    start_steps: int | None = None
    """Env steps of uniformly random actions before learning; None = ``min(5000, agent_steps // 10)``."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (the buffer holds ``min(buffer_size, agent_steps)``)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP widths of the actor and of both critics."""
    lr: float = 3e-4
    """Adam learning rate of the actor, the critics and the temperature."""
    gamma: float = 0.99
    tau: float = 0.005
    """Polyak rate of the target critics."""
    eval_every: int | None = None
    """Env steps between snapshots; None = ``max(1000, agent_steps // 40)``."""
    eval_episodes: int = 5
    """Fixed-seed episodes per snapshot evaluation."""
    confirm_episodes: int = 10
    """Fresh episodes that confirm a chosen snapshot (and measure the expert's return)."""
    random_episodes: int = 10
    """Seeded episodes of the random policy that measure R_random."""
    log_every: int = 1_000
    """Env steps per progress report and metrics line."""
    checkpoint_every: int = 10_000
    """Env steps between saves of the training state (each at the next episode end)."""
    device: str = "cpu"
    """Torch device of the learner (snapshots are evaluated there during training, on the CPU after)."""
    threads: int | None = 1
    """Torch CPU threads while training (restored after); None = leave the caller's setting."""

    def resolved_start_steps(self) -> int:
        if self.start_steps is not None:
            return int(self.start_steps)
        return max(1, min(5_000, self.agent_steps // 10))

    def resolved_eval_every(self) -> int:
        if self.eval_every is not None:
            return int(self.eval_every)
        return max(1_000, self.agent_steps // 40)

    def validate(self) -> None:
        """Raise UsageError on out-of-range options."""
        for key in ("agent_steps", "buffer_size", "batch_size", "eval_episodes", "confirm_episodes",
                    "random_episodes", "log_every", "checkpoint_every"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                flag = "--agent-steps" if key == "agent_steps" else key
                raise UsageError(f"{flag} must be a positive whole number, got {v}")
        for key in ("start_steps", "eval_every"):
            v = getattr(self, key)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise UsageError(f"{key} must be a positive whole number, got {v}")
        if self.resolved_start_steps() >= self.agent_steps:
            raise UsageError(f"--agent-steps ({self.agent_steps:,}) must exceed the {self.resolved_start_steps():,} "
                             f"random start steps")
        if not 0 < self.gamma <= 1 or not 0 < self.tau <= 1 or not self.lr > 0:
            raise UsageError(f"gamma and tau must be in (0, 1] and lr > 0 (got {self.gamma}, {self.tau}, {self.lr})")
        try:
            dev = torch.device(self.device)
        except RuntimeError:
            raise UsageError(f"--device must be a torch device such as cpu or cuda, got {self.device!r}") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise UsageError(f"--device {self.device}: this torch has no CUDA device here; use --device cpu")
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"threads must be >= 1 or None, got {self.threads}")

    def learner_config(self) -> CQLSACConfig:
        """Plain SAC: the CQL-SAC learner with the conservative term off and SAC's soft backup."""
        return CQLSACConfig(conservative_weight=0.0, soft_q_backup=True, n_critics=2, actor_lr=self.lr,
                            critic_lr=self.lr, temp_lr=self.lr, precision="fp32",
                            hidden_sizes=tuple(self.hidden_sizes), gamma=self.gamma, tau=self.tau,
                            seed=self.seed, device=self.device)

    def identity(self, env_id: str) -> dict[str, Any]:
        """What an agent must match to be reused: env id, env options, seed, budget."""
        return {"env_id": env_id, "env_options": plain(dict(self.env_options)), "seed": int(self.seed),
                "agent_steps": int(self.agent_steps)}


def measure_random_return(env_id: str, env_options: dict[str, Any], episodes: int, seed: int = RANDOM_SEED,
                          envs: list | None = None) -> float:
    """Mean return of uniformly random actions over ``episodes`` seeded episodes (R_random)."""
    env = envs[0] if envs else make_env(env_id, **env_options)
    try:
        space = env.action_space
        low, high = np.asarray(space.low), np.asarray(space.high)
    finally:
        if not envs:
            env.close()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 31]))

    def act(obs: np.ndarray) -> np.ndarray:
        return rng.uniform(low, high, size=(len(obs), len(low))).astype(space.dtype)

    return float(evaluate(act, env_id, env_options, episodes, seed=seed,
                          envs=envs[:episodes] if envs else None).return_mean)


def train_sac(cfg: SACAgentConfig, agent_dir: Path | str, on_progress: Callable[[dict], None] | None = None,
              optimal: float | None = None) -> SACAgent:
    """Train SAC for ``cfg.agent_steps`` env steps into ``agent_dir``, resuming its training state if it has one.

    Args:
        cfg: the options.
        agent_dir: ``RUN/agents/<name>/``: absent, or holding an unfinished training of these options.
        on_progress: called with each ``metrics.jsonl`` record: ``{"kind": "start",
            "step", "agent_steps", "resumed", "band": None, "optimal", "agent": "sac"}`` first
            (not logged again on a resume), ``{"kind": "random", "return_mean"}``,
            ``{"kind": "train", "step", "episodes", "updates", "episode_return", "td_loss",
            "q_mean", "temperature", "env_steps_per_s"}`` every ``log_every`` steps and
            ``{"kind": "eval", "step", "return_mean", "file", ...}`` at each snapshot.
        optimal: a reference return the caller will normalise with: checked against
            R_random before training starts (a training of hours is not wasted on it).

    Returns:
        The trained agent.

    Raises:
        UsageError: bad options, an env SAC cannot act in, or ``optimal`` not above R_random.
        UgesError: ``agent_dir`` holds a finished agent, other files, or an unfinished
            training of other options.
    """
    cfg.validate()
    agent_dir = Path(agent_dir)
    if (agent_dir / AGENT_JSON).exists():
        raise UgesError(f"{agent_dir / AGENT_JSON} exists already; load it instead of training")
    saved = _saved_training(cfg, agent_dir)
    with torch_threads(cfg.threads):
        trainer = _SACTrainer(cfg, agent_dir, on_progress)
        try:
            trainer.train(optimal, saved)
        finally:
            trainer.close()
    return load_sac_agent(agent_dir)


def _config_dict(cfg: SACAgentConfig) -> dict[str, Any]:
    """The options as plain JSON data, as a training state stores them."""
    return json.loads(to_json(plain(asdict(cfg))))


def _saved_training(cfg: SACAgentConfig, agent_dir: Path) -> dict | None:
    """The training state to resume in ``agent_dir`` (None: train from the start).

    Raises:
        UgesError: the folder holds files an unfinished training does not leave, or a
            state that is not one, or one of other options.
    """
    if not agent_dir.exists():
        return None
    foreign = sorted(p.name for p in agent_dir.iterdir() if p.name not in OWN_FILES and not p.name.startswith("."))
    if foreign:
        raise UgesError(f"{agent_dir} exists but holds no SAC agent ({AGENT_JSON}) and other files "
                        f"({', '.join(foreign[:3])}); remove it or use another --agent-name")
    path = agent_dir / TRAINING_FILE
    if not path.exists():
        return None  # stopped before its first save: start again
    saved = torch_load(path, "SAC training state", "cpu", hint="; remove it to train from scratch")
    if not isinstance(saved, dict) or saved.get("format") != TRAINING_FORMAT:
        raise UgesError(f"{path} is not a uges SAC training state; remove it to train from scratch")
    check_fields(saved, path, "SAC training state", config=dict, step=int, episode=int, history=str, rng=str,
                 random=str, learner=dict, buffer=dict, torch_rng=torch.Tensor)
    diff = config_diff(saved["config"], _config_dict(cfg), ignore=RESUMABLE_CHANGES)
    if diff:
        raise UgesError(f"{agent_dir} holds an unfinished SAC training of other options ({'; '.join(diff[:3])}); "
                        f"use another --agent-name, or remove {path} to start over")
    return saved


class _SACTrainer(OnlineTrainer):
    """SAC in the online trainer: random start steps, sampled actions, a snapshot file per evaluation."""

    def __init__(self, cfg: SACAgentConfig, folder: Path, on_progress: Callable[[dict], None] | None):
        self.cfg = cfg
        super().__init__(make_env(cfg.env, **cfg.env_options), folder, on_progress)
        self.eval_envs: list[gym.Env] = []
        try:
            self.obs_dim, self.low, self.high = space_facts(self.env, cfg.env)
        except BaseException:
            self.env.close()
            raise
        self.env_id = env_id_of(self.env, cfg.env)
        self.act_dim = len(self.low)
        n_eval = max(cfg.eval_episodes, cfg.confirm_episodes, cfg.random_episodes)
        self.eval_envs = [make_env(cfg.env, **cfg.env_options) for _ in range(n_eval)]
        self.start_steps, self.eval_every = cfg.resolved_start_steps(), cfg.resolved_eval_every()
        self.batch_size, self.learning_starts, self.update_every = cfg.batch_size, self.start_steps, 1
        self.log_every, self.budget = cfg.log_every, cfg.agent_steps
        self.checkpoint_every, self.checkpoint_at_episode_end = cfg.checkpoint_every, True
        self.random_rec: dict[str, Any] = {}
        self.episode_base = int(np.random.SeedSequence([TRAIN_SEED, cfg.seed]).generate_state(1)[0])

    def close(self) -> None:
        for e in [self.env, *self.eval_envs]:
            e.close()

    def evaluate(self, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> float:
        cfg = self.cfg
        return float(evaluate(act, cfg.env, cfg.env_options, episodes, seed=seed,
                              envs=self.eval_envs[:episodes]).return_mean)

    # ---- the online trainer's hooks
    def explore(self, obs: Any) -> np.ndarray:
        if self.step < self.start_steps:
            return self.rng.uniform(self.low, self.high).astype(np.float32)
        action = self.learner.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=False)[0]
        return action.cpu().numpy()

    def train_record(self, metrics: dict[str, float]) -> dict[str, Any]:
        return {"updates": self.learner.num_updates,
                "episode_return": None if self.last_return is None else float(self.last_return),
                "td_loss": metrics.get("td_loss"), "q_mean": metrics.get("q_mean"),
                "temperature": metrics.get("temperature")}

    def after_step(self) -> None:
        if self.step == self.budget or (self.step % self.eval_every == 0 and self.step > self.start_steps):
            self._snapshot()

    def save(self) -> None:
        dev = torch.device(self.cfg.device)
        state = {
            "format": TRAINING_FORMAT,
            "config": _config_dict(self.cfg),
            "learner": self.learner.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
            "step": self.step,
            "episode": self.episode,
            "last_return": None if self.last_return is None else float(self.last_return),
            "seconds": self.seconds,
            "history": json.dumps(self.history),
            "random": json.dumps(self.random_rec),
        }
        if dev.type == "cuda":
            state["cuda_rng"] = torch.cuda.get_rng_state(dev)
        atomic_torch_save(state, self.dir / TRAINING_FILE)

    def restore(self, state: dict) -> None:
        """Continue from a saved state (the learner and buffer exist; the generators are the ones in use)."""
        self.learner.load_state_dict(state["learner"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state:
            torch.cuda.set_rng_state(state["cuda_rng"], torch.device(self.cfg.device))
        self.step, self.episode = int(state["step"]), int(state["episode"])
        self.last_return = None if state["last_return"] is None else float(state["last_return"])
        self.seconds = float(state["seconds"])
        self.history = json.loads(state["history"])

    def _snapshot(self) -> None:
        cfg, learner = self.cfg, self.learner
        mean = self.evaluate(self._actor(learner), cfg.eval_episodes, EVAL_SEED)
        file = f"{SNAPSHOTS_DIR}/{self.step:07d}.pt"
        state = {"format": SNAPSHOT_FORMAT, "step": self.step, "return_mean": mean, "episodes": cfg.eval_episodes,
                 "policy": _to_cpu(learner.save_policy())}
        atomic_torch_save(state, self.dir / file)
        rec = {"step": self.step, "file": file, "return_mean": mean, "episodes": cfg.eval_episodes,
               "updates": learner.num_updates, "seconds": self.elapsed()}
        self.history.append(rec)
        self.log({"kind": "eval", **rec})

    @staticmethod
    def _actor(learner: CQLSACLearner) -> Callable[[np.ndarray], np.ndarray]:
        def act(obs: np.ndarray) -> np.ndarray:
            return learner.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).cpu().numpy()
        return act

    # ---- the whole run
    def train(self, optimal: float | None, saved: dict | None) -> None:
        """R_random, the training loop and its snapshots (from ``saved`` on, if given), the expert, ``agent.json``."""
        cfg = self.cfg
        t0 = time.perf_counter()
        start = {"kind": "start", "step": 0 if saved is None else int(saved["step"]), "agent_steps": cfg.agent_steps,
                 "resumed": saved is not None, "band": None, "optimal": optimal, "agent": "sac"}
        if saved is None:
            r_random = measure_random_return(cfg.env, cfg.env_options, cfg.random_episodes, RANDOM_SEED,
                                             self.eval_envs)
            self.random_rec = {"return_mean": r_random, "episodes": cfg.random_episodes, "seed": RANDOM_SEED,
                               "means": (f"mean return of uniformly random actions over {cfg.random_episodes} "
                                         f"seeded episodes (reset seeds from {RANDOM_SEED})")}
        else:
            self.random_rec = json.loads(saved["random"])
        if optimal is not None:
            resolve_reference(self.random_rec, None, optimal)  # fail now rather than after the training
        if saved is None:
            _start_afresh(self.dir)
            self.log(start)
            self.log({"kind": "random", "return_mean": self.random_rec["return_mean"]})
        else:
            trim_metrics(self.dir / METRICS_FILE, int(saved["step"]), "SAC metrics log")
            if self.on_progress is not None:
                self.on_progress(start)

        dev = torch.device(cfg.device)
        with torch.random.fork_rng(devices=[dev.index or 0] if dev.type == "cuda" else []):
            torch.manual_seed(int(np.random.SeedSequence([cfg.seed, 37]).generate_state(1)[0]))
            self.learner = CQLSACLearner(self.obs_dim, self.low, self.high, cfg.learner_config())
            self.buffer = ReplayBuffer(min(cfg.buffer_size, cfg.agent_steps), (self.obs_dim,), np.float32,
                                       action_shape=(self.act_dim,), action_dtype=np.float32)
            self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 23]))
            if saved is not None:
                self.resume_from(saved, self.dir / TRAINING_FILE, "SAC training state")
            self.run()

        expert_snap = self.history[-1]
        confirm = self.evaluate(self._actor(self.learner), cfg.confirm_episodes, CONFIRM_SEED)
        expert = {"step": expert_snap["step"], "file": expert_snap["file"], "eval_return": expert_snap["return_mean"],
                  "confirm_return": confirm, "confirm_episodes": cfg.confirm_episodes, "confirm_seed": CONFIRM_SEED,
                  "means": "the final snapshot's deterministic policy on fresh seeded episodes"}
        self.log({"kind": "expert", "step": expert["step"], "return_mean": confirm})
        centre = (self.low + self.high) / 2

        def keep_still(obs: np.ndarray) -> np.ndarray:
            return np.broadcast_to(centre, (len(obs), len(centre))).astype(np.float32)

        still = {"return_mean": self.evaluate(keep_still, cfg.confirm_episodes, CONFIRM_SEED),
                 "episodes": cfg.confirm_episodes, "seed": CONFIRM_SEED,
                 "means": ("the mean return of the middle of the action box at every step (zero torques: a body "
                           "that stands or lies still) on the expert's confirmation episodes")}
        lcfg = asdict(cfg.learner_config())
        lcfg["hidden_sizes"] = list(lcfg["hidden_sizes"])
        train_cfg = asdict(cfg)
        train_cfg.update(start_steps=self.start_steps, eval_every=self.eval_every, hidden_sizes=list(cfg.hidden_sizes))
        meta = {
            "format": AGENT_FORMAT,
            "version": AGENT_VERSION,
            **cfg.identity(self.env_id),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": self.low.tolist(),
            "action_high": self.high.tolist(),
            "algorithm": "SAC (uges_cli.algos.cql_sac.CQLSACLearner, conservative_weight 0, soft Q backup, 2 critics)",
            "sac_config": lcfg,
            "training_config": train_cfg,
            "train_seconds": self.seconds,
            "env_steps_per_s": cfg.agent_steps / self.seconds if self.seconds > 0 else None,
            "total_seconds": time.perf_counter() - t0,
            "random": self.random_rec,
            "snapshots": self.history,
            "snapshot_rule": ("the deterministic policy tanh(mu) evaluated every eval_every env steps once learning "
                              "has started, and at the end of the budget, on eval_episodes episodes with reset "
                              f"seeds from {EVAL_SEED}"),
            "expert": expert,
            "still": still,
            "soa_rule": ("the earliest snapshot whose share (R - R_random) / (R_ref - R_random) lies in "
                         "[target, target + tolerance] and whose share on confirm_episodes fresh episodes "
                         f"(reset seeds from {CONFIRM_SEED}) does too"),
            "selections": [],
        }
        atomic_write_json(self.dir / AGENT_JSON, plain(meta))
        (self.dir / TRAINING_FILE).unlink(missing_ok=True)


def _start_afresh(folder: Path) -> None:
    """An empty ``folder`` for a training from the start: what a run stopped before its first save left goes."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / METRICS_FILE).unlink(missing_ok=True)
    shutil.rmtree(folder / SNAPSHOTS_DIR, ignore_errors=True)


def _to_cpu(obj: Any) -> Any:
    """Tensors of a (nested) state dict moved to the CPU, so snapshots load anywhere."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    return obj
