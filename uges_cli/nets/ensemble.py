"""The Q-ensemble: M independent quantile critics in one module.

Parameters are stored batched, CORL-style (``VectorizedLinear``: weight
``[M, in, out]``, bias ``[M, 1, out]``), so an ensemble is a handful of tensors
(one Adam call, one state_dict layout) and never a Python list of members.

Two ways to compute the same thing from the same parameters (``impl``):

- ``"batched"``: one ``baddbmm`` per layer on ``[M, B, in]``.
- ``"loop"``: per layer, M 2-D ``addmm`` on ``weight.unbind(0)`` (unbind's
  backward is one stack, so gradients still land in the one batched tensor).
- ``"auto"`` (default): batched on CUDA; on CPU batched below
  ``CPU_LOOP_MIN_ROWS`` rows per member, loop from there on.

Why that rule (measured on the project's CPU). At the sizes of
discrete CQL (B = 32) the step is overhead-bound and one op beats ten. From a
few thousand rows per member (continuous CQL at batch 256 with sampled actions
has 7,936) the CPU's bmm falls behind M 2-D matmuls, so ``auto`` switches to
loop at ``CPU_LOOP_MIN_ROWS``. On GPUs the batched form is the one that wins
(NOTES.md). Both paths agree to float32 rounding and share the parameter
layout, so checkpoints load either way. The per-member CNN of image critics
takes the same ``impl`` switch, with its own rule (``nets.encoders``).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from uges_cli.nets.encoders import IMPLS, make_encoder

__all__ = ["VectorizedLinear", "VectorizedMLP", "EnsembleQuantileCritic", "CPU_LOOP_MIN_ROWS",
           "IMPLS"]

# Crossover of the two paths on the project's CPU (between 2048 and 4096 rows per member).
CPU_LOOP_MIN_ROWS = 3072


def _check_impl(impl: str) -> str:
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    return impl


class VectorizedLinear(nn.Module):
    """M independent linear layers: ``[M, B, in]`` (or shared ``[B, in]``) -> ``[M, B, out]``.

    Each member is initialised like ``nn.Linear`` (U(+-1/sqrt(in))), with its own
    draws, so members differ at init.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n_members, 1, out_features))
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        bound = 1.0 / self.in_features ** 0.5
        self.weight.uniform_(-bound, bound, generator=generator)
        self.bias.uniform_(-bound, bound, generator=generator)

    def params(self, dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor]:
        """``(weight, bias)``, cast to ``dtype`` when given (a differentiable cast:
        gradients still reach the float32 parameters)."""
        if dtype is None or dtype == self.weight.dtype:
            return self.weight, self.bias
        return self.weight.to(dtype), self.bias.to(dtype)

    def forward(self, x: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        """Batched form; ``x`` is ``[M, B, in]`` or ``[B, in]`` (one input for all members),
        computed in ``dtype`` (default: the parameters' own)."""
        if x.dim() == 2:
            x = x.expand(self.n_members, *x.shape)
        weight, bias = self.params(dtype)
        return torch.baddbmm(bias, x, weight)

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in={self.in_features}, out={self.out_features}"


class VectorizedMLP(nn.Module):
    """M independent MLPs (ReLU between layers, none after the last): ``-> [M, B, out]``.

    Args:
        n_members: M.
        in_dim, hidden_sizes, out_dim: layer widths.
        impl: ``"auto" | "batched" | "loop"`` (see the module docstring); all give
            the same results from the same parameters.
        generator: random generator for the init.
    """

    def __init__(self, n_members: int, in_dim: int, hidden_sizes: Sequence[int], out_dim: int,
                 impl: str = "auto", generator: torch.Generator | None = None):
        super().__init__()
        sizes = [in_dim, *hidden_sizes, out_dim]
        self.layers = nn.ModuleList(
            VectorizedLinear(n_members, a, b, generator) for a, b in zip(sizes[:-1], sizes[1:]))
        self.n_members = n_members
        self.impl = _check_impl(impl)

    def resolve_impl(self, rows: int, device: torch.device) -> str:
        """The path ``"auto"`` takes for ``rows`` samples per member on ``device``."""
        if self.impl != "auto":
            return self.impl
        if device.type != "cpu" or self.n_members == 1:
            return "batched"
        return "loop" if rows >= CPU_LOOP_MIN_ROWS else "batched"

    def forward(self, x: Tensor, compute_dtype: torch.dtype | None = None) -> Tensor:
        """``x``: ``[B, in]`` (shared by all members) or ``[M, B, in]`` -> ``[M, B, out]``.

        ``compute_dtype`` (e.g. ``torch.bfloat16``): the hidden layers run in that
        dtype (weights cast per call, so gradients still reach the float32
        parameters); the last layer and the output stay float32. None: all float32.
        """
        last = len(self.layers) - 1
        low = compute_dtype if compute_dtype not in (None, torch.float32) else None
        # hidden layers in `low`, the output layer in float32
        dtypes = [low] * last + [None]
        if low is not None:
            x = x.to(low)
        if self.resolve_impl(x.shape[-2], x.device) == "batched":
            for i, (layer, dtype) in enumerate(zip(self.layers, dtypes)):
                x = layer(x.float() if i == last else x, dtype)
                if i < last:
                    x = torch.relu_(x)  # baddbmm's backward does not need its output
            return x
        hs = [x] * self.n_members if x.dim() == 2 else list(x.unbind(0))
        for i, (layer, dtype) in enumerate(zip(self.layers, dtypes)):
            w, b = layer.params(dtype)
            hs = [torch.addmm(bb, h.float() if i == last else h, ww)
                  for h, ww, bb in zip(hs, w.unbind(0), b.unbind(0))]
            if i < last:
                hs = [torch.relu_(h) for h in hs]
        return torch.stack(hs)


class EnsembleQuantileCritic(nn.Module):
    """M quantile critics: obs ``[B, *obs_shape]`` -> quantiles ``[M, B, n_actions, N]``.

    ``N = 1`` is a plain mean-Q head; ``M = 1`` is a single critic with a leading
    member dim of size 1.

    State vectors ``[B, D]``: member m is an MLP ``D -> hidden_sizes -> A*N``; all
    members are one ``VectorizedMLP``.

    Images ``[B, C, H, W]`` uint8: the OffWorld CNN, then an MLP head
    ``F -> hidden_sizes -> A*N`` per member. ``image_encoder`` chooses:

    - ``"per_member"`` (default): M independent CNNs (``ConvEncoder(n_members=M)``,
      one module). Members share nothing, so their spread is the disagreement of
      M independently trained Q-networks that Algorithm 1 reads, and each
      member's gradient is its own. Costs M CNNs.
    - ``"shared"``: one CNN feeding M heads. Much cheaper on CPU, but every
      member's loss trains the shared CNN, so members are correlated and sigma
      is typically smaller (a threshold eps tuned on one is not valid for the other).

    Args:
        obs_shape: ``(D,)`` or ``(C, H, W)``.
        n_actions: A.
        n_quantiles: N.
        n_members: M.
        hidden_sizes: MLP widths (for images, of the head after the CNN; the OffWorld
            authors used ``(64,)``).
        impl: ``"auto" | "batched" | "loop"`` for the member MLPs and the per-member
            CNN (``nets.encoders``); every choice gives the same numbers.
        image_encoder: ``"per_member" | "shared"``.
        generator: random generator for the init (default: torch's global one).
        compute_dtype: images only: arithmetic of the CNN(s) (``None``: float32;
            ``torch.bfloat16``: see ``nets.encoders``). Heads stay float32.
    """

    def __init__(self, obs_shape: Sequence[int], n_actions: int, n_quantiles: int = 200,
                 n_members: int = 10, hidden_sizes: Sequence[int] = (256, 256),
                 impl: str = "auto", image_encoder: str = "per_member",
                 generator: torch.Generator | None = None,
                 compute_dtype: torch.dtype | None = None):
        super().__init__()
        obs_shape = tuple(int(d) for d in obs_shape)
        if n_members < 1 or n_actions < 1 or n_quantiles < 1:
            raise ValueError("n_members, n_actions and n_quantiles must be >= 1")
        if image_encoder not in ("per_member", "shared"):
            raise ValueError(
                f"image_encoder must be 'per_member' or 'shared', got {image_encoder!r}")
        self.obs_shape = obs_shape
        self.n_actions = n_actions
        self.n_quantiles = n_quantiles
        self.n_members = n_members
        self.image_encoder = image_encoder if len(obs_shape) == 3 else None
        if len(obs_shape) == 1:
            self.encoder: nn.Module | None = None
            in_dim = obs_shape[0]
        elif len(obs_shape) == 3:
            self.encoder = make_encoder(
                obs_shape, n_members=n_members if image_encoder == "per_member" else None,
                generator=generator, impl=impl, compute_dtype=compute_dtype)
            in_dim = self.encoder.out_dim
        else:
            raise ValueError(
                f"observations must be 1-D states or [C, H, W] images, got {obs_shape}")
        self.mlp = VectorizedMLP(n_members, in_dim, hidden_sizes, n_actions * n_quantiles,
                                 impl=impl, generator=generator)

    @property
    def impl(self) -> str:
        return self.mlp.impl

    @impl.setter
    def impl(self, value: str) -> None:
        self.mlp.impl = _check_impl(value)
        if self.encoder is not None and hasattr(self.encoder, "impl"):
            self.encoder.impl = value

    def forward(self, obs: Tensor) -> Tensor:
        """``[B, *obs_shape] -> [M, B, n_actions, n_quantiles]``."""
        x = obs.float() if self.encoder is None else self.encoder(obs)  # [B, F] or [M, B, F]
        out = self.mlp(x)  # [M, B, A*N]
        return out.view(self.n_members, out.shape[1], self.n_actions, self.n_quantiles)

    def q_values(self, obs: Tensor) -> Tensor:
        """Mean over quantiles: ``[B, *obs_shape] -> [M, B, n_actions]``."""
        return self(obs).mean(dim=-1)
