"""Several CQL-SAC training runs as one stacked ensemble: C cells x M critics and C actors, one pass each.

The continuous counterpart of :mod:`uges_cli.algos.cql_group`. At CPU scale
(M = 5 critics [128, 128], batch 128, 4 sampled actions) a CQL-SAC step is
about a dozen small matmuls and a hundred elementwise kernels; training C runs
as one ensemble does each of them once for all C.

What is shared is only the arithmetic. Each cell keeps its own
:class:`~uges_cli.algos.cql_sac.CQLSACLearner`: its actor, critics, Polyak targets,
its four Adam optimizers (actor, critics, temperature, CQL's alpha), its update
count, and its own torch generator for the policy samples and uniform actions,
drawn in the order a run alone draws them. The stacked weights are concatenated
from the cells' own parameters (``torch.cat``; its backward hands each cell exactly
its gradient); every loss, reduction and optimizer step that a run makes over its
members or batch is made per cell, in the order :meth:`CQLSACLearner.update` makes
it. ``uges train`` trains a fusable run as a group of one, so a run's files do not
depend on which cells it was fused with (``tests/unit/algos/test_cql_sac_group.py``).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import torch
from torch import Tensor

from uges_cli.algos.cql_sac import CQLSACLearner
from uges_cli.nets.continuous import LOG_STD_MAX, LOG_STD_MIN, data_log_prob, squashed_log_prob
from uges_cli.nets.stacked import Params, stack_layers, stacked_mlp
from uges_cli.sampling import Uncertainty

__all__ = ["CQLSACGroup", "MAX_GROUP", "fusable", "fuse_key"]

#: The most cells in one group. A CQL-SAC step is mostly arithmetic and memory traffic: past this
#: size the stacked activations outgrow the caches and a cell trains slower than in a smaller group
#: (measured side by side: bench/bench_fused.py --algo cql-sac).
MAX_GROUP = 4

STATS = ("loss", "td_loss", "cql_loss", "q_mean", "sigma", "actor_loss", "temperature", "alpha")


def fusable(learner: Any, batch_size: int) -> bool:
    """Whether ``learner`` trains in a group: CQL-SAC whose critic passes (``B`` data rows and
    ``3 n B`` sampled-action rows per member) all take the batched path, not the per-member
    loop or the chunked kernel (:mod:`uges_cli.nets.ensemble`, :mod:`uges_cli.nets.kernels.chunked`)."""
    if not isinstance(learner, CQLSACLearner):
        return False
    rows = 3 * learner.config.n_action_samples * int(batch_size)
    mlp = learner.critic.mlp
    return (mlp.resolve_impl(int(batch_size), learner.device) == "batched"
            and mlp.resolve_impl(rows, learner.device) == "batched" and not learner.uses_chunked_pass(rows))


def fuse_key(learner: CQLSACLearner, batch_size: int) -> tuple:
    """What cells of one group must share: the shapes of every stacked tensor and the losses' form."""
    cfg = learner.config
    return ("cql-sac", learner.obs_dim, learner.act_dim, cfg.n_critics, cfg.hidden_sizes, int(batch_size),
            cfg.n_action_samples, str(learner.device), str(learner.compute_dtype), cfg.conservative_weight > 0,
            cfg.soft_q_backup, cfg.target_reduction, cfg.actor_reduction)


