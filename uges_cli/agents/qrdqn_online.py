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
  :func:`uges_cli.evaluation.evaluate`). A checkpoint is a *candidate* when that
  mean return lies in ``[target, target + tolerance] x optimal`` (default
  0.60..0.75 x optimal), and is *accepted* when its mean on ``confirm_episodes``
  fresh episodes (other seeds) lies in the band too; training stops at the first
  accepted checkpoint. The confirmation mean is the agent's recorded
  ``measured_success``: it comes from episodes that played no part in choosing
  the checkpoint, so it is not inflated by picking the luckiest evaluation.
* **snapshots**: on Monolith ``state`` the policy can jump from 30% to 90% within
  ~100 updates and back down, so a plain evaluation schedule steps over the band.
  Between evaluations the learner is snapshotted ``snapshots_per_eval`` times;
  once an evaluation (this one or the previous one) reaches
  ``(target - approach_margin) x optimal``, the snapshots are evaluated too and
  their candidates confirmed, the one closest to the target from above first.
  No evaluation or snapshot counts before ``min_updates`` updates (a barely
  trained network can land in the band by chance).
* **overshoot**: after ``overshoot_patience`` evaluations in a row above the band
  the agent has become too good (it rarely gets worse again), and training
  starts over (a new network init, an empty buffer, full exploration) within the
  same budget; about one seed in four does this on Monolith ``state``.
* **the budget**: if ``agent_steps`` env steps (all attempts together) pass
  without an accepted checkpoint, training stops with a one-line error giving
  the best evaluation reached and whether it was below or above the band; the
  training state is kept, and a larger ``--agent-steps`` continues from it.

Learning: :class:`uges_cli.algos.cql.DiscreteCQLLearner` with ``alpha = 0`` is
plain QR-DQN (the quantile network and quantile Huber loss are shared with the
offline learner, not written twice), ``n_critics = 1`` by default; n-step returns
go in through its per-sample ``discount`` (= gamma^k, k <= n the steps actually
summed). Exploration is epsilon-greedy with a linear decay.

Defaults follow the OffWorld authors' Monolith QR-DQN (Tianshou 0.4.3 example;
see ``/work/shared/reference/NOTES.md``): 200 quantiles, lr 3e-4, gamma 0.95,
n_step 3, target update every 200 updates, buffer 25,000, batch 256 with one
update every 10 env steps (Tianshou's step_per_collect 10, update_per_step 0.1),
eps 1.0 -> 0.1, the four-conv CNN for images (``uges_cli.nets``) with an FC-64
head. On this 2-core CPU a 256-sample update of 200 quantiles takes ~20 ms, so
training runs at ~300 env steps/s on ``state``; batch 64 every 2 steps reached
the band in about as many env steps and was slower per step, so the authors'
batch is kept. Changed, and why:

* epsilon decays over ``exploration_fraction`` (0.2) of the step budget, not a
  fixed 40k steps: the budget scales the schedule (at the default 100k budget
  that is 20k steps);
* the state-vector MLP is (256, 256), the learner's default;
* the agent collects with ``rollout_epsilon`` 0.1, not greedily (see that field).

Files, in ``RUN/agents/<name>/`` (all written atomically)::

    config.json    the resolved training config, what optimal means, the band,
                   the selection rule, the evaluation history and the outcome
    agent.pt       the accepted agent (see :func:`load_agent`); its presence marks
                   a finished agent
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
start pose). Every file loads with ``torch.load(weights_only=True)``; the replay
buffer is small (1.4 MB for Monolith states, 115 MB for 48x48 depth images at
25k transitions), so it is saved whole.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.evaluation import EVAL_SEED, evaluate
from uges_cli.fsutil import atomic_save, atomic_write_json, atomic_write_text, to_json
from uges_cli.rollout import episode_seed

__all__ = [
    "AGENT_FORMAT",
    "SOAConfig",
    "SOAResult",
    "NStepReplay",
    "LinearEpsilon",
    "SOAAgent",
    "train_soa",
    "load_agent",
    "resolve_optimal",
    "agent_file",
    "file_sha256",
]

AGENT_FORMAT = "uges-soa-agent"
AGENT_VERSION = 1
TRAINING_FORMAT = "uges-soa-training"
AGENT_FILE = "agent.pt"
TRAINING_FILE = "training.pt"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
#: Base seed of training episodes (kept apart from collection seeds, which start at 0).
TRAIN_SEED = 2_000_003
#: Base seed of the confirmation episodes (unrelated to EVAL_SEED's through SeedSequence).
CONFIRM_SEED = EVAL_SEED + 1
#: Config fields that may change between a training run and its resume.
RESUMABLE_CHANGES = ("agent_steps",)


# --------------------------------------------------------------------------- config


