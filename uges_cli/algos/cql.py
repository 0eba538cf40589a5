"""Discrete CQL on an ensemble of QR-DQN critics (the offline learner of UGES).

The loss of member m on a batch (Kumar et al. 2020, eq. 4, with QR-DQN as the
base learner, as in Tianshou's DiscreteCQLPolicy):

    L_m = QR_huber(Z_m(s, a_data), r + gamma^n (1 - done) Z'_m(s', a*_m))
          + alpha * mean_b [ logsumexp_a Q_m(s_b, a) - Q_m(s_b, a_data) ]

with ``Q = mean over quantiles`` and ``a*_m = argmax_a Q'_m(s', a)`` from member
m's own target network. The optimised loss is ``sum_m L_m``: members share no
parameters, so each member's gradient is exactly that of a single-critic
learner (M=1 and M=10 train each member the same way). Reported losses are
``mean_m L_m``.

With ``alpha = 0`` the learner is plain (ensemble) QR-DQN: the online
sub-optimal agent reuses ``DiscreteCQLLearner`` with ``alpha=0`` and passes
``discount = gamma^n`` (and n-step reward sums) per sample for n-step returns.

Arithmetic (``precision``): on image observations the members' CNNs run in
bfloat16 with ``bf16`` (and with ``auto`` on CPUs with AVX512-BF16/AMX), the
rest (heads, targets, losses, Adam) in float32; state critics are float32.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from uges_cli.algos.qrdqn import (
    gather_action_quantiles,
    gather_actions,
    q_values,
    qr_targets,
    quantile_huber_loss,
    quantile_midpoints,
)
from uges_cli.nets.ensemble import EnsembleQuantileCritic
from uges_cli.nets.kernels.precision import PRECISIONS, resolve_compute_dtype
from uges_cli.nets.sigma import ensemble_sigma

__all__ = ["discrete_cql_penalty", "member_losses", "ensemble_sigma", "DiscreteCQLConfig", "DiscreteCQLLearner"]


def discrete_cql_penalty(q_all: Tensor, actions: Tensor, *, reduction: str = "mean") -> Tensor:
    """CQL(H) regulariser for discrete actions: ``logsumexp_a Q(s, a) - Q(s, a_data)``.

    Args:
        q_all: ``[..., B, A]`` Q values of every action (leading dims: ensemble members).
        actions: int64 ``[B]`` (or ``[..., B]``) dataset actions.
        reduction: ``"mean"``: scalar, the mean over members of each member's batch
            mean (equal to the mean over everything); ``"member"``: ``[...]``, each
            member's batch mean (sum these to train members independently);
            ``"none"``: ``[..., B]``.
    """
    per_sample = torch.logsumexp(q_all, dim=-1) - gather_actions(q_all, actions)  # [..., B]
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "member":
        return per_sample.mean(dim=-1)
    if reduction == "none":
        return per_sample
    raise ValueError(f"reduction must be 'mean', 'member' or 'none', got {reduction!r}")


def member_losses(z_all: Tensor, target_z: Tensor, actions: Tensor, tau_hat: Tensor,
                  kappa: float) -> tuple[Tensor, Tensor]:
    """Each member's TD loss and CQL penalty, both batch means (train members by summing them).

    Args:
        z_all: ``[..., B, A, N]`` quantiles of every action (leading dims: members, or cells x members).
        target_z: ``[..., B, N]`` target quantiles.
        actions: int64 dataset actions, ``[B]`` or broadcastable to ``[..., B]``.
        tau_hat: ``[N]`` quantile fractions; kappa: the Huber threshold.

    Returns:
        ``td [...]`` (quantile Huber loss) and ``cql [...]`` (``logsumexp_a Q - Q(s, a_data)``).
    """
    z_data = gather_action_quantiles(z_all, actions)  # [..., B, N]
    td = quantile_huber_loss(z_data, target_z, tau_hat, kappa, reduction="none").mean(dim=-1)
    return td, discrete_cql_penalty(q_values(z_all), actions, reduction="member")


@dataclass
class DiscreteCQLConfig:
    """Options of ``DiscreteCQLLearner``. Defaults: the paper's Monolith setup.

    The paper gives M=10, critic lr 1e-4, batch 32, gamma 0.99, QR-DQN; with 200
    quantiles these are exactly Tianshou's ``examples/offline/atari_cql.py``
    defaults, whose target update every 500 steps is taken here too; the CQL
    weight is d3rlpy's (``alpha``).
    """

    n_critics: int = 10
    """M, the ensemble size (1 is a single critic; sigma is then 0)."""
    n_quantiles: int = 200
    """N quantiles per action (1 = plain mean-Q regression with a Huber loss)."""
    lr: float = 1e-4
    """Adam learning rate of the critics (paper, Monolith)."""
    adam_eps: float = 1e-8
    """Adam epsilon (torch's and Tianshou's default; Dabney et al. used 0.01/32)."""
    gamma: float = 0.99
    """Discount used when a batch has no per-sample ``discount``."""
    alpha: float = 4.0
    """CQL conservative weight: d3rlpy's Atari QR reproduction setting, and what
    ``uges train`` uses (Tianshou's atari_cql example: min_q_weight 10; d3rlpy's
    default: 1.0). 0 = plain QR-DQN."""
    target_update_interval: int = 500
    """Copy the critics into the target critics every this many updates (Tianshou
    atari_cql: 500; d3rlpy: 8000; the OffWorld authors' online QR-DQN: 200)."""
    kappa: float = 1.0
    """Huber threshold of the quantile loss."""
    double_q: bool = False
    """Greedy next action from the online critics (double DQN, as Tianshou's QRDQN
    does) instead of the target critics (QR-DQN paper, d3rlpy). Costs one more
    forward pass."""
    max_grad_norm: float | None = None
    """Clip the global gradient norm of all critics (None: no clipping)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP widths (for images: of the head after the CNN; OffWorld authors: (64,))."""
    image_encoder: str = "per_member"
    """Images only: ``per_member`` (M independent CNNs) or ``shared`` (one CNN, M heads)."""
    impl: str = "auto"
    """How member MLPs are computed: ``auto``, ``batched`` or ``loop`` (same numbers)."""
    precision: str = "auto"
    """``auto`` | ``fp32`` | ``bf16``: arithmetic of the CNN on image observations (heads,
    targets and losses stay float32; state critics are float32 always). ``auto``: bf16 on
    CPUs with AVX512-BF16/AMX, float32 elsewhere."""
    seed: int = 0
    """Seed of the critics' initialisation."""
    device: str = "cpu"
    """Torch device of the networks."""

    def __post_init__(self) -> None:
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        if self.n_critics < 1 or self.n_quantiles < 1:
            raise ValueError("n_critics and n_quantiles must be >= 1")
        if self.target_update_interval < 1:
            raise ValueError("target_update_interval must be >= 1")
        if self.alpha < 0:
            raise ValueError("alpha must be >= 0")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")


class DiscreteCQLLearner:
    """Discrete CQL (QR-DQN base) over an ensemble of M critics, with target copies.

    Owns ``critic`` (an ``EnsembleQuantileCritic``), ``target`` (its copy, updated
    every ``target_update_interval`` updates), one Adam optimizer over all members
    and the update counter. ``alpha = 0`` makes it plain ensemble QR-DQN, which
    the online sub-optimal agent uses with per-sample n-step ``discount``.

    Args:
        obs_shape: ``(D,)`` states or ``(C, H, W)`` uint8 images.
        n_actions: A.
        config: options; see ``DiscreteCQLConfig``.
    """

    def __init__(self, obs_shape: Sequence[int], n_actions: int,
                 config: DiscreteCQLConfig | None = None):
        self.config = config = config or DiscreteCQLConfig()
        self.device = torch.device(config.device)
        gen = torch.Generator().manual_seed(config.seed)
        self.critic = EnsembleQuantileCritic(
            obs_shape, n_actions, n_quantiles=config.n_quantiles, n_members=config.n_critics,
            hidden_sizes=config.hidden_sizes, impl=config.impl,
            image_encoder=config.image_encoder, generator=gen,
            compute_dtype=resolve_compute_dtype(config.precision, self.device)).to(self.device)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        # fused Adam: one kernel over each parameter instead of ~10 passes (an order of
        # magnitude less optimizer time than the for-loop form at M=10). The ensemble is
        # only 2 tensors per layer, so this is the whole optimizer cost. Same update rule.
        self.optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.lr,
                                          eps=config.adam_eps,
                                          fused=self.device.type in ("cpu", "cuda"))
        self.tau_hat = quantile_midpoints(config.n_quantiles, device=self.device)
        self.num_updates = 0
        # (obs, forward pass with its graph, parameter versions) of the last probe_q_values
        self._probed: tuple[Tensor, Tensor, tuple[int, ...]] | None = None

    # ------------------------------------------------------------------ training
    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One gradient step on all members.

        Args:
            batch: ``obs [B, *obs_shape]``, ``actions`` int64 ``[B]``, ``rewards [B]``,
                ``next_obs [B, *obs_shape]``, ``terminated`` float ``[B]``, optional
                ``discount [B]`` (per-sample gamma^n; default ``config.gamma``).

        Returns:
            ``loss`` (td_loss + alpha * cql_loss), ``td_loss``, ``cql_loss`` (each the
            mean over members), ``q_mean`` (mean Q(s, a_data) over members and batch)
            and ``sigma`` (Algorithm 1: population std over members of Q(s, a_data),
            averaged over the batch; 0.0 for M=1), all from this step's forward pass.
        """
        cfg = self.config
        dev = self.device
        obs = batch["obs"].to(dev)
        actions = batch["actions"].to(dev, torch.long)
        rewards = batch["rewards"].to(dev)
        next_obs = batch["next_obs"].to(dev)
        terminated = batch["terminated"].to(dev)
        discount = batch.get("discount")
        discount = cfg.gamma if discount is None else discount.to(dev)

        with torch.no_grad():
            next_z = self.target(next_obs)  # [M, B, A, N]
            greedy = self.critic.q_values(next_obs).argmax(-1) if cfg.double_q else None
            target_z = qr_targets(next_z, rewards, terminated, discount, greedy)  # [M, B, N]

        z_all = self._take_probed(obs)
        if z_all is None:
            z_all = self.critic(obs)  # [M, B, A, N]
        td, cql = member_losses(z_all, target_z, actions, self.tau_hat, cfg.kappa)  # [M] each
        # (with alpha = 0 the penalty is still reported, not trained on)
        loss = (td + cfg.alpha * cql).sum() if cfg.alpha > 0 else td.sum()

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.num_updates += 1
        if self.num_updates % cfg.target_update_interval == 0:
            self.sync_target()

        with torch.no_grad():
            q_data = gather_action_quantiles(z_all.detach(), actions).mean(dim=-1)  # [M, B]
            td_m, cql_m = td.detach().mean(), cql.detach().mean()
            stats = torch.stack([td_m + cfg.alpha * cql_m, td_m, cql_m, q_data.mean(),
                                 ensemble_sigma(q_data).mean()]).tolist()  # one sync
        return dict(zip(("loss", "td_loss", "cql_loss", "q_mean", "sigma"), stats))

    @torch.no_grad()
    def sync_target(self) -> None:
        """Hard copy of the critics' parameters into the target critics."""
        for t, p in zip(self.target.parameters(), self.critic.parameters()):
            t.copy_(p)

    # ----------------------------------------------------------------- inference
    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        """Greedy actions on the ensemble-mean Q: ``[B, *obs_shape] -> int64 [B]``."""
        return self.critic.q_values(obs.to(self.device)).mean(dim=0).argmax(dim=-1)

    @torch.no_grad()
    def q_values(self, obs: Tensor) -> Tensor:
        """Every member's Q: ``[B, *obs_shape] -> [M, B, A]``."""
        return self.critic.q_values(obs.to(self.device))

    def probe_q_values(self, obs: Tensor) -> Tensor:
        """``q_values(obs)`` for UGES's probe of a candidate batch: ``[B, *obs_shape] -> [M, B, A]``.

        The forward pass is kept, with its autograd graph, and ``update`` uses it
        instead of its own when it trains on exactly these observations with the
        parameters unchanged (the candidate became the batch): the probe then
        costs no extra forward pass, which on images is most of a step. The
        numbers are the same either way; it is the same computation, done once.
        """
        obs = obs.to(self.device)
        with torch.enable_grad():
            z_all = self.critic(obs)  # [M, B, A, N]
        self._probed = (obs, z_all, self._param_versions())
        return q_values(z_all.detach())

    def _param_versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self.critic.parameters())

    def _take_probed(self, obs: Tensor) -> Tensor | None:
        """The probe's forward pass if it was made on bit-identical ``obs`` with the current
        parameters, else None; either way it is dropped."""
        probed, self._probed = self._probed, None
        if probed is None:
            return None
        seen, z_all, versions = probed
        same_obs = (seen.dtype == obs.dtype and seen.shape == obs.shape and torch.equal(seen, obs)
                    and (not seen.is_floating_point()
                         or torch.equal(torch.signbit(seen), torch.signbit(obs))))  # -0.0 != 0.0
        return z_all if same_obs and versions == self._param_versions() else None

    @torch.no_grad()
    def uncertainty(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Per-sample sigma of Q(s, a) over members (population std): ``-> [B]``; 0 for M=1."""
        q = gather_actions(self.critic.q_values(obs.to(self.device)),
                           actions.to(self.device, torch.long))  # [M, B]
        return ensemble_sigma(q)

    # ----------------------------------------------------------- checkpointing
    def state_dict(self) -> dict:
        """Critics, target critics, optimizer and update count; tensors, numbers and
        plain containers only, so ``torch.load(..., weights_only=True)`` reads it."""
        return {
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "num_updates": int(self.num_updates),
        }

    def load_state_dict(self, state: dict) -> None:
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
