"""Several discrete-CQL training runs as one stacked ensemble: C cells x M members, one pass each.

A *cell* is one training run. Small cells (M = 5 QR-DQN critics, hidden [128, 128],
batch 32) cost more in per-operation overhead than in arithmetic, so training C of
them as one ensemble of C*M members (PureJaxRL's idea: vectorise over runs) does
one forward, one backward and one quantile loss per step for all of them.

What is shared is only the arithmetic. Each cell keeps its own
:class:`~uges_cli.algos.cql.DiscreteCQLLearner` (its critics, target critics,
Adam state, update count), its own batch, CQL weight, discount, target period and
gradient clipping. The stacked weights are concatenated from the cells' own
parameters every step (``torch.cat``; its backward hands each cell exactly its
gradient), each cell's Adam steps its own tensors, and every reduction that a
single run makes over its members or batch is made per cell. Nothing mixes cells:
a cell's numbers do not depend on which cells it was trained with, and a group of
one is the same computation as a group of twenty (``tests/unit/algos/test_cql_group.py``
checks this bit for bit; ``uges train`` trains a single run as a group of one).

On images each cell's CNNs (its M members' convolutions, :mod:`uges_cli.nets.encoders`) run
as the same calls a run alone makes, one cell after another; their features are stacked for the
heads, the loss and the optimizer steps, which are fused as on state vectors. A profile bounds what
that buys (``bench/profile_image_step.py``: the convolutions and matmuls are most of an image step).

UGES's probe runs on the same forward pass: :meth:`DiscreteCQLGroup.forward` on
the cells' *first* batches (a probing sampler's candidate, any other sampler's
batch) gives each probing cell its uncertainty; cells whose sampler then chose
other transitions get a second forward pass of their own, spliced into the first.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor

from uges_cli.algos.cql import DiscreteCQLLearner, member_losses
from uges_cli.algos.qrdqn import (
    gather_action_quantiles,
    gather_actions,
    q_values,
    qr_targets,
)
from uges_cli.nets.stacked import Params, stack_layers
from uges_cli.sampling import Uncertainty

__all__ = ["DiscreteCQLGroup", "MAX_GROUP", "fusable", "fuse_key"]

#: The most cells in one group: no limit but ``uges run --fuse`` (the bigger, the faster, as measured).
MAX_GROUP = None

STATS = ("loss", "td_loss", "cql_loss", "q_mean", "sigma")


def fusable(learner: Any, batch_size: int) -> bool:
    """Whether ``learner`` trains in a group: discrete CQL on state vectors or on images with a CNN
    per member, whose member MLPs take the batched path (below ``CPU_LOOP_MIN_ROWS`` rows, see
    :mod:`uges_cli.nets.ensemble`). A shared image CNN (one for all members) trains alone."""
    if not isinstance(learner, DiscreteCQLLearner):
        return False
    critic = learner.critic
    if critic.encoder is not None and critic.image_encoder != "per_member":
        return False
    return critic.mlp.resolve_impl(batch_size, learner.device) == "batched"


def fuse_key(learner: DiscreteCQLLearner, batch_size: int) -> tuple:
    """What cells of one group must share: the shapes of every stacked tensor and the loss's form
    (on images also the CNNs' path and arithmetic, so that every cell's features are made alike)."""
    c, cfg = learner.critic, learner.config
    cnn = None if c.encoder is None else (c.encoder.resolve_impl(learner.device), str(c.encoder.compute_dtype))
    return (c.obs_shape, c.n_actions, c.n_quantiles, c.n_members, tuple(cfg.hidden_sizes), int(batch_size),
            str(learner.device), cfg.alpha > 0, bool(cfg.double_q), float(cfg.kappa), cnn)


class DiscreteCQLGroup:
    """C discrete-CQL learners of one :func:`fuse_key`, trained with stacked passes.

    Args:
        learners: the cells' learners (each built exactly as a single run builds it).
        batch_size: B, the same in every cell.
    """

    def __init__(self, learners: Sequence[DiscreteCQLLearner], batch_size: int):
        if not learners:
            raise ValueError("a group needs at least one learner")
        keys = {fuse_key(learner, batch_size) for learner in learners}
        if len(keys) != 1 or not all(fusable(learner, batch_size) for learner in learners):
            raise ValueError("the learners of a group must be fusable and share one fuse_key")
        self.learners = list(learners)
        first = self.learners[0]
        self.device = first.device
        self.n_members = first.critic.n_members
        self.n_actions = first.critic.n_actions
        self.n_quantiles = first.critic.n_quantiles
        self.kappa = float(first.config.kappa)
        self.tau_hat = first.tau_hat
        self.conservative = first.config.alpha > 0
        self.double_q = bool(first.config.double_q)
        self._target_stack: Params | None = None
        self._target_of: tuple[int, ...] = ()

    # ----------------------------------------------------------- stacked passes
    @staticmethod
    def _stack(critics: Sequence[torch.nn.Module]) -> Params:
        """Per layer, ``(weight [C*M, in, out], bias [C*M, 1, out])`` of ``critics`` in order."""
        return stack_layers([c.mlp for c in critics])

    def _inputs(self, critics: Sequence[torch.nn.Module], obs: Sequence[Tensor]) -> Tensor:
        """What the member MLPs of ``critics`` read: ``[B, *obs_shape]`` per cell -> ``[C*M, B, D]``."""
        c, m = len(obs), self.n_members
        if critics[0].encoder is not None:
            # Each cell's M CNNs by themselves (the calls a run alone makes), then stacked; a
            # contiguous copy for any C, so that the heads always see the same memory layout.
            return torch.cat([critic.encoder(o.to(self.device)) for critic, o in zip(critics, obs)]).contiguous()
        x = torch.stack([o.to(self.device).float() for o in obs])  # [C, B, D]
        b, d = x.shape[1:]
        # Every member of a cell sees its cell's batch. A contiguous copy for any C, so that
        # the matmuls always see the same memory layout (a view for C = 1 would differ).
        return x.unsqueeze(1).expand(c, m, b, d).contiguous().view(c * m, b, d)

    def _run(self, params: Params, critics: Sequence[torch.nn.Module], obs: Sequence[Tensor]) -> Tensor:
        """The critics of ``len(obs)`` cells: ``[B, *obs_shape]`` each -> ``[C, M, B, A, N]``
        (``params``: their member MLPs stacked)."""
        c, m = len(obs), self.n_members
        x = self._inputs(critics, obs)
        b = x.shape[1]
        last = len(params) - 1
        for i, (w, bias) in enumerate(params):
            x = torch.baddbmm(bias, x, w)  # [C*M, B, out]
            if i < last:
                x = torch.relu_(x)
        return x.view(c, m, b, self.n_actions, self.n_quantiles)

    def forward(self, obs: Sequence[Tensor], cells: Sequence[int] | None = None) -> Tensor:
        """The critics of ``cells`` (default all) on their observations, with autograd:
        ``[B, D]`` per cell -> ``[C', M, B, A, N]``."""
        critics = [self.learners[i].critic for i in (cells if cells is not None else range(len(self.learners)))]
        return self._run(self._stack(critics), critics, obs)

    @torch.no_grad()
    def _target_forward(self, obs: Sequence[Tensor], cells: tuple[int, ...]) -> Tensor:
        # The stacked target weights change only when a cell copies its critics: kept between steps.
        if self._target_stack is None or self._target_of != cells:
            self._target_stack = self._stack([self.learners[i].target for i in cells])
            self._target_of = cells
        return self._run(self._target_stack, [self.learners[i].target for i in cells], obs)

    def first_pass(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]]) -> Tensor:
        """:meth:`forward` of ``cells`` on their batches' observations (the pass UGES's probe reads)."""
        return self.forward([b["obs"] for b in batches], cells)

    @torch.no_grad()
    def uncertainty(self, z: Tensor, batches: Sequence[dict[str, Tensor]]) -> list[Uncertainty]:
        """UGES's probe per cell from a forward pass ``z [C, M, B, A, N]`` at its batch's actions:
        the batch means of sigma and of |ensemble-mean Q(s, a)| (as :func:`uges_cli.algos.probe.make_probe`)."""
        acts = torch.stack([b["actions"].to(self.device, torch.long) for b in batches]).unsqueeze(1)  # [C, 1, B]
        q = gather_actions(q_values(z.detach()), acts).float()  # [C, M, B]
        sigma = self._sigma(q)
        q_abs = q.mean(dim=1).abs().mean(dim=-1)
        return [Uncertainty(sigma=s, q_abs=a) for s, a in torch.stack([sigma, q_abs], dim=1).tolist()]

    def _sigma(self, q: Tensor) -> Tensor:
        """Algorithm 1's sigma per cell, ``q [C, M, B] -> [C]`` (population std over members, batch mean)."""
        if self.n_members == 1:
            return torch.zeros(q.shape[0], dtype=q.dtype, device=q.device)
        return q.std(dim=1, correction=0).mean(dim=-1)

    # ------------------------------------------------------------------ training
    def update(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]],
               first: Tensor | None = None, kept: Sequence[bool] | None = None) -> list[dict[str, float]]:
        """One gradient step of each of ``cells`` on its batch.

        Args:
            cells: which learners train now (ascending; a cell that has finished drops out).
            batches: one batch per cell, as :meth:`DiscreteCQLLearner.update` takes it.
            first: an optional forward pass (:meth:`forward` of these cells, current parameters)
                on observations the cells may train on; ``kept[i]`` says whether cell i's batch
                is exactly those observations (its pass is reused), otherwise it gets its own.

        Returns:
            Per cell, what :meth:`DiscreteCQLLearner.update` returns for it.
        """
        cells = tuple(cells)
        learners = [self.learners[i] for i in cells]
        dev = self.device
        obs = [b["obs"] for b in batches]
        actions = torch.stack([b["actions"].to(dev, torch.long) for b in batches]).unsqueeze(1)  # [C, 1, B]

        rewards = torch.stack([b["rewards"].to(dev) for b in batches]).unsqueeze(1)  # [C, 1, B]
        terminated = torch.stack([b["terminated"].to(dev) for b in batches]).unsqueeze(1)
        discount = torch.stack([b["discount"].to(dev) if b.get("discount") is not None
                                else torch.full_like(b["rewards"], lr.config.gamma, device=dev)
                                for b, lr in zip(batches, learners)]).unsqueeze(1)

        with torch.no_grad():
            next_z = self._target_forward([b["next_obs"] for b in batches], cells)  # [C, M, B, A, N]
            greedy = q_values(self.forward([b["next_obs"] for b in batches], cells)).argmax(-1) \
                if self.double_q else None
            target_z = qr_targets(next_z, rewards, terminated, discount, greedy)  # [C, M, B, N]

        z_all = self._with_own_passes(first, kept, cells, obs)
        td, cql = member_losses(z_all, target_z, actions, self.tau_hat, self.kappa)  # [C, M] each
        alpha = torch.tensor([lr.config.alpha for lr in learners], dtype=td.dtype, device=dev).unsqueeze(1)
        loss = (td + alpha * cql).sum() if self.conservative else td.sum()

        for lr in learners:
            lr.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        synced = False
        for lr in learners:
            if lr.config.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(lr.critic.parameters(), lr.config.max_grad_norm)
            lr.optimizer.step()
            lr.num_updates += 1
            if lr.num_updates % lr.config.target_update_interval == 0:
                lr.sync_target()
                synced = True
        if synced:
            self._target_stack = None

        with torch.no_grad():
            q_data = gather_action_quantiles(z_all.detach(), actions).mean(dim=-1)  # [C, M, B]
            td_m, cql_m = td.detach().mean(dim=-1), cql.detach().mean(dim=-1)  # [C]
            stats = torch.stack([td_m + alpha.squeeze(1) * cql_m, td_m, cql_m,
                                 q_data.reshape(len(cells), -1).mean(dim=-1), self._sigma(q_data)], dim=1)
        return [dict(zip(STATS, row)) for row in stats.tolist()]  # one host sync for the group

    def _with_own_passes(self, first: Tensor | None, kept: Sequence[bool] | None, cells: tuple[int, ...],
                         obs: Sequence[Tensor]) -> Tensor:
        """The forward pass each cell trains on: ``first`` where kept, a pass of its own elsewhere."""
        if first is None:
            return self.forward(obs, cells)
        redo = [i for i, k in enumerate(kept) if not k]
        if not redo:
            return first
        own = self.forward([obs[i] for i in redo], [cells[i] for i in redo])
        if len(redo) == len(cells):
            return own
        where = {i: j for j, i in enumerate(redo)}
        return torch.stack([own[where[i]] if i in where else first[i] for i in range(len(cells))])