@dataclass
class SOAConfig:
    """Options of the SOA's online training (defaults: see the module docstring)."""

    env: str = "uges/Monolith-v0"
    """Gymnasium env id (a discrete action space is required)."""
    env_options: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the env (Monolith: ``obs``, ``image_size``)."""
    target: float = 0.6
    """Fraction of optimal to reach, in (0, 1] (paper: about 0.6)."""
    tolerance: float = 0.15
    """Width of the accepted band above the target, as a fraction of optimal:
    accepted mean returns lie in ``[target, target + tolerance] x optimal``."""
    optimal: float | None = None
    """Optimal mean return; None = the env's reference optimum (Monolith: the
    scripted expert's measured success rate)."""
    agent_steps: int = 100_000
    """Budget of env steps; training fails with the best evaluation reached if
    no checkpoint is accepted before it runs out."""
    seed: int = 0
    """Seeds the network init, exploration, replay sampling and training episodes."""
    # ---- QR-DQN (DiscreteCQLLearner with alpha = 0)
    n_quantiles: int = 200
    """Quantiles per action (authors: 200)."""
    n_critics: int = 1
    """Ensemble size M (acting uses the mean Q); 1 = plain QR-DQN."""
    hidden_sizes: tuple[int, ...] | None = None
    """MLP widths; None = (256, 256) for states, (64,) after the CNN for images (authors: FC 64)."""
    lr: float = 3e-4
    """Adam learning rate (authors: 3e-4)."""
    gamma: float = 0.95
    """Discount (authors: 0.95)."""
    n_step: int = 3
    """n-step returns (authors: 3)."""
    target_update_interval: int = 200
    """Gradient updates between target-network copies (authors: 200)."""
    buffer_size: int = 25_000
    """Replay capacity in transitions (authors: 25,000)."""
    batch_size: int = 256
    """Transitions per update (authors: 256)."""
    update_every: int = 10
    """Env steps per gradient update (authors, Tianshou: 10 steps per collect, 0.1 updates per step)."""
    learning_starts: int = 1_000
    """Env steps of (random) experience before the first update."""
    eps_start: float = 1.0
    """Initial exploration epsilon (authors: 1.0)."""
    eps_end: float = 0.1
    """Final exploration epsilon (authors: 0.1)."""
    exploration_fraction: float = 0.2
    """Fraction of ``agent_steps`` over which epsilon decays linearly (authors: 40k steps)."""
    exploration_steps: int | None = None
    """Decay length in env steps; None = ``exploration_fraction x agent_steps`` (fixed at the start)."""
    rollout_epsilon: float = 0.1
    """Epsilon of the saved agent when it is evaluated and when it collects (0 = greedy).
    0.1 = the final training epsilon. Greedy Monolith SOAs fail by spinning on the
    spot for the whole episode (about 95% of their failures are 100 turns the same
    way), which makes deterministic, degenerate data; at 0.1 that drops to about a
    third and successful trajectories are longer (about 27 steps against the
    expert's 13), closer to the paper's SOA (45 steps per successful trajectory)."""
    # ---- evaluation and stopping
    min_updates: int = 100
    """No evaluation or snapshot before this many gradient updates: a barely trained
    network's greedy map of states to actions can land in the band by chance (one
    at initialisation scored 0.63 on Monolith), and that is not a trained agent."""
    eval_every: int = 1_000
    """Env steps between evaluations."""
    snapshots_per_eval: int = 8
    """Learner snapshots kept between two evaluations (every ``eval_every / this``
    steps): near the band they are screened for an in-band checkpoint, because
    the greedy policy can jump across the band between two evaluations."""
    approach_margin: float = 0.3
    """Screen the snapshots when this evaluation or the previous one reached
    ``(target - approach_margin) x optimal`` (far below the band it is not worth it)."""
    overshoot_patience: int = 10
    """Give up after this many evaluations in a row above the band (with no in-band
    snapshot found): the agent has become too good and rarely gets worse again."""
    eval_episodes: int = 100
    """Episodes per evaluation (fixed seeds, the same for every evaluation)."""
    confirm_episodes: int = 200
    """Fresh episodes that confirm a candidate; their mean is the recorded success."""
    eval_envs: int = 25
    """Env copies evaluations run side by side (batched forward passes), in chunks."""
    # ---- bookkeeping
    checkpoint_every: int = 10_000
    """Env steps between training checkpoints (also written on Ctrl-C and at the end)."""
    log_every: int = 1_000
    """Env steps per progress report and metrics line."""
    device: str = "cpu"
    """Torch device of the networks."""
    threads: int | None = 1
    """Torch CPU threads while training (restored after). 1: the updates are small
    (batch 64), a second intra-op thread gains little on an idle 2-core machine and
    costs 10x when the cores are shared; None = torch's default."""

    def validate(self) -> None:
        """Raise UsageError on out-of-range options."""
        t = self.target
        if not isinstance(t, (int, float)) or not math.isfinite(t) or not 0 < t <= 1:
            raise UsageError(f"--target must be a fraction of optimal in (0, 1], got {t}")
        if self.optimal is not None and (not math.isfinite(self.optimal) or self.optimal <= 0):
            raise UsageError(f"--optimal must be a positive mean return, got {self.optimal}")
        if not 0 <= self.approach_margin <= 1:
            raise UsageError(f"approach_margin must be in [0, 1], got {self.approach_margin}")
        if not 0 <= self.tolerance <= 1:
            raise UsageError(f"tolerance must be in [0, 1], got {self.tolerance}")
        for key in ("agent_steps", "n_quantiles", "n_critics", "n_step", "target_update_interval",
                    "buffer_size", "batch_size", "update_every", "eval_every", "eval_episodes",
                    "confirm_episodes", "checkpoint_every", "log_every", "snapshots_per_eval", "min_updates",
                    "eval_envs",
                    "overshoot_patience"):
            v = getattr(self, key)
            if not isinstance(v, int) or v < 1:
                flag = "--agent-steps" if key == "agent_steps" else key
                raise UsageError(f"{flag} must be a positive whole number, got {v}")
        if self.learning_starts < self.batch_size:
            raise UsageError(f"learning_starts ({self.learning_starts}) must be at least batch_size "
                             f"({self.batch_size})")
        for key in ("eps_start", "eps_end", "rollout_epsilon", "exploration_fraction"):
            v = getattr(self, key)
            if not 0 <= v <= 1:
                raise UsageError(f"{key} must be in [0, 1], got {v}")
        if not 0 < self.gamma <= 1:
            raise UsageError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise UsageError(f"threads must be a positive whole number or None, got {self.threads}")
        if self.hidden_sizes is not None:
            self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)

    def eps_decay_steps(self) -> int:
        if self.exploration_steps is not None:
            return max(1, int(self.exploration_steps))
        return max(1, int(round(self.exploration_fraction * self.agent_steps)))

    def learner_config(self, image_obs: bool) -> DiscreteCQLConfig:
        hidden = self.hidden_sizes or ((64,) if image_obs else (256, 256))
        return DiscreteCQLConfig(
            n_critics=self.n_critics, n_quantiles=self.n_quantiles, lr=self.lr, gamma=self.gamma,
            alpha=0.0, target_update_interval=self.target_update_interval, hidden_sizes=hidden,
            image_encoder="per_member", seed=self.seed, device=self.device,
        )


