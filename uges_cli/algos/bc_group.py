"""Several behaviour-cloning runs as one stack: C policies in one pass, each cell's own loss and Adam step.

A behaviour-cloning step is one small MLP's forward, backward and Adam step, so its cost is
almost all per-operation overhead; C cells stacked (:mod:`uges_cli.nets.stacked`) pay it
once. Each cell keeps its own :class:`~uges_cli.algos.bc.BehaviourCloning` (policy, Adam
state, learning rate, update count); its loss and fit are computed over its own batch
only, and ``uges train`` trains a run as a group of one, so a run's files do not depend
on which cells it was fused with (``tests/unit/algos/test_bc_group.py``).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor

from uges_cli.algos.bc import BehaviourCloning
from uges_cli.nets.stacked import stack_layers, stacked_mlp

__all__ = ["BCGroup", "MAX_GROUP", "fusable", "fuse_key"]

#: The most cells in one group: no limit but ``uges run --fuse``.
MAX_GROUP = None


def fusable(learner: Any, batch_size: int) -> bool:
    """Whether ``learner`` trains in a group: behaviour cloning (every shape fuses)."""
    return isinstance(learner, BehaviourCloning)


def fuse_key(learner: BehaviourCloning, batch_size: int) -> tuple:
    """What cells of one group must share: the shapes of every stacked tensor and the loss."""
    first, last = learner.policy.layers[0], learner.policy.layers[-1]
    hidden = tuple(lay.out_features for lay in learner.policy.layers[:-1])
    return ("bc", learner.discrete, first.in_features, last.out_features, hidden, int(batch_size), str(learner.device))


class BCGroup:
    """C behaviour-cloning learners of one :func:`fuse_key`, trained with stacked passes.

    Args:
        learners: the cells' learners (each built exactly as a single run builds it).
        batch_size: B, the same in every cell.
    """

    def __init__(self, learners: Sequence[BehaviourCloning], batch_size: int):
        if not learners:
            raise ValueError("a group needs at least one learner")
        if len({fuse_key(learner, batch_size) for learner in learners}) != 1:
            raise ValueError("the learners of a group must share one fuse_key")
        self.learners = list(learners)
        self.discrete = learners[0].discrete
        self.device = learners[0].device

    def first_pass(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]]) -> Tensor:
        """The policies' outputs on the batches, with autograd: ``[C, B, out]`` (logits, or the tanh mean)."""
        obs = torch.stack([b["obs"].to(self.device).float() for b in batches])
        out = stacked_mlp(stack_layers([self.learners[i].policy for i in cells]), obs, 1)[:, 0]
        return out if self.discrete else torch.tanh(out)

    def update(self, cells: Sequence[int], batches: Sequence[dict[str, Tensor]],
               first: Tensor | None = None, kept: Sequence[bool] | None = None) -> list[dict[str, float]]:
        """One :meth:`BehaviourCloning.update` of each of ``cells`` on its batch.

        ``first``: a :meth:`first_pass` of these cells on the batches they train on (the
        samplers of behaviour cloning never probe, so ``kept`` is all true when given).
        """
        cells = tuple(cells)
        learners = [self.learners[i] for i in cells]
        if first is None or not all(kept or ()):
            first = self.first_pass(cells, batches)
        c, b = first.shape[:2]
        actions = torch.stack([bt["actions"].to(self.device) for bt in batches])
        if self.discrete:
            actions = actions.long()
            nll = torch.nn.functional.cross_entropy(first.reshape(c * b, -1), actions.reshape(-1), reduction="none")
            loss = nll.view(c, b).mean(dim=-1)  # [C]
            fit_name, fit = "accuracy", (first.detach().argmax(-1) == actions).float().mean(dim=-1)
        else:
            target = torch.stack([lr.scaler.normalize(a.float()) for lr, a in zip(learners, actions)])
            loss = (first - target).pow(2).reshape(c, -1).mean(dim=-1)
            fit_name, fit = "mse", loss.detach()
        for lr in learners:
            lr.optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        for lr in learners:
            lr.optimizer.step()
            lr.num_updates += 1
        rows = torch.stack([loss.detach(), fit], dim=1).tolist()  # one host sync for the group
        return [{"loss": lv, fit_name: fv, "sigma": 0.0} for lv, fv in rows]
