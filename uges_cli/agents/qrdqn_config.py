"""The options of the QR-DQN sub-optimal agent's online training, and what "optimal" means.

See :mod:`uges_cli.agents.qrdqn_online` for the training they drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uges_cli.algos.cql import DiscreteCQLConfig
from uges_cli.envs.reference import reference_scores
from uges_cli.errors import UgesError, UsageError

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
    """Torch CPU threads while training (restored after). 1: the updates are small, a
    second intra-op thread gains little and costs much when the cores are shared;
    None = torch's default."""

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
    refs = reference_scores(env_id)
    if refs is None:
        raise UsageError(f"uges knows no optimal return for {env_id}; give --optimal X (the optimal mean return)")
    if refs.max_score <= 0:
        raise UgesError(f"the reference optimum of {env_id} is {refs.max_score}; give --optimal X")
    return float(refs.max_score), (
        f"mean return of the {refs.max_policy} policy over {refs.episodes} seeded episodes "
        f"(for {env_id} the scripted expert's measured success rate; uges_cli.envs.reference)")



@dataclass
class LinearEpsilon:
    """Epsilon from ``start`` to ``end`` linearly over ``steps`` env steps, then ``end``."""

    start: float
    end: float
    steps: int

    def __call__(self, step: int) -> float:
        frac = min(1.0, step / self.steps)
        return self.start + frac * (self.end - self.start)