@dataclass
class SOAResult:
    """What :func:`train_soa` produced (or found already there)."""

    path: Path
    """The agent file (``RUN/agents/<name>/agent.pt``)."""
    measured_success: float
    """Mean return on the confirmation episodes (the recorded success)."""
    selection_success: float
    """Mean return on the evaluation that picked the checkpoint."""
    optimal: float
    optimal_means: str
    target: float
    band: tuple[float, float]
    env_steps: int
    """Env steps of training it took (summed over resumes)."""
    seconds: float
    """Wall time of training (summed over resumes)."""
    checkpoint_step: int = 0
    """Env step of the accepted weights (a snapshot before ``env_steps`` after an overshoot)."""
    reused: bool = False
    resumed: bool = False


# --------------------------------------------------------------------------- optimal


def resolve_optimal(env_id: str, optimal: float | None) -> tuple[float, str]:
    """The optimal mean return and what it means.

    Raises:
        UsageError: no reference optimum is known for ``env_id`` and none was given.
    """
    if optimal is not None:
        return float(optimal), "given by the user (--optimal)"
    from uges_cli.envs.reference import reference_scores

    refs = reference_scores(env_id)
    if refs is None:
        raise UsageError(f"uges knows no optimal return for {env_id}; give --optimal X (the optimal mean return)")
    if refs.max_score <= 0:
        raise UgesError(f"the reference optimum of {env_id} is {refs.max_score}; give --optimal X")
    return float(refs.max_score), (
        f"mean return of the {refs.max_policy} policy over {refs.episodes} seeded episodes "
        f"(for {env_id} the scripted expert's measured success rate; uges_cli.envs.reference)")


# --------------------------------------------------------------------------- replay


