"""Several runs' MLPs as one stack: the parameters of C ensembles of M members in one batched pass.

The fused groups (:mod:`uges_cli.algos.cql_sac_group`, :mod:`uges_cli.algos.bc_group`)
concatenate the cells' own parameters every step (``torch.cat``, whose backward hands
each cell exactly its gradient) and run them here. Every operation treats the
``C * M`` members alike and the same whatever C is, so that a cell's numbers do not
depend on which cells it was stacked with.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["Params", "stack_layers", "stacked_mlp"]

#: Per layer, ``(weight [C*M, in, out], bias [C*M, 1, out])``.
Params = list[tuple[Tensor, Tensor]]


def stack_layers(mlps: Sequence[torch.nn.Module]) -> Params:
    """The layers of the ensembles ``mlps`` (:class:`~uges_cli.nets.ensemble.VectorizedMLP`), stacked in order."""
    return [(torch.cat([lay.weight for lay in per_cell]), torch.cat([lay.bias for lay in per_cell]))
            for per_cell in zip(*(m.layers for m in mlps))]


def stacked_mlp(params: Params, x: Tensor, members: int, low: torch.dtype | None = None) -> Tensor:
    """``x [C, R, in]`` (the same rows for each of a cell's ``members``) -> ``[C, members, R, out]``.

    ReLU between layers, none after the last. ``low``: the hidden layers in that dtype, the
    last layer in float32 (as ``VectorizedMLP.forward``).
    """
    c, r, d = x.shape
    # A contiguous copy for any C, so that the matmuls always see one memory layout.
    x = x.unsqueeze(1).expand(c, members, r, d).contiguous().view(c * members, r, d)
    if low is not None:
        x = x.to(low)
    last = len(params) - 1
    for i, (w, bias) in enumerate(params):
        if i == last and w.shape[-1] == 1:
            # A Q head: a dot product per row, several times faster than a batched matmul
            # with one output column (which CPU BLAS computes as a slow general case).
            x = torch.linalg.vecdot(x.float(), w.transpose(1, 2)).unsqueeze(-1) + bias
        elif i == last:
            x = torch.baddbmm(bias, x.float(), w)
        else:
            if low is not None:
                w, bias = w.to(low), bias.to(low)
            x = torch.relu_(torch.baddbmm(bias, x, w))
    return x.view(c, members, r, -1)
