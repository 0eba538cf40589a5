"""CQL on SAC (continuous actions) over an ensemble of M critics.

The learner follows d3rlpy's ``CQL`` (Kumar et al. 2020, CQL(H) with importance
sampling), so that its speed can be compared with d3rlpy's at equal work, with
one change of structure and one of arithmetic:

Critic, member m (``y`` shared by all members):

    y      = r + gamma (1 - done) * min_k Q'_k(s', tanh(mu(s')))        (deterministic backup)
    TD_m   = mean_b (Q_m(s, a) - y)^2
    gap_m  = mean_b [ logsumexp over 3n samples { Q_m(s, a~pi(s)) - log pi(a|s),
                                                  Q_m(s, a~pi(s')) - log pi(a|s'),
                                                  Q_m(s, a~U[-1,1]) - log 0.5^A }
                      - Q_m(s, a) ]
    L      = sum_m TD_m + alpha * w * (gap_m - tau_alpha)

with the Lagrange multiplier ``alpha`` learned to keep ``gap`` near
``alpha_threshold`` (``alpha_lr = 0``: fixed ``initial_alpha``). ``soft_q_backup``
uses SAC's backup instead (a sampled next action, minus temperature x log-prob);
``conservative_weight = 0`` skips the conservative term and is plain SAC, which
the online agents of ``uges collect`` use. ``target_reduction = "member"`` gives
each member its own target (independent members) instead of the ensemble min.

Actor (after the critic step, as d3rlpy does): ``mean_b [ T log pi(a|s) - R_m Q_m(s, a) ]``
with ``a ~ pi(s)`` and ``R`` the ensemble minimum (Algorithm 1's policy step,
``actor_reduction = "min"``) or the mean; temperature ``T`` tuned to a target
entropy of ``-A``. For its first ``bc_steps`` updates the actor instead clones the
batch's actions, ``mean_b [ T log pi(a|s) - log pi(a_data|s) ]`` (the reference CQL's
``policy_eval_start``, RLlib's ``bc_iters``, CORL's ``bc_steps``), while the critics
train as always: the policy starts from the data's behaviour, not from a random actor
that follows critics which have not learned yet.

Structure: the conservative term's ``3 n B`` sampled-action rows go through the
critics in one forward pass (d3rlpy: three), and ``Q(s, a_data)`` is computed
once and shared by the TD and conservative terms (d3rlpy computes it twice).
On CPU the sampled-action pass runs chunk by chunk with a hand-written backward
(``nets.chunked``, ``sampled_pass``): the step's matmuls are unchanged, but the
elementwise work around them (ReLU and its backward, bias sums, casts) touches
cache-resident blocks instead of the whole ``[M, 3nB, 256]`` activations.

Arithmetic (``precision``): with ``bf16`` the hidden layers of that sampled-action
pass, 30/31 of the critic work at n=10, run in bfloat16 (CPUs with
AVX512-BF16 or AMX multiply bf16 several times faster than float32); the last layer, the TD rows,
the targets, the actor and every loss stay float32. ``auto`` = bf16 on such CPUs,
float32 elsewhere (including CUDA, where it was not measured).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from uges_cli.nets.continuous import ActionScaler, EnsembleContinuousCritic, TanhGaussianActor, data_log_prob
from uges_cli.nets.kernels.chunked import chunked_ensemble_mlp, default_chunk_rows
from uges_cli.nets.kernels.precision import PRECISIONS, cpu_has_fast_bf16, resolve_compute_dtype
from uges_cli.nets.sigma import ensemble_sigma

__all__ = ["CQLSACConfig", "CQLSACLearner", "continuous_cql_gap", "reduce_ensemble", "PRECISIONS",
           "cpu_has_fast_bf16", "policy_from_state"]

REDUCTIONS = ("min", "mean")
SAMPLED_PASSES = ("auto", "chunked", "autograd")


def reduce_ensemble(q: Tensor, how: str) -> Tensor:
    """``[M, ...] -> [...]``: the minimum (pessimistic) or the mean over members."""
    if how == "min":
        return q.min(dim=0).values
    if how == "mean":
        return q.mean(dim=0)
    raise ValueError(f"reduction must be one of {REDUCTIONS}, got {how!r}")


def continuous_cql_gap(q_data: Tensor, q_pi_t: Tensor, logp_t: Tensor, q_pi_tp1: Tensor,
                       logp_tp1: Tensor, q_rand: Tensor, act_dim: int) -> Tensor:
    """CQL(H)'s importance-sampled gap ``logsumexp Q(s, .) - Q(s, a_data)``, per member.

    Args:
        q_data: ``[M, B]`` Q of the dataset actions.
        q_pi_t, q_pi_tp1, q_rand: ``[M, n, B]`` Q(s, .) of actions sampled from
            pi(s), from pi(s') and uniformly from ``[-1, 1]^A``.
        logp_t, logp_tp1: ``[n, B]`` log-probabilities of the policy samples.
        act_dim: A (the uniform density is ``0.5^A``).

    Returns:
        ``[M]``: each member's batch mean of the gap.
    """
    log_uniform = act_dim * math.log(0.5)
    stacked = torch.cat([q_pi_t - logp_t, q_pi_tp1 - logp_tp1, q_rand - log_uniform], dim=1)  # [M, 3n, B]
    return (torch.logsumexp(stacked, dim=1) - q_data).mean(dim=-1)


@dataclass
class CQLSACConfig:
    """Options of ``CQLSACLearner``. Defaults: the paper's MuJoCo parameters (M=10,
    actor lr 1e-4, critic lr 3e-4, hidden [256, 256], gamma 0.99) and d3rlpy's CQL
    defaults for the rest (its MuJoCo reproduction settings)."""

    n_critics: int = 10
    """M, the ensemble size."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP widths of the actor and of every critic."""
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    temp_lr: float = 1e-4
    """Learning rate of SAC's temperature (0: fixed at ``initial_temperature``)."""
    initial_temperature: float = 1.0
    alpha_lr: float = 1e-4
    """Learning rate of CQL's Lagrange multiplier alpha (0: fixed at ``initial_alpha``)."""
    initial_alpha: float = 1.0
    alpha_threshold: float = 10.0
    """The gap the Lagrangian aims for (tau in the CQL paper)."""
    conservative_weight: float = 5.0
    """w; 0 turns the conservative term off (plain SAC)."""
    n_action_samples: int = 10
    """n: actions sampled per state from pi(s), pi(s') and uniform, for the logsumexp."""
    gamma: float = 0.99
    tau: float = 0.005
    """Polyak rate of the target critics."""
    soft_q_backup: bool = False
    """SAC's entropy-regularised backup instead of CQL's deterministic one."""
    target_reduction: str = "min"
    """``min``: one target from the minimum over members (d3rlpy); ``member``: each
    member bootstraps from its own target critic."""
    actor_reduction: str = "min"
    """How the actor reads the ensemble: ``min`` (pessimistic) or ``mean``."""
    bc_steps: int = 0
    """Updates whose actor step clones the batch's actions instead of maximising Q (module docstring)."""
    precision: str = "auto"
    """``auto`` | ``fp32`` | ``bf16``: arithmetic of the sampled-action pass (module docstring)."""
    impl: str = "auto"
    """How member MLPs are computed (``nets.ensemble``): ``auto``, ``batched``, ``loop``."""
    sampled_pass: str = "auto"
    """How the conservative term's sampled-action rows go through the critics:
    ``chunked`` (``nets.chunked``: cache-sized row chunks, hand-written backward),
    ``autograd`` (``VectorizedMLP.forward`` under autograd, the reference), or
    ``auto`` (chunked on CPU when the activations outgrow one chunk, autograd elsewhere:
    on GPUs the chunk loop would only add kernel launches; see
    ``CQLSACLearner.uses_chunked_pass``). Same function and gradients up to float32 rounding."""
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        if self.n_critics < 1 or self.n_action_samples < 1:
            raise ValueError("n_critics and n_action_samples must be >= 1")
        if self.bc_steps < 0:
            raise ValueError("bc_steps must be >= 0")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.sampled_pass not in SAMPLED_PASSES:
            raise ValueError(f"sampled_pass must be one of {SAMPLED_PASSES}, got {self.sampled_pass!r}")
        if self.target_reduction not in ("min", "member"):
            raise ValueError(f"target_reduction must be 'min' or 'member', got {self.target_reduction!r}")
        if self.actor_reduction not in REDUCTIONS:
            raise ValueError(f"actor_reduction must be one of {REDUCTIONS}, got {self.actor_reduction!r}")
        for key in ("actor_lr", "critic_lr"):
            if not getattr(self, key) > 0:
                raise ValueError(f"{key} must be > 0")
        for key in ("temp_lr", "alpha_lr", "conservative_weight"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be >= 0")
        if not (self.initial_temperature > 0 and self.initial_alpha > 0):
            raise ValueError("initial_temperature and initial_alpha must be > 0")

    def compute_dtype(self) -> torch.dtype:
        """The dtype of the sampled-action pass that ``precision`` resolves to."""
        return resolve_compute_dtype(self.precision, self.device)


class CQLSACLearner:
    """CQL-SAC on M critics; see the module docstring for the losses.

    Owns the actor, the critics and their Polyak targets, four Adam optimizers
    (actor, critics, temperature, alpha) and the update counter. Random draws
    (policy samples, uniform actions) come from torch's global generator, whose
    state ``uges train`` checkpoints.

    Args:
        obs_dim: D (state vectors only).
        action_low, action_high: the env's action bounds; batches carry env units.
        config: options; see ``CQLSACConfig``.
    """

    def __init__(self, obs_dim: int, action_low: Sequence[float], action_high: Sequence[float],
                 config: CQLSACConfig | None = None):
        self.config = cfg = config or CQLSACConfig()
        self.device = dev = torch.device(cfg.device)
        self.scaler = ActionScaler(action_low, action_high).to(dev)
        self.act_dim = act_dim = int(self.scaler.center.numel())
        self.obs_dim = obs_dim
        gen = torch.Generator().manual_seed(cfg.seed)
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.hidden_sizes, generator=gen).to(dev)
        self.critic = EnsembleContinuousCritic(obs_dim, act_dim, cfg.n_critics, cfg.hidden_sizes,
                                               impl=cfg.impl, generator=gen).to(dev)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_temp = torch.tensor(math.log(cfg.initial_temperature), device=dev, requires_grad=True)
        self.log_alpha = torch.tensor(math.log(cfg.initial_alpha), device=dev, requires_grad=True)
        fused = dev.type in ("cpu", "cuda")  # one kernel per tensor (see algos.cql)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=fused)
        # lr 0 = fixed (update() then never steps these)
        self.temp_opt = torch.optim.Adam([self.log_temp], lr=cfg.temp_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.target_entropy = -float(act_dim)
        self.compute_dtype = cfg.compute_dtype()
        self.num_updates = 0

    # ------------------------------------------------------------------ training
    def uses_chunked_pass(self, rows: int) -> bool:
        """Whether ``rows`` sampled-action rows per member go through ``nets.chunked``.

        ``auto``: on CPU, when one member's activations are larger than one chunk (below
        that they already stay in cache, and autograd's few batched calls cost less than
        the chunk loop's per-member calls); never on other devices.
        """
        how = self.config.sampled_pass
        if how != "auto":
            return how == "chunked"
        width = max(self.config.hidden_sizes, default=0)
        return (self.device.type == "cpu" and width > 0
                and rows > default_chunk_rows(width, self.compute_dtype))

    def _sampled_q(self, obs: Tensor, sampled: Tensor) -> Tensor:
        """Every member's Q of ``obs`` ``[B, D]`` repeated for ``sampled`` ``[k B, A]`` actions: ``[M, k B]``."""
        k = sampled.shape[0] // obs.shape[0]
        if not self.uses_chunked_pass(sampled.shape[0]):
            return self.critic(obs.repeat(k, 1), sampled, self.compute_dtype)
        # one [k, B, D + A] input written in place, instead of a repeat and a cat
        x = torch.empty(k, obs.shape[0], self.obs_dim + self.act_dim, device=obs.device)
        x[..., :self.obs_dim] = obs
        x[..., self.obs_dim:] = sampled.view(k, obs.shape[0], self.act_dim)
        return chunked_ensemble_mlp(self.critic.mlp, x.view(-1, x.shape[-1]), self.compute_dtype)[..., 0]

    def _target(self, next_obs: Tensor, rewards: Tensor, terminated: Tensor, discount, mu_tp1: Tensor,
                log_std_tp1: Tensor) -> Tensor:
        """TD targets, ``[B]`` (one for all members) or ``[M, B]`` (``member``)."""
        cfg = self.config
        if cfg.soft_q_backup:
            a_next, logp_next = self.actor.sample_from(mu_tp1, log_std_tp1)
        else:
            a_next, logp_next = torch.tanh(mu_tp1), None
        q_next = self.target(next_obs, a_next)  # [M, B]
        if cfg.target_reduction == "min":
            q_next = q_next.min(dim=0).values
        if logp_next is not None:
            q_next = q_next - self.log_temp.exp() * logp_next
        return rewards + discount * (1.0 - terminated) * q_next

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One critic step, one actor step, one temperature/alpha step, one Polyak step.

        Args:
            batch: ``obs [B, D]``, ``actions [B, A]`` (env units), ``rewards [B]``,
                ``next_obs [B, D]``, ``terminated`` float ``[B]``, optional
                ``discount [B]`` (default ``config.gamma``).

        Returns:
            ``loss`` (critic loss per member), ``td_loss``, ``cql_loss`` (the gap,
            mean over members), ``q_mean``, ``sigma`` (Algorithm 1: population std
            over members of Q(s, a_data), batch mean; 0 for M=1), ``actor_loss``,
            ``temperature``, ``alpha``.
        """
        cfg = self.config
        dev = self.device
        obs = batch["obs"].to(dev).float()
        actions = self.scaler.normalize(batch["actions"].to(dev).float())
        rewards = batch["rewards"].to(dev).float()
        next_obs = batch["next_obs"].to(dev).float()
        terminated = batch["terminated"].to(dev).float()
        discount = batch.get("discount")
        discount = cfg.gamma if discount is None else discount.to(dev)
        n, B, M = cfg.n_action_samples, obs.shape[0], cfg.n_critics
        conservative = cfg.conservative_weight > 0

        # ---- critic
        with torch.no_grad():
            mu_tp1, log_std_tp1 = self.actor.distribution(next_obs)
            y = self._target(next_obs, rewards, terminated, discount, mu_tp1, log_std_tp1)
        q_data = self.critic(obs, actions)  # [M, B], float32
        td = (q_data - y).pow(2).mean(dim=-1)  # [M]
        alpha = self.log_alpha.exp().clamp(0.0, 1e6)
        if conservative:
            with torch.no_grad():  # the samples are data for the critic, as in d3rlpy
                mu_t, log_std_t = self.actor.distribution(obs)
                pi_t, logp_t = self.actor.sample_from(mu_t, log_std_t, n)  # [n, B, A], [n, B]
                pi_tp1, logp_tp1 = self.actor.sample_from(mu_tp1, log_std_tp1, n)
                rand = torch.empty(n, B, self.act_dim, device=dev).uniform_(-1.0, 1.0)
                sampled = torch.cat([pi_t, pi_tp1, rand]).reshape(3 * n * B, self.act_dim)
            q_s = self._sampled_q(obs, sampled).view(M, 3 * n, B)
            gap = continuous_cql_gap(q_data, q_s[:, :n], logp_t, q_s[:, n:2 * n], logp_tp1, q_s[:, 2 * n:],
                                     self.act_dim)  # [M]
            penalty = cfg.conservative_weight * (gap - cfg.alpha_threshold)
            critic_loss = (td + alpha.detach() * penalty).sum()
        else:
            gap = torch.zeros(M, device=dev)
            critic_loss = td.sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        if conservative and cfg.alpha_lr > 0:
            self.alpha_opt.zero_grad(set_to_none=True)
            (-(alpha * penalty.detach()).mean()).backward()
            self.alpha_opt.step()

        # ---- actor (reads the critics just updated)
        mu, log_std = self.actor.distribution(obs)
        a_pi, logp = self.actor.sample_from(mu, log_std)
        temp = self.log_temp.exp()
        if self.num_updates < cfg.bc_steps:  # the warm start: clone the data
            objective = data_log_prob(actions, mu, log_std)  # [B]
        else:
            objective = reduce_ensemble(self.critic(obs, a_pi), cfg.actor_reduction)  # [B]
        actor_loss = (temp.detach() * logp - objective).mean()
        actor_params = list(self.actor.parameters())
        grads = torch.autograd.grad(actor_loss, actor_params)  # no critic gradients computed
        for p, g in zip(actor_params, grads):
            p.grad = g
        self.actor_opt.step()
        if cfg.temp_lr > 0:
            self.temp_opt.zero_grad(set_to_none=True)
            (-(temp * (logp.detach() + self.target_entropy)).mean()).backward()
            self.temp_opt.step()

        # ---- targets
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()), list(self.critic.parameters()), cfg.tau)
        self.num_updates += 1

        with torch.no_grad():
            qd = q_data.detach()
            stats = torch.stack([critic_loss.detach() / M, td.detach().mean(), gap.detach().mean(), qd.mean(),
                                 ensemble_sigma(qd).mean(), actor_loss.detach(), temp.detach(),
                                 alpha.detach()]).tolist()  # one sync
        return dict(zip(("loss", "td_loss", "cql_loss", "q_mean", "sigma", "actor_loss", "temperature",
                         "alpha"), stats))

    # ----------------------------------------------------------------- inference
    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """Actions in env units, ``[B, D] -> [B, A]``: ``tanh(mu)``, or a sample."""
        obs = obs.to(self.device).float()
        a = self.actor.deterministic(obs) if deterministic else self.actor.sample(obs)[0]
        return self.scaler.denormalize(a)

    @torch.no_grad()
    def q_values(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Every member's Q(s, a) for env-unit actions: ``-> [M, B]``."""
        return self.critic(obs.to(self.device), self.scaler.normalize(actions.to(self.device).float()))

    @torch.no_grad()
    def uncertainty(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Per-sample sigma of Q(s, a) over members (population std): ``-> [B]``; 0 for M=1."""
        return ensemble_sigma(self.q_values(obs, actions))

    # ----------------------------------------------------------- checkpointing
    def state_dict(self) -> dict:
        """Networks, targets, optimizers, temperature, alpha and the update count
        (``torch.load(..., weights_only=True)`` reads it)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "log_temp": self.log_temp.detach().clone(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "temp_opt": self.temp_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "num_updates": int(self.num_updates),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        with torch.no_grad():
            self.log_temp.copy_(state["log_temp"])
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.temp_opt.load_state_dict(state["temp_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.num_updates = int(state["num_updates"])

    def save_policy(self) -> dict:
        """What acting needs (actor, action bounds, sizes), for agents saved outside ``uges train``."""
        return {"actor": self.actor.state_dict(), "scaler": self.scaler.state_dict(),
                "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "hidden_sizes": list(self.config.hidden_sizes)}


def policy_from_state(state: dict, device: str = "cpu"):
    """``(actor, scaler)`` rebuilt from :meth:`CQLSACLearner.save_policy`'s dict."""
    actor = TanhGaussianActor(int(state["obs_dim"]), int(state["act_dim"]), state["hidden_sizes"])
    actor.load_state_dict(state["actor"])
    scaler = ActionScaler(np.zeros(int(state["act_dim"])), np.ones(int(state["act_dim"])))
    scaler.load_state_dict(state["scaler"])
    return actor.to(device).eval(), scaler.to(device)