class NStepReplay:
    """Preallocated ring buffer of n-step transitions; a batch is one indexing op per field.

    ``add`` takes one env step at a time and folds the last ``n`` steps of the
    running episode into n-step transitions::

        obs_t, a_t, R = sum_{k<K} gamma^k r_{t+k}, next_obs = obs_{t+K},
        terminated, discount = gamma^K

    with ``K = n``, or fewer where the episode ended first (``terminated``: no
    bootstrap; truncated by the time limit: bootstrap from the last observation
    with gamma^K). Observations keep their dtype (uint8 images stay uint8).

    Memory: ``2 x capacity x obs bytes`` (obs and next_obs): 1.4 MB for Monolith
    states at 25k, 115 MB for 48x48 depth images.
    """

    def __init__(self, capacity: int, obs_shape: Sequence[int], obs_dtype: np.dtype, n_step: int, gamma: float):
        self.capacity = int(capacity)
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        shape = (self.capacity, *obs_shape)
        self.obs = np.zeros(shape, dtype=obs_dtype)
        self.next_obs = np.zeros(shape, dtype=obs_dtype)
        self.actions = np.zeros(self.capacity, dtype=np.int64)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        self.discount = np.zeros(self.capacity, dtype=np.float32)
        self.pos = 0  # next row to write
        self.size = 0
        self._pending: list[tuple[np.ndarray, int, float]] = []  # (obs, action, reward) of the running episode
        self._powers = self.gamma ** np.arange(self.n_step + 1)

    def __len__(self) -> int:
        return self.size

    def _write(self, obs, action: int, ret: float, next_obs, terminated: bool, k: int) -> None:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = ret
        self.terminated[i] = float(terminated)
        self.discount[i] = self._powers[k]
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _emit_first(self, next_obs, terminated: bool) -> None:
        k = len(self._pending)
        ret = sum(self._powers[j] * r for j, (_, _, r) in enumerate(self._pending))
        obs, action, _ = self._pending.pop(0)
        self._write(obs, action, ret, next_obs, terminated, k)

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool) -> None:
        """Record one env step (``obs`` is the observation the action was taken in)."""
        self._pending.append((obs, int(action), float(reward)))
        if terminated or truncated:
            while self._pending:
                self._emit_first(next_obs, terminated)
        elif len(self._pending) == self.n_step:
            self._emit_first(next_obs, False)

    def end_episode(self) -> None:
        """Drop the running episode's unfinished steps (an episode cut by the trainer)."""
        self._pending.clear()

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A uniform batch for ``DiscreteCQLLearner.update`` (CPU tensors)."""
        idx = rng.integers(0, self.size, size=batch_size)
        return {
            "obs": torch.from_numpy(self.obs[idx]),
            "actions": torch.from_numpy(self.actions[idx]),
            "rewards": torch.from_numpy(self.rewards[idx]),
            "next_obs": torch.from_numpy(self.next_obs[idx]),
            "terminated": torch.from_numpy(self.terminated[idx]),
            "discount": torch.from_numpy(self.discount[idx]),
        }

    _ARRAYS = ("obs", "next_obs", "actions", "rewards", "terminated", "discount")

    def state_dict(self) -> dict:
        """The stored transitions (up to ``size``) as tensors; the running episode is not kept."""
        n = self.size
        return {"pos": self.pos, "size": n,
                **{k: torch.from_numpy(np.ascontiguousarray(getattr(self, k)[:n])) for k in self._ARRAYS}}

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        if n > self.capacity:
            raise ValueError(f"saved buffer holds {n} transitions, capacity is {self.capacity}")
        for k in self._ARRAYS:
            getattr(self, k)[:n] = state[k].numpy()
        self.size, self.pos = n, int(state["pos"])
        self._pending.clear()


@dataclass
class LinearEpsilon:
    """Epsilon from ``start`` to ``end`` linearly over ``steps`` env steps, then ``end``."""

    start: float
    end: float
    steps: int

    def __call__(self, step: int) -> float:
        frac = min(1.0, step / self.steps)
        return self.start + frac * (self.end - self.start)


# --------------------------------------------------------------------------- the agent


def _describe_env(env_id: str, env_options: dict[str, Any]) -> str:
    opts = ", ".join(f"{k}={v}" for k, v in sorted(env_options.items()))
    return f"{env_id} ({opts})" if opts else env_id


def _env_facts(env: gym.Env) -> tuple[str | None, str | None, tuple[int, ...], str]:
    """(env id, observation mode or None, obs shape, obs dtype) of a made env."""
    spec = env.spec
    obs_mode = getattr(env.unwrapped, "obs_mode", None)
    space = env.observation_space
    return (spec.id if spec is not None else None, obs_mode, tuple(int(d) for d in space.shape),
            str(np.dtype(space.dtype)))


class SOAAgent:
    """A trained SOA: its learner and what it was trained for.

    Attributes:
        learner: the ``DiscreteCQLLearner`` (alpha = 0).
        meta: the agent file's facts (``env_id``, ``env_options``, ``obs_mode``,
            ``obs_shape``, ``measured_success``, ``target``, ``optimal``...).
        path: the agent file.
    """

    def __init__(self, learner: DiscreteCQLLearner, meta: dict[str, Any], path: Path | None = None):
        self.learner = learner
        self.meta = meta
        self.path = path
        self.n_actions = int(meta["n_actions"])
        self.rollout_epsilon = float(meta.get("rollout_epsilon", 0.0))

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, epsilon: float = 0.0,
                  rng: np.random.Generator | None = None) -> np.ndarray:
        """Greedy (or epsilon-greedy) actions: ``[k, *obs_shape] -> int64 [k]``."""
        actions = self.learner.act(torch.as_tensor(np.asarray(obs))).cpu().numpy()
        if epsilon > 0:
            rng = rng or np.random.default_rng()
            explore = rng.random(len(actions)) < epsilon
            if explore.any():
                actions[explore] = rng.integers(0, self.n_actions, size=int(explore.sum()))
        return actions

    def folded_greedy(self, probes: int = 512) -> Callable[[np.ndarray], np.ndarray] | None:
        """For state vectors: the greedy policy with the quantile mean folded into the last layer.

        ``Q = mean_n z_n`` and ``z = h W + b`` is linear, so ``Q = h mean_n(W) + mean_n(b)``:
        the head shrinks from ``A x N`` outputs to ``A`` (4 x 200 -> 4 for Monolith),
        most of the network's work. Returns ``obs [k, D] -> int64 [k]``, or None for
        images or a network of another shape. It is checked against
        ``learner.act`` on ``probes`` random states at build time (None if any
        argmax differs: the two sum in different orders, so they agree to float
        rounding only).
        """
        critic = self.learner.critic
        mlp = getattr(critic, "mlp", None)
        if getattr(critic, "encoder", True) is not None or mlp is None or len(self.meta.get("obs_shape", [])) != 1:
            return None
        try:
            m, a, n = int(critic.n_members), int(critic.n_actions), int(critic.n_quantiles)
            ws = [layer.weight.detach().clone() for layer in mlp.layers]  # [M, in, out]
            bs = [layer.bias.detach().clone() for layer in mlp.layers]  # [M, 1, out]
            ws[-1] = ws[-1].reshape(m, ws[-1].shape[1], a, n).mean(-1)  # [M, in, A]
            bs[-1] = bs[-1].reshape(m, 1, a, n).mean(-1)  # [M, 1, A]
        except (AttributeError, RuntimeError, TypeError):
            return None
        last = len(ws) - 1
        if m == 1:  # plain 2-D matmuls
            w2, b2 = [w[0] for w in ws], [b[0, 0] for b in bs]

            def act(obs: np.ndarray) -> np.ndarray:
                h = torch.from_numpy(np.asarray(obs, dtype=np.float32))
                for i in range(last + 1):
                    h = torch.addmm(b2[i], h, w2[i])
                    if i < last:
                        h = torch.relu_(h)
                return h.argmax(-1).numpy()
        else:
            def act(obs: np.ndarray) -> np.ndarray:
                h = torch.from_numpy(np.asarray(obs, dtype=np.float32))
                h = h.expand(m, *h.shape)
                for i in range(last + 1):
                    h = torch.baddbmm(bs[i], h, ws[i])
                    if i < last:
                        h = torch.relu_(h)
                return h.mean(0).argmax(-1).numpy()

        rng = np.random.default_rng(0)
        probe = rng.uniform(-2.0, 2.0, size=(probes, *self.meta["obs_shape"])).astype(np.float32)
        with torch.inference_mode():
            same = np.array_equal(act(probe), self.learner.act(torch.from_numpy(probe)).cpu().numpy())
        return act if same else None

    def check_env(self, env: gym.Env, what: str = "this env") -> None:
        """Raise a one-line UgesError when ``env`` is not the env (and observation mode) it was trained on."""
        env_id, obs_mode, obs_shape, obs_dtype = _env_facts(env)
        m = self.meta
        trained = _describe_env(m["env_id"], m.get("env_options", {}))
        where = f"the agent {self.path}" if self.path else "the agent"
        if env_id != m["env_id"]:
            raise UgesError(f"{where} was trained on {trained}, not on {env_id}; train one for {env_id} "
                            f"(drop --agent) or collect in {m['env_id']}")
        if obs_mode != m.get("obs_mode"):
            raise UgesError(f"{where} was trained on {trained} with obs={m.get('obs_mode')}, but {what} has "
                            f"obs={obs_mode}; pass --obs {m.get('obs_mode')} or train an agent for obs={obs_mode}")
        if list(obs_shape) != list(m["obs_shape"]) or obs_dtype != m["obs_dtype"]:
            raise UgesError(f"{where} was trained on {trained} with observations {tuple(m['obs_shape'])} "
                            f"{m['obs_dtype']}, but {what} gives {obs_shape} {obs_dtype} "
                            f"(a different --image-size?)")
        n = getattr(env.action_space, "n", None)
        if n is None or int(n) != self.n_actions:
            raise UgesError(f"{where} has {self.n_actions} actions, {what} has {env.action_space}")


def agent_file(path: Path | str) -> Path:
    """``path`` itself, or ``path/agent.pt`` when it is a folder."""
    p = Path(path)
    return p / AGENT_FILE if p.is_dir() else p


def load_agent(path: Path | str, device: str = "cpu") -> SOAAgent:
    """Load an agent file (or the agent folder holding ``agent.pt``).

    Raises:
        UgesError: no such file, not a uges SOA agent, or unreadable.
    """
    p = agent_file(path)
    if not p.is_file():
        raise UgesError(f"no agent at {path} (expected an agent.pt file or a folder holding one)")
    try:
        state = torch.load(p, map_location=device, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one user-facing error
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UgesError(f"{p} is not a readable agent file ({first[:200]})") from None
    if not isinstance(state, dict) or state.get("format") != AGENT_FORMAT:
        raise UgesError(f"{p} is not a uges SOA agent file (made by `uges collect --policy soa`)")
    if int(state.get("version", 0)) > AGENT_VERSION:
        raise UgesError(f"{p} is agent format {state.get('version')}; this uges reads up to {AGENT_VERSION}")
    meta = {k: v for k, v in state.items() if k != "learner"}
    lcfg = DiscreteCQLConfig(**{**state["learner_config"], "device": device})
    learner = DiscreteCQLLearner(tuple(state["obs_shape"]), int(state["n_actions"]), lcfg)
    try:
        learner.load_state_dict(state["learner"])
    except (KeyError, RuntimeError) as exc:
        raise UgesError(f"{p}: the networks do not match its own config ({str(exc).splitlines()[0][:200]})") from None
    learner.critic.eval()
    return SOAAgent(learner, meta, p)


# --------------------------------------------------------------------------- files


def _atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` through a temporary file in the same folder and a rename."""
    atomic_save(path, lambda tmp: torch.save(obj, tmp))


