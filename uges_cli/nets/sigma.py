"""The ensemble's spread, Algorithm 1's sigma, shared by every learner on a Q-ensemble."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["ensemble_sigma"]


def ensemble_sigma(q: Tensor) -> Tensor:
    """Algorithm 1's sigma: population std over members (dim 0), ``[M, ...] -> [...]``.

    Zero for M = 1.
    """
    if q.shape[0] == 1:
        return torch.zeros_like(q[0])
    return q.std(dim=0, correction=0)
