"""Networks for continuous actions: a tanh-Gaussian actor and an ensemble of Q(s, a) critics.

Both work in *normalised* action units, ``[-1, 1]^A``; :class:`ActionScaler`
maps to and from the env's ``Box`` bounds, so a learner never sees raw bounds
and CQL's uniform action samples are uniform over the env's action box.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from uges_cli.nets.ensemble import VectorizedMLP

__all__ = ["ActionScaler", "TanhGaussianActor", "EnsembleContinuousCritic", "softplus", "squashed_log_prob"]

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # d3rlpy's and SAC's clamp of the actor's log std
_LOG2 = math.log(2.0)


class ActionScaler(nn.Module):
    """Affine map between env action units ``[low, high]`` and normalised ``[-1, 1]``."""

    def __init__(self, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray):
        super().__init__()
        low_t = torch.as_tensor(np.asarray(low, dtype=np.float32))
        high_t = torch.as_tensor(np.asarray(high, dtype=np.float32))
        if low_t.shape != high_t.shape or low_t.dim() != 1:
            raise ValueError("low and high must be 1-D and of the same shape")
        if not (torch.isfinite(low_t).all() and torch.isfinite(high_t).all() and (high_t > low_t).all()):
            raise ValueError("action bounds must be finite with high > low")
        self.register_buffer("center", (high_t + low_t) / 2)
        self.register_buffer("half_range", (high_t - low_t) / 2)

    def normalize(self, action: Tensor) -> Tensor:
        return (action - self.center) / self.half_range

    def denormalize(self, action: Tensor) -> Tensor:
        return action * self.half_range + self.center


def squashed_log_prob(u: Tensor, mu: Tensor, log_std: Tensor) -> Tensor:
    """log pi(tanh(u)) of a tanh-squashed diagonal Gaussian, summed over the last dim.

    Uses ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``, which stays finite
    where ``1 - tanh(u)^2`` rounds to 0.
    """
    z = (u - mu) / log_std.exp()
    gauss = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    jac = 2.0 * (_LOG2 - u - softplus(-2.0 * u))
    return (gauss - jac).sum(dim=-1)


#: How far inside ``(-1, 1)`` a dataset action is clamped before ``atanh``, so that an action on
#: the bound (an agent's saturated output) keeps a finite pre-tanh value and log-likelihood.
ACTION_EDGE = 1.0 - 1e-6


def data_log_prob(actions: Tensor, mu: Tensor, log_std: Tensor) -> Tensor:
    """log pi(a) of given squashed actions ``a`` in ``[-1, 1]^A`` (a dataset's, normalised) under
    the tanh-squashed Gaussian ``(mu, log_std)``, summed over the last dim."""
    a = actions.clamp(-ACTION_EDGE, ACTION_EDGE)
    # atanh as two log1p: torch.atanh, like softplus below, rounds a tensor's SIMD tail differently
    u = 0.5 * (torch.log1p(a) - torch.log1p(-a))
    return squashed_log_prob(u, mu, log_std)


def softplus(x: Tensor) -> Tensor:
    """``log(1 + e^x)`` as ``max(x, 0) + log1p(e^-|x|)``, element by element the same whatever the tensor's size.

    ``nn.functional.softplus`` computes the elements past the last full SIMD block with
    scalar code that rounds differently, so an element's value would depend on how many
    others share its tensor; cells trained as one stack (:mod:`uges_cli.algos.cql_sac_group`)
    must not depend on how many cells were stacked.
    """
    return torch.relu(x) + torch.log1p(torch.exp(-x.abs()))


class TanhGaussianActor(nn.Module):
    """SAC's actor: state -> tanh-squashed diagonal Gaussian over ``[-1, 1]^A``.

    Args:
        obs_dim, act_dim: sizes.
        hidden_sizes: MLP widths (ReLU).
        generator: random generator for the init.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        # One "member": the same layer code (and init rule) as the critics.
        self.mlp = VectorizedMLP(1, obs_dim, hidden_sizes, 2 * act_dim, impl="batched", generator=generator)
        self.act_dim = act_dim

    def distribution(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """``(mu, log_std)``, each ``[B, A]``, of the pre-tanh Gaussian."""
        out = self.mlp(obs.float())[0]
        mu, log_std = out.split(self.act_dim, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: Tensor, n: int | None = None) -> tuple[Tensor, Tensor]:
        """Reparameterised samples and their log-probabilities.

        Returns ``(actions [B, A], log_prob [B])``, or with ``n``:
        ``(actions [n, B, A], log_prob [n, B])`` from one forward pass.
        """
        mu, log_std = self.distribution(obs)
        return self.sample_from(mu, log_std, n)

    @staticmethod
    def sample_from(mu: Tensor, log_std: Tensor, n: int | None = None) -> tuple[Tensor, Tensor]:
        """Samples (as :meth:`sample`) from given ``mu`` and ``log_std``."""
        shape = mu.shape if n is None else (n, *mu.shape)
        u = mu + log_std.exp() * torch.randn(shape, device=mu.device, dtype=mu.dtype)
        return torch.tanh(u), squashed_log_prob(u, mu, log_std)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The squashed mean action ``tanh(mu)``: ``[B, A]``."""
        return torch.tanh(self.distribution(obs)[0])


class EnsembleContinuousCritic(nn.Module):
    """M independent critics Q_m(s, a): ``obs [R, D]``, ``actions [R, A] -> [M, R]``.

    Member m is an MLP ``D + A -> hidden_sizes -> 1`` on the concatenated state and
    (normalised) action; all members are one ``VectorizedMLP`` (``impl`` as there).
    """

    def __init__(self, obs_dim: int, act_dim: int, n_members: int = 10,
                 hidden_sizes: Sequence[int] = (256, 256), impl: str = "auto",
                 generator: torch.Generator | None = None):
        super().__init__()
        if n_members < 1:
            raise ValueError("n_members must be >= 1")
        self.n_members = n_members
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.mlp = VectorizedMLP(n_members, obs_dim + act_dim, hidden_sizes, 1, impl=impl, generator=generator)

    def forward(self, obs: Tensor, actions: Tensor, compute_dtype: torch.dtype | None = None) -> Tensor:
        """``[R, D]``, ``[R, A]`` -> ``[M, R]`` (float32; see ``VectorizedMLP.forward``)."""
        x = torch.cat([obs.float(), actions.float()], dim=-1)
        return self.mlp(x, compute_dtype)[..., 0]