def file_sha256(path: Path) -> str:
    """``sha256:<hex>`` of a file's bytes (recorded with datasets collected by an agent)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


def _config_dict(cfg: SOAConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["hidden_sizes"] = list(cfg.hidden_sizes) if cfg.hidden_sizes is not None else None
    return json.loads(to_json(d))  # plain JSON types, as config.json stores them


def _config_diff(a: dict[str, Any], b: dict[str, Any], ignore: Sequence[str] = ()) -> list[str]:
    return [f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in sorted(set(a) | set(b))
            if k not in ignore and a.get(k) != b.get(k)]


# --------------------------------------------------------------------------- training


class _Trainer:
    """The training loop's state; one instance per ``train_soa`` call."""

    def __init__(self, cfg: SOAConfig, agent_dir: Path, on_progress: Callable[[dict], None] | None):
        self.cfg = cfg
        self.dir = agent_dir
        self.on_progress = on_progress
        self.optimal, self.optimal_means = resolve_optimal(cfg.env, cfg.optimal)
        self.band = (cfg.target * self.optimal, (cfg.target + cfg.tolerance) * self.optimal)
        self.env = make_env(cfg.env, **cfg.env_options)
        env_id, self.obs_mode, self.obs_shape, self.obs_dtype = _env_facts(self.env)
        if not isinstance(self.env.action_space, gym.spaces.Discrete):
            self.env.close()
            raise UsageError(f"the SOA (QR-DQN) needs a discrete action space; {cfg.env} has {self.env.action_space}")
        self.env_id = env_id or cfg.env
        self.n_actions = int(self.env.action_space.n)
        self.image = len(self.obs_shape) == 3
        self.attempt = 0  # fresh starts after an overshoot (see run)
        self.attempt_start = 0  # env step at which this attempt began
        self.lcfg = self.attempt_config(0)
        self.learner = DiscreteCQLLearner(self.obs_shape, self.n_actions, self.lcfg)
        self.buffer = NStepReplay(cfg.buffer_size, self.obs_shape, np.dtype(self.obs_dtype), cfg.n_step, cfg.gamma)
        self.eps = LinearEpsilon(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps())
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 11]))
        self.step = 0
        self.episode = 0
        self.seconds = 0.0
        self.history: list[dict] = []
        self.next_eval = cfg.eval_every
        self.eval_envs: list[gym.Env] | None = None
        self.probe: DiscreteCQLLearner | None = None
        self.resumed = False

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
        self.buffer.size = self.buffer.pos = 0
        self.buffer.end_episode()
        self.next_eval = self.step + self.cfg.eval_every

    # ---- checkpoints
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

    def save_training(self) -> None:
        _atomic_torch_save(self.training_state(), self.dir / TRAINING_FILE)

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
        self.resumed = True

    # ---- reporting
    def log(self, rec: dict) -> None:
        with open(self.dir / METRICS_FILE, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
        if self.on_progress is not None:
            self.on_progress(rec)

    # ---- evaluation
    def evaluate(self, learner: DiscreteCQLLearner, episodes: int, seed: int) -> float:
        """Mean return of ``learner``'s policy (``rollout_epsilon``) on ``episodes`` seeded episodes.

        Runs batched :func:`uges_cli.evaluation.evaluate` in chunks of ``eval_envs``
        env copies (200 camera envs would take a minute and 4.5 GB to make); chunk c
        has base seed ``episode_seed(seed, c)``, so the episode set is fixed.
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

    def _close_eval_envs(self) -> None:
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

    def check(self, step: int, learner: DiscreteCQLLearner, eps: float, elapsed: float,
              lookback: bool = False) -> dict:
        """Evaluate ``learner`` (the weights of env step ``step``); confirm it when it is in the band."""
        cfg = self.cfg
        lo, hi = self.band
        mean = self.evaluate(learner, cfg.eval_episodes, EVAL_SEED)
        rec = {"kind": "eval", "step": step, "return_mean": mean, "epsilon": eps, "band": [lo, hi],
               "episodes": cfg.eval_episodes, "seconds": elapsed, "attempt": self.attempt}
        if lookback:
            rec["snapshot_of_step"] = step
            rec["at_step"] = self.step
        if lo <= mean <= hi:
            confirm = self.evaluate(learner, cfg.confirm_episodes, CONFIRM_SEED)
            rec["confirm_return_mean"] = confirm
            rec["accepted"] = lo <= confirm <= hi
        self.history.append(rec)
        self.log(rec)
        return rec

    def screen(self, snapshots: list[tuple[int, float, dict]], elapsed: float) -> tuple[dict, dict] | None:
        """Evaluate the snapshots since the last evaluation; confirm the in-band ones, closest to the target first.

        Between two evaluations the greedy policy can jump (Monolith ``state``: 0.3
        -> 0.9 within ~100 updates) and go back down, so every snapshot is screened,
        not bisected.
        """
        lo, hi = self.band
        screened = []
        for step, eps, state in snapshots:
            mean = self.evaluate(self._probe(state), self.cfg.eval_episodes, EVAL_SEED)
            rec = {"kind": "eval", "step": step, "return_mean": mean, "epsilon": eps, "band": [lo, hi],
                   "episodes": self.cfg.eval_episodes, "seconds": elapsed, "snapshot": True, "at_step": self.step,
                   "attempt": self.attempt}
            screened.append((rec, state))
        for rec, state in sorted(screened, key=lambda rs: rs[0]["return_mean"]):
            if lo <= rec["return_mean"] <= hi:
                confirm = self.evaluate(self._probe(state), self.cfg.confirm_episodes, CONFIRM_SEED)
                rec["confirm_return_mean"] = confirm
                rec["accepted"] = lo <= confirm <= hi
                if rec["accepted"]:
                    break
        for rec, _ in screened:  # in step order
            self.history.append(rec)
            self.log(rec)
        return next(((rec, state) for rec, state in screened if rec.get("accepted")), None)

    # ---- the loop
    def run(self) -> SOAResult | None:
        cfg = self.cfg
        lo, hi = self.band
        env, buf, rng = self.env, self.buffer, self.rng
        obs, _ = env.reset(seed=episode_seed(TRAIN_SEED + cfg.seed, self.episode))
        t_start = time.perf_counter()
        t_log, step_log = t_start, self.step
        metrics: dict[str, float] = {}
        snap_every = max(1, cfg.eval_every // cfg.snapshots_per_eval)
        snapshots: list[tuple[int, float, dict]] = []  # (step, epsilon, learner state) since the last eval
        near = lo - cfg.approach_margin * self.optimal  # screen snapshots once evaluations get here
        last_mean = self.history[-1]["return_mean"] if self.history else -math.inf
        above = 0  # evaluations above the band in a row
        try:
            while self.step < cfg.agent_steps:
                learner = self.learner  # replaced by a fresh start
                eps = self.eps(self.step - self.attempt_start)
                if rng.random() < eps:
                    action = int(rng.integers(self.n_actions))
                else:
                    action = int(learner.act(torch.as_tensor(obs)[None])[0])
                next_obs, reward, terminated, truncated, _ = env.step(action)
                buf.add(obs, action, reward, next_obs, terminated, truncated)
                self.step += 1
                if terminated or truncated:
                    self.episode += 1
                    obs, _ = env.reset(seed=episode_seed(TRAIN_SEED + cfg.seed, self.episode))
                else:
                    obs = next_obs
                if self.step - self.attempt_start >= cfg.learning_starts and self.step % cfg.update_every == 0:
                    metrics = learner.update(buf.sample(cfg.batch_size, rng))

                if self.step % cfg.log_every == 0:
                    now = time.perf_counter()
                    self.log({"kind": "train", "step": self.step, "episodes": self.episode, "epsilon": eps,
                              "updates": learner.num_updates, "td_loss": metrics.get("td_loss"),
                              "q_mean": metrics.get("q_mean"),
                              "env_steps_per_s": (self.step - step_log) / max(now - t_log, 1e-9)})
                    t_log, step_log = now, self.step

                trained = learner.num_updates >= cfg.min_updates
                if self.step >= self.next_eval and not trained:
                    self.next_eval = self.step + cfg.eval_every
                elif self.step >= self.next_eval:
                    elapsed = self.seconds + time.perf_counter() - t_start
                    rec = self.check(self.step, learner, eps, elapsed)
                    accepted = (rec, None) if rec.get("accepted") else None
                    if accepted is None and snapshots and max(last_mean, rec["return_mean"]) >= near:
                        accepted = self.screen(snapshots, elapsed)
                    if accepted is not None:
                        self.seconds += time.perf_counter() - t_start
                        return self.finish(*accepted)
                    last_mean = rec["return_mean"]
                    above = above + 1 if last_mean > hi else 0
                    if above >= cfg.overshoot_patience:
                        # Too good, and it rarely gets worse again: start over with another
                        # init while the budget lasts (the budget counts every attempt).
                        self.log({"kind": "restart", "step": self.step, "attempt": self.attempt + 1,
                                  "reason": f"{above} evaluations in a row above the band"})
                        self.start_attempt(self.attempt + 1)
                        above, last_mean = 0, -math.inf
                    snapshots.clear()
                    self.next_eval = self.step + cfg.eval_every
                elif self.step % snap_every == 0 and trained:
                    # Weights between evaluations, for screen (a deep copy: ~4x the critic's size).
                    snapshots.append((self.step, eps, copy.deepcopy(learner.state_dict())))

                if self.step % cfg.checkpoint_every == 0:
                    self.seconds += time.perf_counter() - t_start
                    t_start = time.perf_counter()
                    self.save_training()
        except KeyboardInterrupt:
            self.seconds += time.perf_counter() - t_start
            self.save_training()  # atomic: a second Ctrl-C leaves the previous checkpoint
            raise
        finally:
            self._close_eval_envs()
        self.seconds += time.perf_counter() - t_start
        self.save_training()
        return None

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
            "train_seconds": self.seconds,
            "seed": cfg.seed,
        }
        config = {"soa_config": _config_dict(cfg), "eps_decay_steps": self.eps.steps,
                  "learner_config": {**asdict(self.lcfg), "hidden_sizes": list(self.lcfg.hidden_sizes)},
                  **facts, "selection_rule": selection_rule(), "history": self.history}
        atomic_write_json(self.dir / CONFIG_FILE, config)
        state = {"format": AGENT_FORMAT, "version": AGENT_VERSION, **facts,
                 "learner_config": config["learner_config"], "learner": learner_state}
        path = self.dir / AGENT_FILE
        _atomic_torch_save(state, path)  # written last: its presence marks a finished agent
        with contextlib.suppress(FileNotFoundError):
            (self.dir / TRAINING_FILE).unlink()
        return SOAResult(path, measured, float(rec["return_mean"]), self.optimal, self.optimal_means,
                         float(cfg.target), self.band, self.step, self.seconds, checkpoint_step=int(rec["step"]),
                         resumed=self.resumed)

    def close(self) -> None:
        self._close_eval_envs()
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
        try:
            saved = torch.load(agent_dir / TRAINING_FILE, map_location=cfg.device, weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise UgesError(f"{agent_dir / TRAINING_FILE} is unreadable ({str(exc).splitlines()[0][:200]}); "
                            f"remove it to train from scratch") from None
        if not isinstance(saved, dict) or saved.get("format") != TRAINING_FORMAT:
            raise UgesError(f"{agent_dir / TRAINING_FILE} is not a uges SOA training state; remove it")
        diff = _config_diff(saved["config"], _config_dict(cfg), ignore=RESUMABLE_CHANGES)
        if diff:
            raise UgesError(f"{agent_dir} holds an unfinished training for another setup ({'; '.join(diff)}); "
                            f"use another agent name, or remove {agent_dir / TRAINING_FILE} to start over")
    threads = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, agent_dir, saved, on_progress)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: SOAConfig, agent_dir: Path, saved: dict | None,
           on_progress: Callable[[dict], None] | None) -> SOAResult:
    trainer = _Trainer(cfg, agent_dir, on_progress)
    try:
        _trim_metrics(agent_dir / METRICS_FILE, int(saved["step"]) if saved is not None else 0)
        if saved is not None:
            trainer.restore(saved)
            if trainer.step >= cfg.agent_steps:
                raise UgesError(_budget_message(trainer, cfg, resumed_over=True))
        if on_progress is not None:
            on_progress({"kind": "start", "step": trainer.step, "agent_steps": cfg.agent_steps,
                         "resumed": trainer.resumed, "band": list(trainer.band), "optimal": trainer.optimal})
        result = trainer.run()
        if result is None:
            raise UgesError(_budget_message(trainer, cfg))
        return result
    finally:
        trainer.close()


def _trim_metrics(path: Path, step: int) -> None:
    """Keep the metrics lines up to ``step`` (those the resumed state has seen); none for a fresh start."""
    if not path.exists():
        return
    keep = []
    if step > 0:
        for line in path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError, TypeError):
                rec = json.loads(line)
                if rec.get("at_step", rec.get("step", 0)) <= step:
                    keep.append(line)
    atomic_write_text(path, "".join(line + "\n" for line in keep))


def _budget_message(trainer: _Trainer, cfg: SOAConfig, resumed_over: bool = False) -> str:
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