class CQLSACGroup:
    """C CQL-SAC learners of one :func:`fuse_key`, trained with stacked passes.

    Args:
        learners: the cells' learners (each built exactly as a single run builds it).
        batch_size: B, the same in every cell.
        generators: per cell, the torch generator its random draws come from.
    """

    def __init__(self, learners: Sequence[CQLSACLearner], batch_size: int, generators: Sequence[torch.Generator]):
        if not learners:
            raise ValueError("a group needs at least one learner")
        keys = {fuse_key(learner, batch_size) for learner in learners}
        if len(keys) != 1 or not all(fusable(learner, batch_size) for learner in learners):
            raise ValueError("the learners of a group must be fusable and share one fuse_key")
        if len(generators) != len(learners):
            raise ValueError("a group needs one generator per learner")
        self.learners = list(learners)
        self.generators = list(generators)
        first = self.learners[0]
        cfg = first.config
        self.device = first.device
        self.n_members = cfg.n_critics
        self.n_samples = cfg.n_action_samples
        self.act_dim = first.act_dim
        self.low = first.compute_dtype if first.compute_dtype != torch.float32 else None
        self.conservative = cfg.conservative_weight > 0
        self.soft_q_backup = cfg.soft_q_backup
        self.member_targets = cfg.target_reduction == "member"
        self.actor_min = cfg.actor_reduction == "min"

    # ----------------------------------------------------------- stacked passes
    def _critics(self, params: Params, obs: Tensor, actions: Tensor, low: torch.dtype | None = None) -> Tensor:
        """Every cell's critics: ``obs [C, R, D]``, ``actions [C, R, A]`` -> ``[C, M, R]``."""
        return stacked_mlp(params, torch.cat([obs, actions], dim=-1), self.n_members, low)[..., 0]

    def _actors(self, params: Params, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Every cell's ``(mu, log_std)``, each ``[C, B, A]``, as ``TanhGaussianActor.distribution``."""
        mu, log_std = stacked_mlp(params, obs, 1)[:, 0].split(self.act_dim, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _normal(self, cells: Sequence[int], shape: tuple[int, ...]) -> Tensor:
        """Per cell, standard normal draws of ``shape`` from its own generator: ``[C, *shape]``."""
        return torch.stack([torch.randn(shape, generator=self.generators[i], device=self.device) for i in cells])

    def _sample(self, cells: Sequence[int], mu: Tensor, log_std: Tensor, n: int | None = None) -> tuple[Tensor, Tensor]:
        """``TanhGaussianActor.sample_from`` per cell: ``[C, B, A]`` -> ``([C, (n,) B, A], [C, (n,) B])``."""
        shape = tuple(mu.shape[1:]) if n is None else (n, *mu.shape[1:])
        if n is not None:
            mu, log_std = mu.unsqueeze(1), log_std.unsqueeze(1)
        u = mu + log_std.exp() * self._normal(cells, shape)
        return torch.tanh(u), squashed_log_prob(u, mu, log_std)

    def first_pass(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]]) -> Tensor:
        """Q of the batches' own (s, a) under the critics of ``cells``, with autograd: ``[C, M, B]``.

        The update's ``Q(s, a_data)`` when a cell trains on this batch; UGES's probe reads it too.
        """
        obs, actions = self._inputs(cells, batches)
        return self._critics(stack_layers([self.learners[i].critic.mlp for i in cells]), obs, actions)

    @torch.no_grad()
    def uncertainty(self, q: Tensor, batches: Sequence[dict[str, Tensor]]) -> list[Uncertainty]:
        """UGES's probe per cell from :meth:`first_pass` ``[C, M, B]`` (as :func:`uges_cli.algos.probe.make_probe`)."""
        q = q.detach().float()
        sigma = q.std(dim=1, correction=0).mean(dim=-1) if self.n_members > 1 else torch.zeros(q.shape[0])
        q_abs = q.mean(dim=1).abs().mean(dim=-1)
        return [Uncertainty(sigma=s, q_abs=a) for s, a in torch.stack([sigma, q_abs], dim=1).tolist()]

    def _inputs(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]]) -> tuple[Tensor, Tensor]:
        """``obs [C, B, D]`` and normalised ``actions [C, B, A]``."""
        dev = self.device
        obs = torch.stack([b["obs"].to(dev).float() for b in batches])
        actions = torch.stack([self.learners[i].scaler.normalize(b["actions"].to(dev).float())
                               for i, b in zip(cells, batches)])
        return obs, actions

    # ------------------------------------------------------------------ training
    def update(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]],
               first: Tensor | None = None, kept: Sequence[bool] | None = None) -> list[dict[str, float]]:
        """One :meth:`CQLSACLearner.update` of each of ``cells`` on its batch.

        Args:
            cells: which learners train now (ascending; a cell that has finished drops out).
            batches: one batch per cell, as :meth:`CQLSACLearner.update` takes it.
            first: an optional :meth:`first_pass` of these cells (current parameters); ``kept[i]``
                says whether cell i's batch is the one it was made on (then it is reused).

        Returns:
            Per cell, what :meth:`CQLSACLearner.update` returns for it.
        """
        cells = tuple(cells)
        learners = [self.learners[i] for i in cells]
        dev, n, m = self.device, self.n_samples, self.n_members
        obs, actions = self._inputs(cells, batches)
        rewards = torch.stack([b["rewards"].to(dev).float() for b in batches])  # [C, B]
        next_obs = torch.stack([b["next_obs"].to(dev).float() for b in batches])
        terminated = torch.stack([b["terminated"].to(dev).float() for b in batches])
        discount = torch.stack([b["discount"].to(dev).float() if b.get("discount") is not None
                                else torch.full_like(b["rewards"], lr.config.gamma, device=dev, dtype=torch.float32)
                                for b, lr in zip(batches, learners)])
        c, b_rows = obs.shape[:2]
        per_cell = lambda values: torch.tensor(values, dtype=torch.float32, device=dev)  # noqa: E731

        actor_params = stack_layers([lr.actor.mlp for lr in learners])
        critic_params = stack_layers([lr.critic.mlp for lr in learners])

        # ---- critic
        with torch.no_grad():
            mu_tp1, log_std_tp1 = self._actors(actor_params, next_obs)
            y = self._targets(cells, learners, next_obs, rewards, terminated, discount, mu_tp1, log_std_tp1)
        q_data = self._with_own_passes(first, kept, cells, obs, actions, critic_params)  # [C, M, B]
        td = (q_data - (y if self.member_targets else y.unsqueeze(1))).pow(2).mean(dim=-1)  # [C, M]
        alpha = torch.stack([lr.log_alpha for lr in learners]).exp().clamp(0.0, 1e6)  # [C]
        if self.conservative:
            with torch.no_grad():  # the samples are data for the critic, as in d3rlpy
                mu_t, log_std_t = self._actors(actor_params, obs)
                pi_t, logp_t = self._sample(cells, mu_t, log_std_t, n)  # [C, n, B, A], [C, n, B]
                pi_tp1, logp_tp1 = self._sample(cells, mu_tp1, log_std_tp1, n)
                rand = torch.stack([torch.empty(n, b_rows, self.act_dim, device=dev).uniform_(
                    -1.0, 1.0, generator=self.generators[i]) for i in cells])
                sampled = torch.cat([pi_t, pi_tp1, rand], dim=1).view(c, 3 * n * b_rows, self.act_dim)
            q_s = self._critics(critic_params, obs.repeat(1, 3 * n, 1), sampled, self.low).view(c, m, 3 * n, b_rows)
            log_uniform = self.act_dim * math.log(0.5)
            stacked = torch.cat([q_s[:, :, :n] - logp_t.unsqueeze(1), q_s[:, :, n:2 * n] - logp_tp1.unsqueeze(1),
                                 q_s[:, :, 2 * n:] - log_uniform], dim=2)  # [C, M, 3n, B]
            gap = (torch.logsumexp(stacked, dim=2) - q_data).mean(dim=-1)  # [C, M]
            weight = per_cell([lr.config.conservative_weight for lr in learners]).unsqueeze(1)
            threshold = per_cell([lr.config.alpha_threshold for lr in learners]).unsqueeze(1)
            penalty = weight * (gap - threshold)
            critic_loss = (td + alpha.detach().unsqueeze(1) * penalty).sum(dim=1)  # [C]
        else:
            gap = torch.zeros(c, m, device=dev)
            critic_loss = td.sum(dim=1)
        for lr in learners:
            lr.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        for lr in learners:
            lr.critic_opt.step()
        if self.conservative:
            tuned = [j for j, lr in enumerate(learners) if lr.config.alpha_lr > 0]
            if tuned:
                for j in tuned:
                    learners[j].alpha_opt.zero_grad(set_to_none=True)
                (-(alpha.unsqueeze(1) * penalty.detach()).mean(dim=1)[tuned]).sum().backward()
                for j in tuned:
                    learners[j].alpha_opt.step()

        # ---- actor (reads the critics just updated)
        mu, log_std = self._actors(actor_params, obs)
        a_pi, logp = self._sample(cells, mu, log_std)  # [C, B, A], [C, B]
        temp = torch.stack([lr.log_temp for lr in learners]).exp()  # [C]
        actor_loss = (temp.detach().unsqueeze(1) * logp - self._actor_objective(learners, obs, actions, a_pi, mu,
                                                                                log_std)).mean(dim=-1)  # [C]
        leaves = [list(lr.actor.parameters()) for lr in learners]
        grads = torch.autograd.grad(actor_loss.sum(), [p for ps in leaves for p in ps])  # no critic gradients
        flat = iter(grads)
        for lr, ps in zip(learners, leaves):
            for p in ps:
                p.grad = next(flat)
            lr.actor_opt.step()
        tuned = [j for j, lr in enumerate(learners) if lr.config.temp_lr > 0]
        if tuned:
            for j in tuned:
                learners[j].temp_opt.zero_grad(set_to_none=True)
            entropy = per_cell([lr.target_entropy for lr in learners]).unsqueeze(1)
            (-(temp.unsqueeze(1) * (logp.detach() + entropy)).mean(dim=-1)[tuned]).sum().backward()
            for j in tuned:
                learners[j].temp_opt.step()

        # ---- targets
        with torch.no_grad():
            for lr in learners:
                torch._foreach_lerp_(list(lr.target.parameters()), list(lr.critic.parameters()), lr.config.tau)
                lr.num_updates += 1
            qd = q_data.detach()
            sigma = qd.std(dim=1, correction=0).mean(dim=-1) if m > 1 else torch.zeros(c, device=dev)
            stats = torch.stack([critic_loss.detach() / m, td.detach().mean(dim=-1), gap.detach().mean(dim=-1),
                                 qd.reshape(c, -1).mean(dim=-1), sigma, actor_loss.detach(), temp.detach(),
                                 alpha.detach()], dim=1)
        return [dict(zip(STATS, row)) for row in stats.tolist()]  # one host sync for the group

    def _actor_objective(self, learners: list[CQLSACLearner], obs: Tensor, actions: Tensor, a_pi: Tensor,
                         mu: Tensor, log_std: Tensor) -> Tensor:
        """What each cell's actor maximises, ``[C, B]``: the critics' ``Q(s, a_pi)`` reduced over
        members, or, for a cell still in its warm start (``bc_steps``), ``log pi(a_data|s)``."""
        cloning = [lr.num_updates < lr.config.bc_steps for lr in learners]
        if all(cloning):
            return data_log_prob(actions, mu, log_std)
        q_pi = self._critics(stack_layers([lr.critic.mlp for lr in learners]), obs, a_pi)  # [C, M, B]
        q_pi = q_pi.min(dim=1).values if self.actor_min else q_pi.mean(dim=1)
        if not any(cloning):
            return q_pi
        # torch.where hands each branch exactly its own gradient (zero to the other), so a cell's
        # actor gets the gradient it gets alone
        mask = torch.tensor(cloning, device=self.device).unsqueeze(1)
        return torch.where(mask, data_log_prob(actions, mu, log_std), q_pi)

    def _targets(self, cells: tuple[int, ...], learners: list[CQLSACLearner], next_obs: Tensor, rewards: Tensor,
                 terminated: Tensor, discount: Tensor, mu_tp1: Tensor, log_std_tp1: Tensor) -> Tensor:
        """TD targets, ``[C, B]`` (one per cell for all its members) or ``[C, M, B]`` (``member``)."""
        if self.soft_q_backup:
            a_next, logp_next = self._sample(cells, mu_tp1, log_std_tp1)
        else:
            a_next, logp_next = torch.tanh(mu_tp1), None
        q_next = self._critics(stack_layers([lr.target.mlp for lr in learners]), next_obs, a_next)  # [C, M, B]
        if not self.member_targets:
            q_next = q_next.min(dim=1).values
        if logp_next is not None:
            entropy = torch.stack([lr.log_temp for lr in learners]).exp().unsqueeze(1) * logp_next  # [C, B]
            q_next = q_next - (entropy.unsqueeze(1) if self.member_targets else entropy)
        if self.member_targets:
            return rewards.unsqueeze(1) + (discount * (1.0 - terminated)).unsqueeze(1) * q_next
        return rewards + discount * (1.0 - terminated) * q_next

    def _with_own_passes(self, first: Tensor | None, kept: Sequence[bool] | None, cells: tuple[int, ...],
                         obs: Tensor, actions: Tensor, critic_params: Params) -> Tensor:
        """``Q(s, a_data)`` each cell trains on: ``first`` where kept, a pass of its own elsewhere."""
        if first is None:
            return self._critics(critic_params, obs, actions)
        redo = [i for i, k in enumerate(kept) if not k]
        if not redo:
            return first
        own = self._critics(stack_layers([self.learners[cells[i]].critic.mlp for i in redo]), obs[redo], actions[redo])
        if len(redo) == len(cells):
            return own
        where = {i: j for j, i in enumerate(redo)}
        return torch.stack([own[where[i]] if i in where else first[i] for i in range(len(cells))])
