"""SAC trained online on a MuJoCo task: one training run gives the expert and the sub-optimal agent.

D4RL's MuJoCo datasets come from SAC agents: ``expert`` is a fully trained
policy, ``medium`` an earlier policy of the same kind at about a third of the
expert's score, both rolled out with sampled (stochastic) actions. uges does the
same with one training run:

* **training**: standard SAC (:class:`uges_cli.algos.cql_sac.CQLSACLearner` with
  the conservative term off, SAC's soft backup, two critics, Adam 3e-4, batch
  256, gamma 0.99, tau 0.005, temperature tuned to entropy -A). The first
  ``start_steps`` env steps take uniformly random actions, then one gradient step
  follows every env step. The replay buffer keeps every transition of the budget
  (capacity ``min(buffer_size, agent_steps)``, 1M by default); ``terminated`` is
  stored for true terminations only, never for time-limit truncations, so the
  critic bootstraps through a cut episode.
* **snapshots**: every ``eval_every`` env steps (after learning has started) and
  at the end of the budget the deterministic policy ``tanh(mu)`` is evaluated on
  ``eval_episodes`` fixed-seed episodes, and its actor is saved with that mean
  return in ``snapshots/NNNNNNN.pt``.
* **the reference**: a normalised share, as D4RL normalises scores::

      share(R) = (R - R_random) / (R_ref - R_random)

  ``R_random`` is the measured mean return of uniformly random actions on
  ``random_episodes`` seeded episodes; ``R_ref`` is ``--optimal`` when given (a
  D4RL reference score, say), else the measured mean return of the trained
  expert (the final snapshot) on ``confirm_episodes`` fresh episodes. Both
  numbers and what they mean go into ``agent.json``, into every dataset
  collected with the agent and into the run manifest.
* **the expert** (``--policy expert``): the final snapshot.
* **the SOA** (``--policy soa --target T``): the accepted band is
  ``[T, T + 0.15]`` in share units (the QR-DQN SOA's rule); the SOA is the
  earliest snapshot whose evaluated share lies in the band and whose share on
  ``confirm_episodes`` fresh episodes (other seeds) lies in it too. Choosing is
  done after training, so one training run serves any target and reference, and
  every choice is recorded in ``agent.json`` (``selections``).

Files, in ``RUN/agents/<name>/`` (default name ``sac``), written into a temporary
folder that is renamed when training is complete (an interrupted training
leaves nothing behind; it is not resumable)::

    agent.json       env, env options, seed, budget, the SAC and training config,
                     the random policy's return, every snapshot (step, return,
                     file), the expert's confirmed return, the selections made
    snapshots/       NNNNNNN.pt: {"format", "step", "return_mean", "episodes",
                     "policy": CQLSACLearner.save_policy()} (torch.load with
                     weights_only=True reads them)
    metrics.jsonl    one JSON line per log interval and evaluation

Speed: training is dominated by the gradient steps (each one a critic, an actor
and a temperature step on two 256x256 critics, batch 256): 10-16 ms on one core
of this shared 2-core CPU. Measured on HalfCheetah-v5 with the defaults and one
thread: 12,000 env steps in 152 s (79 env steps/s, updates and 4 evaluations
included); the deterministic return went -0.5, 0.9, -38, 119 at 3k, 6k, 9k, 12k
steps (random actions: -266). The default budget of 1M env steps is therefore a
GPU or a long CPU run (about 3.5 hours here); recipes and tests pass small budgets. The loop itself adds
one actor forward pass per env step and one buffer row write; a batch is one
fancy index into one preallocated float32 array and one ``torch.as_tensor``.
Training uses one torch thread unless ``threads`` says otherwise (the updates
are small; a second intra-op thread on shared cores costs more than it gains).
Random draws: numpy's for random actions and replay indices, torch's global
generator (seeded from ``seed`` inside ``torch.random.fork_rng``, so the caller's
generator is left as it was) for SAC's samples: the same seed gives the same
snapshots on the same machine and thread count.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner, policy_from_state
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.evaluation import EVAL_SEED, evaluate
from uges_cli.fsutil import atomic_dir, atomic_save, atomic_write_json, to_json
from uges_cli.rollout import episode_seed

__all__ = [
    "AGENT_FORMAT",
    "AGENT_JSON",
    "DEFAULT_TOLERANCE",
    "SACAgentConfig",
    "ReplayBuffer",
    "Reference",
    "SACActor",
    "SACAgent",
    "train_sac",
    "load_sac_agent",
    "resolve_reference",
    "select_soa",
    "measure_random_return",
]

AGENT_FORMAT = "uges-sac-agent"
AGENT_VERSION = 1
SNAPSHOT_FORMAT = "uges-sac-snapshot"
AGENT_JSON = "agent.json"
SNAPSHOTS_DIR = "snapshots"
METRICS_FILE = "metrics.jsonl"
#: Base seed of training episodes (apart from collection seeds, which start at 0).
TRAIN_SEED = 3_000_017
#: Base seed of confirmation episodes (fresh: unrelated to EVAL_SEED's through SeedSequence).
CONFIRM_SEED = EVAL_SEED + 1
#: Base seed of the random policy's reference episodes.
RANDOM_SEED = 12_345
#: Width of the SOA's accepted band above the target, in share units (as the QR-DQN SOA's).
DEFAULT_TOLERANCE = 0.15
#: What ``agent.json`` must match for an agent to be reused (see ``SACAgent.mismatch``).
IDENTITY = ("env_id", "env_options", "seed", "agent_steps")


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
                    "random_episodes", "log_every"):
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
        return {"env_id": env_id, "env_options": _plain(dict(self.env_options)), "seed": int(self.seed),
                "agent_steps": int(self.agent_steps)}


def _plain(obj: Any) -> Any:
    """``obj`` as JSON stores it (tuples become lists, numpy scalars numbers)."""
    return json.loads(to_json(obj))


# --------------------------------------------------------------------------- replay


class ReplayBuffer:
    """Preallocated transitions, one float32 row each: ``obs [D] | action [A] | reward | next_obs [D] | terminated``.

    One array means a batch is one fancy index and one ``torch.as_tensor``; the
    batch's fields are column views of it. Memory: ``capacity x (2D + A + 2) x 4``
    bytes (HalfCheetah at 1M: 168 MB; Ant: 880 MB).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.obs_dim, self.act_dim = D, A = int(obs_dim), int(act_dim)
        self.data = np.zeros((self.capacity, 2 * D + A + 2), dtype=np.float32)
        self._act = slice(D, D + A)
        self._rew = D + A
        self._next = slice(D + A + 1, 2 * D + A + 1)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
            terminated: bool) -> None:
        """Store one transition (``terminated``: a true termination, not a time-limit cut)."""
        row = self.data[self.pos]
        row[: self.obs_dim] = obs
        row[self._act] = action
        row[self._rew] = reward
        row[self._next] = next_obs
        row[-1] = float(terminated)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A uniform batch (with replacement) for ``CQLSACLearner.update``: CPU float32 tensors."""
        rows = torch.as_tensor(self.data[rng.integers(0, self.size, size=batch_size)])
        D = self.obs_dim
        return {"obs": rows[:, :D], "actions": rows[:, self._act], "rewards": rows[:, self._rew],
                "next_obs": rows[:, self._next], "terminated": rows[:, -1]}


# --------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class Reference:
    """The two returns that normalise a return into a share, and what each one is.

    ``share(R) = (R - random_return) / (ref_return - random_return)``: 0 = the
    random policy, 1 = the reference (D4RL's normalised score / 100).
    """

    random_return: float
    random_means: str
    ref_return: float
    ref_means: str
    ref_given: bool

    def share(self, episode_return: float) -> float:
        return (float(episode_return) - self.random_return) / (self.ref_return - self.random_return)

    def describe(self) -> dict[str, Any]:
        return {
            "share": "(R - R_random) / (R_ref - R_random), as D4RL normalises scores (x 100)",
            "R_random": self.random_return,
            "R_random_means": self.random_means,
            "R_ref": self.ref_return,
            "R_ref_means": self.ref_means,
            "R_ref_given": self.ref_given,
        }

    def short(self) -> str:
        return f"R_random {self.random_return:.1f}, R_ref {self.ref_return:.1f} ({self.ref_means})"


def resolve_reference(random_rec: dict[str, Any], expert_rec: dict[str, Any] | None,
                      optimal: float | None) -> Reference:
    """The reference of a share: ``optimal`` when given, else the expert's confirmed return.

    Args:
        random_rec: ``agent.json``'s ``random`` record (``return_mean``, ``means``).
        expert_rec: its ``expert`` record (``confirm_return``, ``step``, ``confirm_episodes``); used
            when ``optimal`` is None.
        optimal: ``--optimal`` (a D4RL reference score, say), or None.

    Raises:
        UsageError: ``optimal`` is not above R_random.
        UgesError: the expert's return is not above R_random (it learned nothing).
    """
    r_random = float(random_rec["return_mean"])
    if optimal is not None:
        if not math.isfinite(optimal) or optimal <= r_random:
            raise UsageError(f"--optimal {optimal:g} must be above the random policy's mean return "
                             f"{r_random:.1f} (the share divides by R_ref - R_random)")
        return Reference(r_random, random_rec["means"], float(optimal), "given by the user (--optimal)", True)
    if expert_rec is None:
        raise UgesError("the agent records no expert return; give --optimal R_ref")
    r_ref = float(expert_rec["confirm_return"])
    if r_ref <= r_random:
        raise UgesError(f"the trained expert's mean return {r_ref:.1f} is not above the random policy's "
                        f"{r_random:.1f}: it learned nothing usable; train longer (a larger --agent-steps) or "
                        f"give --optimal R_ref")
    means = (f"mean return of the trained expert (the final SAC snapshot, step {int(expert_rec['step']):,}, "
             f"deterministic actions) over {int(expert_rec['confirm_episodes'])} fresh seeded episodes")
    return Reference(r_random, random_rec["means"], r_ref, means, False)


def select_soa(snapshots: Sequence[dict[str, Any]], reference: Reference, target: float, tolerance: float,
               confirm: Callable[[dict[str, Any]], float], where: str = "the agent") -> dict[str, Any]:
    """The SOA: the earliest snapshot whose share is in ``[target, target + tolerance]``, confirmed.

    Snapshots are tried in step order; one whose evaluated share (``return_mean``)
    is in the band is confirmed by ``confirm(snapshot)``, its mean return on fresh
    episodes, whose share must be in the band too; the first confirmed one is chosen.

    Returns:
        The selection record: ``role``, ``target``, ``tolerance``, ``band``,
        ``reference`` (described), ``chosen`` (step, file, eval and confirmed
        return and share) and ``tried`` (every confirmation made).

    Raises:
        UgesError: no snapshot is in the band, or none is confirmed; one line
            saying what was reached and what to change.
    """
    lo, hi = float(target), float(target) + float(tolerance)
    ordered = sorted(snapshots, key=lambda s: int(s["step"]))
    tried = []
    for snap in ordered:
        share = reference.share(snap["return_mean"])
        if not lo <= share <= hi:
            continue
        c = float(confirm(snap))
        cs = reference.share(c)
        rec = {"step": int(snap["step"]), "file": snap.get("file"), "eval_return": float(snap["return_mean"]),
               "eval_share": share, "confirm_return": c, "confirm_share": cs, "accepted": lo <= cs <= hi}
        tried.append(rec)
        if rec["accepted"]:
            return {"role": "soa", "target": float(target), "tolerance": float(tolerance), "band": [lo, hi],
                    "reference": reference.describe(), "chosen": rec, "tried": tried}
    raise UgesError(_no_soa_message(ordered, reference, lo, hi, tried, where))


def _no_soa_message(snapshots: Sequence[dict], reference: Reference, lo: float, hi: float, tried: list[dict],
                    where: str) -> str:
    head = f"no snapshot of {where} is in the band {lo:.2f}..{hi:.2f} of the reference ({reference.short()})"
    if not snapshots:
        return f"{head}: it has no snapshots"
    shares = [(int(s["step"]), reference.share(s["return_mean"])) for s in snapshots]
    best_step, best = max(shares, key=lambda x: x[1])
    if tried:
        got = ", ".join(f"step {t['step']:,}: {t['eval_share']:.2f} -> {t['confirm_share']:.2f}" for t in tried)
        return (f"{head}: the in-band snapshots were not confirmed on fresh episodes ({got}); change --target "
                f"(a band the agent passes more slowly) or --agent-steps")
    if best < lo:
        return (f"{head}: the best snapshot reached share {best:.2f} (step {best_step:,} of "
                f"{snapshots[-1]['step']:,}), below the band; train longer (a larger --agent-steps) or lower --target")
    first_step, first = shares[0]
    if first > hi:
        return (f"{head}: every snapshot is above the band (the first, step {first_step:,}, at {first:.2f}); "
                f"raise --target")
    below = [(s, v) for s, v in shares if v < lo]
    above = [(s, v) for s, v in shares if v > hi and s > below[-1][0]] if below else []
    jump = (f" from {below[-1][1]:.2f} (step {below[-1][0]:,}) to {above[0][1]:.2f} (step {above[0][0]:,})"
            if below and above else "")
    return (f"{head}: the shares jumped over the band{jump}; change --target, or --agent-steps (snapshots come every "
            f"agent_steps / 40 env steps)")


# --------------------------------------------------------------------------- acting


class SACActor:
    """A snapshot's policy, for evaluation and collection: state vectors in, env-unit actions out.

    Attributes:
        actor: the ``TanhGaussianActor``; scaler: its ``ActionScaler``.
        meta: facts about the snapshot (``step``, ``env_id``, ``obs_dim``, ``action_low``...).
    """

    def __init__(self, actor: torch.nn.Module, scaler: torch.nn.Module, meta: dict[str, Any]):
        self.actor = actor
        self.scaler = scaler
        self.meta = meta
        self.obs_dim = int(meta["obs_dim"])
        self.act_dim = int(meta["act_dim"])
        self.low = np.asarray(meta["action_low"], dtype=np.float32)
        self.high = np.asarray(meta["action_high"], dtype=np.float32)

    @torch.inference_mode()
    def deterministic(self, obs: np.ndarray) -> np.ndarray:
        """``tanh(mu)``: ``[k, D] -> [k, A]`` float32."""
        a = self.actor.deterministic(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        return np.clip(self.scaler.denormalize(a).numpy(), self.low, self.high)

    @torch.inference_mode()
    def stochastic(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Sampled actions ``tanh(mu + std * noise)`` with the caller's standard-normal ``noise [k, A]``.

        The noise comes from the caller so that each episode's draws depend only on
        its own seed (SAC's own ``sample`` draws from torch's global generator).
        """
        mu, log_std = self.actor.distribution(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        u = mu + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)
        return np.clip(self.scaler.denormalize(torch.tanh(u)).numpy(), self.low, self.high)


def _space_facts(env: gym.Env, what: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(obs dim, action low, action high) of an env SAC can train on; UsageError otherwise."""
    a, o = env.action_space, env.observation_space
    if not isinstance(a, gym.spaces.Box) or len(a.shape) != 1:
        raise UsageError(f"SAC needs a continuous (1-D Box) action space; {what} has {a}")
    if not (np.all(np.isfinite(a.low)) and np.all(np.isfinite(a.high))):
        raise UsageError(f"SAC needs finite action bounds; {what} has {a}")
    if not isinstance(o, gym.spaces.Box) or len(o.shape) != 1:
        raise UsageError(f"SAC here takes state vectors (a 1-D Box observation); {what} has {o}")
    return int(o.shape[0]), np.asarray(a.low, dtype=np.float32), np.asarray(a.high, dtype=np.float32)


def _env_id(env: gym.Env, fallback: str) -> str:
    return env.spec.id if env.spec is not None else fallback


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


# --------------------------------------------------------------------------- the trained agent


class SACAgent:
    """A finished training run: its ``agent.json`` and snapshot files.

    Attributes:
        meta: the parsed ``agent.json``.
        dir: the agent folder.
    """

    def __init__(self, meta: dict[str, Any], folder: Path):
        self.meta = meta
        self.dir = Path(folder)

    @property
    def json_path(self) -> Path:
        return self.dir / AGENT_JSON

    @property
    def snapshots(self) -> list[dict[str, Any]]:
        return list(self.meta["snapshots"])

    def snapshot(self, step: int) -> dict[str, Any]:
        for s in self.meta["snapshots"]:
            if int(s["step"]) == int(step):
                return s
        raise UgesError(f"{self.json_path} has no snapshot at step {step:,}")

    def actor(self, step: int) -> SACActor:
        """The policy of the snapshot at ``step`` (on the CPU)."""
        snap = self.snapshot(step)
        path = self.dir / snap["file"]
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            actor, scaler = policy_from_state(state["policy"])
        except Exception as exc:  # noqa: BLE001 - any unreadable file is one user-facing error
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UgesError(f"{path} is not a readable SAC snapshot ({first[:200]})") from None
        m = self.meta
        return SACActor(actor, scaler, {"step": int(step), "env_id": m["env_id"], "obs_dim": m["obs_dim"],
                                        "act_dim": m["act_dim"], "action_low": m["action_low"],
                                        "action_high": m["action_high"]})

    def evaluate(self, step: int, episodes: int, seed: int) -> float:
        """Mean return of snapshot ``step``'s deterministic policy over ``episodes`` seeded episodes."""
        actor = self.actor(step)
        m = self.meta
        return float(evaluate(actor.deterministic, m["env_id"], m.get("env_options", {}), episodes,
                              seed=seed).return_mean)

    def mismatch(self, identity: dict[str, Any]) -> list[str]:
        """How this agent's env, env options, seed and budget differ from ``identity`` (empty: it matches)."""
        out = []
        for key in IDENTITY:
            there, now = self.meta.get(key), _plain(identity.get(key))
            if there != now:
                flag = {"agent_steps": "--agent-steps", "seed": "--seed"}.get(key, key)
                out.append(f"{flag} {there} there, {now} now")
        return out

    def check_env(self, env: gym.Env, what: str = "this env") -> None:
        """Raise a one-line UgesError when ``env`` is not the env (spaces included) the agent was trained on."""
        m = self.meta
        env_id = _env_id(env, "?")
        if env_id != m["env_id"]:
            raise UgesError(f"the SAC agent in {self.dir} was trained on {m['env_id']}, not on {env_id}; train one "
                            f"for {env_id} (drop --agent) or collect in {m['env_id']}")
        obs_dim, low, high = _space_facts(env, what)
        same_bounds = np.allclose(low, m["action_low"]) and np.allclose(high, m["action_high"])
        if obs_dim != int(m["obs_dim"]) or not same_bounds:
            raise UgesError(f"the SAC agent in {self.dir} was trained with {m['obs_dim']}-D observations and "
                            f"actions in [{m['action_low']}, {m['action_high']}]; {what} differs")

    @property
    def expert_step(self) -> int:
        return int(self.meta["expert"]["step"])

    def reference(self, optimal: float | None = None) -> Reference:
        """The reference for shares: ``optimal`` when given, else the expert's confirmed return."""
        return resolve_reference(self.meta["random"], self.meta.get("expert"), optimal)

    def expert_selection(self, reference: Reference) -> dict[str, Any]:
        """The expert (the final snapshot) as a selection record, its share under ``reference``."""
        e = self.meta["expert"]
        rec = {"step": int(e["step"]), "file": e["file"], "eval_return": float(e["eval_return"]),
               "eval_share": reference.share(e["eval_return"]), "confirm_return": float(e["confirm_return"]),
               "confirm_share": reference.share(e["confirm_return"]), "accepted": True}
        return {"role": "expert", "reference": reference.describe(), "chosen": rec, "tried": []}

    def choose_soa(self, target: float, tolerance: float = DEFAULT_TOLERANCE,
                   reference: Reference | None = None) -> dict[str, Any]:
        """:func:`select_soa` over this agent's snapshots, confirming on ``confirm_episodes`` fresh episodes."""
        reference = reference or self.reference()
        n = int(self.meta["training_config"]["confirm_episodes"])
        expert = self.meta.get("expert", {})

        def confirm(snap: dict) -> float:
            if int(snap["step"]) == int(expert.get("step", -1)) and "confirm_return" in expert:
                return float(expert["confirm_return"])  # measured on the same fresh episodes already
            return self.evaluate(int(snap["step"]), n, CONFIRM_SEED)

        sel = select_soa(self.snapshots, reference, target, tolerance, confirm, where=f"the SAC agent in {self.dir}")
        sel["confirm_episodes"] = n
        return sel

    def record_selection(self, selection: dict[str, Any]) -> None:
        """Store ``selection`` in ``agent.json`` (replacing one for the same role, target and reference)."""
        def key(s: dict) -> tuple:
            ref = s.get("reference", {})
            return (s.get("role"), s.get("target"), s.get("tolerance"), ref.get("R_ref"), ref.get("R_ref_given"))

        sels = [s for s in self.meta.get("selections", []) if key(s) != key(selection)]
        sels.append(_plain(selection))
        self.meta["selections"] = sels
        atomic_write_json(self.json_path, self.meta)


def load_sac_agent(path: Path | str) -> SACAgent:
    """Load a SAC agent: its folder, or its ``agent.json``.

    Raises:
        UgesError: no such agent, not a uges SAC agent, or unreadable.
    """
    p = Path(path)
    folder = p.parent if p.name == AGENT_JSON else p
    file = folder / AGENT_JSON
    if not file.is_file():
        raise UgesError(f"no SAC agent at {path} (expected an agent folder holding {AGENT_JSON}, made by "
                        f"`uges collect --policy expert|soa` on a MuJoCo env)")
    try:
        meta = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise UgesError(f"{file} is not readable JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != AGENT_FORMAT:
        raise UgesError(f"{file} is not a uges SAC agent file")
    if int(meta.get("version", 0)) > AGENT_VERSION:
        raise UgesError(f"{file} is SAC agent format {meta.get('version')}; this uges reads up to {AGENT_VERSION}")
    return SACAgent(meta, folder)


# --------------------------------------------------------------------------- training


def train_sac(cfg: SACAgentConfig, agent_dir: Path | str, on_progress: Callable[[dict], None] | None = None,
              optimal: float | None = None) -> SACAgent:
    """Train SAC for ``cfg.agent_steps`` env steps into ``agent_dir`` (see the module docstring).

    Args:
        cfg: the options.
        agent_dir: ``RUN/agents/<name>/``; must not exist (it appears complete, or not at all).
        on_progress: called with each ``metrics.jsonl`` record: ``{"kind": "start",
            "step", "agent_steps", "resumed", "band": None, "optimal", "agent": "sac"}`` first,
            ``{"kind": "random", "return_mean"}``, ``{"kind": "train", "step", "episodes",
            "updates", "episode_return", "td_loss", "q_mean", "temperature", "env_steps_per_s"}``
            every ``log_every`` steps and ``{"kind": "eval", "step", "return_mean", "file", ...}``
            at each snapshot.
        optimal: a reference return the caller will normalise with: checked against
            R_random before training starts (a training of hours is not wasted on it).

    Returns:
        The trained agent.

    Raises:
        UsageError: bad options, an env SAC cannot act in, or ``optimal`` not above R_random.
        UgesError: ``agent_dir`` exists.
    """
    cfg.validate()
    agent_dir = Path(agent_dir)
    if (agent_dir / AGENT_JSON).exists():
        raise UgesError(f"{agent_dir / AGENT_JSON} exists already; load it instead of training")
    if agent_dir.exists():
        raise UgesError(f"{agent_dir} exists but holds no SAC agent ({AGENT_JSON}); remove it or use another "
                        f"--agent-name")
    threads = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    try:
        with atomic_dir(agent_dir, what="agent folder") as tmp:
            trainer = _Trainer(cfg, tmp, on_progress)
            try:
                trainer.run(optimal)
            finally:
                trainer.close()
    finally:
        torch.set_num_threads(threads)
    return load_sac_agent(agent_dir)


class _Trainer:
    """One training run's state (``train_sac``)."""

    def __init__(self, cfg: SACAgentConfig, folder: Path, on_progress: Callable[[dict], None] | None):
        self.cfg = cfg
        self.dir = folder
        self.on_progress = on_progress
        self.env = make_env(cfg.env, **cfg.env_options)
        self.eval_envs: list[gym.Env] = []
        try:
            self.obs_dim, self.low, self.high = _space_facts(self.env, cfg.env)
        except BaseException:
            self.env.close()
            raise
        self.env_id = _env_id(self.env, cfg.env)
        self.act_dim = len(self.low)
        n_eval = max(cfg.eval_episodes, cfg.confirm_episodes, cfg.random_episodes)
        self.eval_envs = [make_env(cfg.env, **cfg.env_options) for _ in range(n_eval)]
        self.history: list[dict[str, Any]] = []

    def close(self) -> None:
        for e in [self.env, *self.eval_envs]:
            e.close()

    def log(self, rec: dict) -> None:
        with open(self.dir / METRICS_FILE, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
        if self.on_progress is not None:
            self.on_progress(rec)

    def evaluate(self, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> float:
        cfg = self.cfg
        return float(evaluate(act, cfg.env, cfg.env_options, episodes, seed=seed,
                              envs=self.eval_envs[:episodes]).return_mean)

    def run(self, optimal: float | None) -> None:
        cfg = self.cfg
        start_steps, eval_every = cfg.resolved_start_steps(), cfg.resolved_eval_every()
        self.log({"kind": "start", "step": 0, "agent_steps": cfg.agent_steps, "resumed": False, "band": None,
                  "optimal": optimal, "agent": "sac"})
        t0 = time.perf_counter()
        r_random = measure_random_return(cfg.env, cfg.env_options, cfg.random_episodes, RANDOM_SEED, self.eval_envs)
        random_rec = {"return_mean": r_random, "episodes": cfg.random_episodes, "seed": RANDOM_SEED,
                      "means": (f"mean return of uniformly random actions over {cfg.random_episodes} seeded "
                                f"episodes (reset seeds from {RANDOM_SEED})")}
        self.log({"kind": "random", "return_mean": r_random})
        if optimal is not None:
            resolve_reference(random_rec, None, optimal)  # fail now rather than after the training

        dev = torch.device(cfg.device)
        with torch.random.fork_rng(devices=[dev.index or 0] if dev.type == "cuda" else []):
            torch.manual_seed(int(np.random.SeedSequence([cfg.seed, 37]).generate_state(1)[0]))
            learner = CQLSACLearner(self.obs_dim, self.low, self.high, cfg.learner_config())
            train_seconds = self._loop(learner, start_steps, eval_every)

        expert_snap = self.history[-1]
        actor = self._actor(learner)
        confirm = self.evaluate(actor, cfg.confirm_episodes, CONFIRM_SEED)
        expert = {"step": expert_snap["step"], "file": expert_snap["file"], "eval_return": expert_snap["return_mean"],
                  "confirm_return": confirm, "confirm_episodes": cfg.confirm_episodes, "confirm_seed": CONFIRM_SEED,
                  "means": "the final snapshot's deterministic policy on fresh seeded episodes"}
        self.log({"kind": "expert", "step": expert["step"], "return_mean": confirm})
        lcfg = asdict(cfg.learner_config())
        lcfg["hidden_sizes"] = list(lcfg["hidden_sizes"])
        train_cfg = asdict(cfg)
        train_cfg.update(start_steps=start_steps, eval_every=eval_every, hidden_sizes=list(cfg.hidden_sizes))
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
            "train_seconds": train_seconds,
            "env_steps_per_s": cfg.agent_steps / train_seconds if train_seconds > 0 else None,
            "total_seconds": time.perf_counter() - t0,
            "random": random_rec,
            "snapshots": self.history,
            "snapshot_rule": ("the deterministic policy tanh(mu) evaluated every eval_every env steps once learning "
                              "has started, and at the end of the budget, on eval_episodes episodes with reset "
                              f"seeds from {EVAL_SEED}"),
            "expert": expert,
            "soa_rule": ("the earliest snapshot whose share (R - R_random) / (R_ref - R_random) lies in "
                         "[target, target + tolerance] and whose share on confirm_episodes fresh episodes "
                         f"(reset seeds from {CONFIRM_SEED}) does too"),
            "selections": [],
        }
        atomic_write_json(self.dir / AGENT_JSON, _plain(meta))

    @staticmethod
    def _actor(learner: CQLSACLearner) -> Callable[[np.ndarray], np.ndarray]:
        def act(obs: np.ndarray) -> np.ndarray:
            return learner.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).cpu().numpy()
        return act

    def _snapshot(self, learner: CQLSACLearner, step: int, seconds: float) -> None:
        cfg = self.cfg
        mean = self.evaluate(self._actor(learner), cfg.eval_episodes, EVAL_SEED)
        file = f"{SNAPSHOTS_DIR}/{step:07d}.pt"
        state = {"format": SNAPSHOT_FORMAT, "step": step, "return_mean": mean, "episodes": cfg.eval_episodes,
                 "policy": _to_cpu(learner.save_policy())}
        atomic_save(self.dir / file, lambda tmp: torch.save(state, tmp))
        rec = {"step": step, "file": file, "return_mean": mean, "episodes": cfg.eval_episodes,
               "updates": learner.num_updates, "seconds": seconds}
        self.history.append(rec)
        self.log({"kind": "eval", **rec})

    def _loop(self, learner: CQLSACLearner, start_steps: int, eval_every: int) -> float:
        """The env-step loop; returns its seconds (evaluations included)."""
        cfg = self.cfg
        env, low, high = self.env, self.low, self.high
        buf = ReplayBuffer(min(cfg.buffer_size, cfg.agent_steps), self.obs_dim, self.act_dim)
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 23]))
        base = int(np.random.SeedSequence([TRAIN_SEED, cfg.seed]).generate_state(1)[0])  # episode seeds
        episode, ep_return, last_return = 0, 0.0, None
        obs, _ = env.reset(seed=episode_seed(base, episode))
        metrics: dict[str, float] = {}
        t_start = time.perf_counter()
        t_log, step_log = t_start, 0
        for step in range(1, cfg.agent_steps + 1):
            if step <= start_steps:
                action = rng.uniform(low, high).astype(np.float32)
            else:
                action = learner.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=False)[0]
                action = action.cpu().numpy()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buf.add(obs, action, reward, next_obs, terminated)  # truncation is not termination: bootstrap
            ep_return += reward
            if terminated or truncated:
                episode += 1
                last_return, ep_return = ep_return, 0.0
                obs, _ = env.reset(seed=episode_seed(base, episode))
            else:
                obs = next_obs
            if step >= start_steps:
                metrics = learner.update(buf.sample(cfg.batch_size, rng))
            if step % cfg.log_every == 0:
                now = time.perf_counter()
                self.log({"kind": "train", "step": step, "episodes": episode, "updates": learner.num_updates,
                          "episode_return": None if last_return is None else float(last_return),
                          "td_loss": metrics.get("td_loss"), "q_mean": metrics.get("q_mean"),
                          "temperature": metrics.get("temperature"),
                          "env_steps_per_s": (step - step_log) / max(now - t_log, 1e-9)})
                t_log, step_log = now, step
            if step == cfg.agent_steps or (step % eval_every == 0 and step > start_steps):
                self._snapshot(learner, step, time.perf_counter() - t_start)
        return time.perf_counter() - t_start


def _to_cpu(obj: Any) -> Any:
    """Tensors of a (nested) state dict moved to the CPU, so snapshots load anywhere."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    return obj
