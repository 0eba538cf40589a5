"""QR-DQN math as plain functions of tensors, shared by the online agent and offline CQL.

Shapes use these letters: ``M`` ensemble members (any number of leading dims,
written ``...``), ``B`` batch, ``A`` actions, ``N`` predicted quantiles, ``N'``
target quantiles.

Loss convention (Dabney et al. 2018, "Distributional RL with Quantile Regression",
eq. 10; the same numbers as Tianshou's QRDQN and d3rlpy's QR-DQN at kappa = 1):

    u_ij     = target_j - pred_i                                  [..., N, N']
    rho_ij   = |tau_i - 1{u_ij < 0}| * L_kappa(u_ij) / kappa
    L_kappa  = 0.5 u^2 if |u| <= kappa else kappa (|u| - 0.5 kappa)
    loss     = mean over batch of  sum_i  mean_j  rho_ij

Tianshou writes the reduction the other way round (sum over target quantiles,
mean over predicted ones); with N = N' both are ``sum_ij rho_ij / N``. Dividing
by kappa (as in the IQN paper) makes kappa = 1 identical to ``smooth_l1_loss``.

The pairwise term is the hotspot of a QR step: ``[..., N, N']`` is
``M * B * 200 * 200`` elements (12.8 M at M=10, B=32), and a plain autograd
version makes about a dozen passes over it forward and backward. The default
implementation here never builds it: for a fixed prediction ``p_i`` the sum over
targets only needs, for the sorted targets, how many fall below ``p_i - kappa``,
``p_i`` and ``p_i + kappa`` and the prefix sums of ``t`` and ``t^2`` there.
That is exact (not an approximation), costs O((N + N') log N') per sample, and
its gradient is computed in the same pass (a custom autograd Function). Ties do
not matter: at u = 0 both the Huber value and its derivative are 0, and at
|u| = kappa the two Huber branches agree (so Tianshou's ``1{u <= 0}`` gives the
same numbers too).

Against the pairwise form it is more than an order of magnitude faster at
N = 200 (``bench/bench_qrdqn.py`` measures both). The targets are sorted by
NumPy's vectorised sort where that gives torch's exact result (finite values,
no -0.0), with torch's sort as the fallback.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "quantile_midpoints",
    "quantile_huber_loss",
    "qr_targets",
    "q_values",
    "gather_actions",
    "gather_action_quantiles",
]


def quantile_midpoints(n: int, *, device: torch.device | str | None = None,
                       dtype: torch.dtype = torch.float32) -> Tensor:
    """The quantile fractions tau_hat_i = (2i + 1) / (2N): midpoints of linspace(0, 1, N+1).

    Args:
        n: number of quantiles N (>= 1; N = 1 gives [0.5], i.e. a median / mean-Q head).

    Returns:
        ``[N]`` tensor.
    """
    if n < 1:
        raise ValueError(f"need at least one quantile, got {n}")
    edges = torch.linspace(0.0, 1.0, n + 1, dtype=torch.float64)
    return ((edges[:-1] + edges[1:]) / 2).to(device=device, dtype=dtype)


def q_values(quantiles: Tensor) -> Tensor:
    """Q = mean over the quantile (last) dim: ``[..., A, N] -> [..., A]``."""
    return quantiles.mean(dim=-1)


def gather_actions(q: Tensor, actions: Tensor) -> Tensor:
    """Q of one action per sample: ``[..., B, A], actions [B] or [..., B] -> [..., B]``.

    ``actions [B]`` picks the same action in every ensemble member.
    """
    idx = actions.expand(q.shape[:-1]).unsqueeze(-1)  # [..., B, 1]
    return q.gather(-1, idx).squeeze(-1)


def gather_action_quantiles(z: Tensor, actions: Tensor) -> Tensor:
    """Quantiles of one action per sample: ``[..., B, A, N] -> [..., B, N]``.

    ``actions``: int64 ``[B]`` (the same action in every member) or ``[..., B]``.
    """
    idx = actions.expand(z.shape[:-2])[..., None, None]  # [..., B, 1, 1]
    idx = idx.expand(*z.shape[:-2], 1, z.shape[-1])
    return z.gather(-2, idx).squeeze(-2)


@torch.no_grad()
def qr_targets(
    next_quantiles: Tensor,
    rewards: Tensor,
    terminated: Tensor,
    discount: Tensor | float,
    greedy_actions: Tensor | None = None,
) -> Tensor:
    """Distributional Bellman target ``r + discount * (1 - terminated) * Z(s', a*)``.

    Greedy action: by default ``a* = argmax_a mean_n next_quantiles`` taken from the
    quantiles passed in, i.e. from the *target* network, as in QR-DQN (Dabney et
    al.) and d3rlpy. Pass ``greedy_actions`` to choose it elsewhere, e.g. argmax of
    the online network for a double-DQN style target (what Tianshou's QRDQN does).
    With ensemble-shaped inputs every member gets its own greedy action and target
    (members stay independent).

    Args:
        next_quantiles: ``[..., B, A, N]`` target-network quantiles at s' (for n-step
            returns, at s_{t+n}).
        rewards: ``[B]`` reward (for n-step, the discounted n-step reward sum).
        terminated: ``[B]`` float, 1 where s' is terminal (no bootstrap).
        discount: float or ``[B]``: gamma, or per-sample gamma^n for n-step.
        greedy_actions: optional int64 ``[..., B]`` or ``[B]``.

    Returns:
        ``[..., B, N]`` target quantiles, without grad.
    """
    if greedy_actions is None:
        greedy_actions = q_values(next_quantiles).argmax(dim=-1)  # [..., B]
    z = gather_action_quantiles(next_quantiles, greedy_actions)  # [..., B, N]
    not_done = 1.0 - terminated.to(z.dtype)
    if isinstance(discount, Tensor):
        bootstrap = (discount.to(z.dtype) * not_done).unsqueeze(-1)  # [B, 1]
    else:
        bootstrap = (discount * not_done).unsqueeze(-1)
    return rewards.to(z.dtype).unsqueeze(-1) + bootstrap * z


def _pairwise_loss(pred: Tensor, target: Tensor, tau: Tensor, kappa: float) -> Tensor:
    """Reference form of the per-sample loss, through autograd: ``[..., N], [..., N'] -> [...]``.

    Builds the ``[..., N, N']`` pairwise tensor. Kept for testing the fast form and
    for higher-order gradients, which the fast form does not support.
    """
    u = target.unsqueeze(-2) - pred.unsqueeze(-1)  # [..., N, N']
    abs_u = u.abs()
    huber = torch.where(abs_u <= kappa, 0.5 * u * u, kappa * (abs_u - 0.5 * kappa))
    weight = (tau.unsqueeze(-1) - (u.detach() < 0).to(u.dtype)).abs()  # [..., N, N']
    return (weight * huber).sum(dim=-2).mean(dim=-1) / kappa


def _sorted_loss_and_grads(pred: Tensor, target: Tensor, tau: Tensor, kappa: float,
                           want_target_grad: bool):
    """Per-row loss and its gradients without the pairwise tensor (float64 inside).

    Args:
        pred: ``[R, N]``; target: ``[R, N']``; tau: ``[N]``.

    Returns:
        ``loss [R]``, ``d loss / d pred [R, N]``, ``d loss / d target [R, N'] or None``.

    For prediction p (row r, quantile i) and the sorted targets, let n_x, S1_x,
    S2_x be the count, sum and sum of squares of the targets below the cut x, for
    x in (p - k, p, p + k) =: (a, b, c), and D_x = S1_x - p n_x (the sum of
    u = t - p below x), Q_x = S2_x - 2 p S1_x + p^2 n_x (the sum of u^2). The
    targets split into u < -k (below a), -k <= u < 0 (a..b), 0 <= u < k (b..c) and
    u >= k (from c); summing |tau - 1{u<0}| L_k(u) and its u-derivative over them:

      dL/du sum = -(1-tau) (D_a + k n_a) + (1-2tau) D_b + tau (D_c - k n_c) + k tau N'
      L sum     = -k (1-tau) (D_a + k/2 n_a) - k tau (D_c - k/2 n_c)
                  + 1/2 [-(1-tau) Q_a + (1-2tau) Q_b + tau Q_c] + k tau (T - p N' - k/2 N')

    with T the sum of all targets.
    """
    k = float(kappa)
    rows, n = pred.shape
    n_t = target.shape[-1]
    t = target.double()
    # The loss depends on differences only: centring each row on its target mean
    # keeps S2 - 2 p S1 + p^2 n from cancelling when returns are large.
    shift = t.mean(dim=-1, keepdim=True)  # [R, 1]
    t = t - shift
    p = pred.double() - shift  # [R, N]
    tau = tau.double()
    ts = _sort_rows(t) if _fast_sort_applies(p, shift) else t.sort(dim=-1).values  # [R, N']
    cuts = torch.tensor([-k, 0.0, k], dtype=torch.float64, device=p.device).view(1, 3, 1)
    x = (p.unsqueeze(1) + cuts).view(rows, 3 * n)  # [R, 3N]: a, b, c
    # [R, 3N] number of targets < cut. (searchsorted, not a branch-free search: that wins
    # on random inputs only; a learner's cuts at p -+ kappa mostly fall outside a row's
    # targets, which the branch predictor learns, and there searchsorted is faster.)
    idx = torch.searchsorted(ts, x)
    prefix = torch.nn.functional.pad(torch.stack([ts, ts * ts], dim=1).cumsum(dim=-1), (1, 0))
    sums = prefix.gather(-1, idx.unsqueeze(1).expand(rows, 2, 3 * n)).view(rows, 2, 3, n)
    s1, s2 = sums[:, 0], sums[:, 1]  # [R, 3, N]
    cnt = idx.view(rows, 3, n).to(torch.float64)
    pp = p.unsqueeze(1)  # [R, 1, N]
    d = torch.addcmul(s1, pp, cnt, value=-1.0)  # D_x
    q = torch.addcmul(s2, pp, s1 + d, value=-1.0)  # Q_x = S2 - p (S1 + D)
    sgn = torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64, device=p.device).view(1, 3, 1)
    coef = torch.stack([tau - 1.0, 1.0 - 2.0 * tau, tau])  # [3, N]
    dloss_du = (coef * torch.addcmul(d, sgn * k, cnt)).sum(dim=1) + (k * n_t) * tau  # [R, N]
    lin = coef * sgn  # (-(1-tau), 0, -tau): the linear Huber parts below a and from c
    loss = (k * (lin * torch.addcmul(d, sgn * (0.5 * k), cnt)).sum(dim=(1, 2))
            + 0.5 * (coef * q).sum(dim=(1, 2))
            + k * (ts.sum(dim=-1) * tau.sum() - n_t * (p @ tau) - 0.5 * k * n_t * tau.sum()))
    scale = 1.0 / (n_t * k)
    loss = loss * scale
    grad_pred = dloss_du * -scale
    grad_target = None
    if want_target_grad:
        grad_target = _sorted_target_grad(p, t, tau, k) * scale
    return loss, grad_pred, grad_target


def _fast_sort_applies(p: Tensor, shift: Tensor) -> bool:
    """Whether ``_sort_rows`` gives exactly torch's sorted values for the centred targets.

    It does whenever they are finite (no NaN, whose order may differ) and free of
    -0.0 (equal to +0.0, so its place among zeros may differ between sorts).
    ``p = pred - shift`` finite implies finite targets (their mean, ``shift``, is
    finite); with a shift that is not 0, ``target - shift`` never rounds to -0.0.
    """
    # (the sum is finite exactly when every entry is: float32-born values cannot overflow it)
    return p.device.type == "cpu" and math.isfinite(float(p.sum())) and bool((shift != 0).all())


def _sort_rows(t: Tensor) -> Tensor:
    """``t.sort(dim=-1).values`` for a CPU float tensor, by NumPy's vectorised sort.

    torch's CPU sort also computes the permutation and sorts short rows one by
    one; NumPy's vectorised sort of the values alone is much faster on rows of a
    few hundred quantiles (``bench/bench_qrdqn.py``). Sorted values are unique, so the result is the same wherever
    ``_fast_sort_applies``. (Sorted in place in a torch-allocated copy, so later
    kernels see the memory and alignment torch's sort would have given them.)
    """
    out = t.clone()
    out.numpy().sort(axis=-1)
    return out


def _sorted_target_grad(p: Tensor, t: Tensor, tau: Tensor, k: float) -> Tensor:
    """``sum_i |tau_i - 1{u_ij<0}| clamp(u_ij, -k, k)`` for each target j: ``[R, N']``.

    The learner's targets carry no grad; this is for completeness (and gradcheck).
    Same idea with the roles swapped: sort the predictions (with their tau) and
    read counts and prefix sums of 1, tau, p and tau * p at t - k, t and t + k.
    """
    rows, n = p.shape
    n_t = t.shape[-1]
    ps, order = p.sort(dim=-1)
    taus = tau.expand_as(p).gather(-1, order)
    cuts = torch.tensor([-k, 0.0, k], dtype=torch.float64, device=p.device).view(1, 3, 1)
    idx = torch.searchsorted(ps, (t.unsqueeze(1) + cuts).view(rows, 3 * n_t))
    prefix = torch.nn.functional.pad(torch.stack([ps, taus, taus * ps], dim=1).cumsum(-1), (1, 0))
    sp, st, stp = prefix.gather(-1, idx.unsqueeze(1).expand(rows, 3, 3 * n_t)) \
        .view(rows, 3, 3, n_t).unbind(1)  # each [R, 3 (cut), N']
    m = idx.view(rows, 3, n_t).to(torch.float64)
    # Regions over predictions for target t (u = t - p):
    #   p < t - k: w = tau, c = k         t - k <= p < t: w = tau, c = u
    #   t <= p < t + k: w = 1 - tau, c = u    p >= t + k: w = 1 - tau, c = -k
    g1 = k * st[:, 0]
    g2 = t * (st[:, 1] - st[:, 0]) - (stp[:, 1] - stp[:, 0])
    n3 = m[:, 2] - m[:, 1]
    g3 = t * (n3 - (st[:, 2] - st[:, 1])) - ((sp[:, 2] - sp[:, 1]) - (stp[:, 2] - stp[:, 1]))
    g4 = -k * ((n - m[:, 2]) - (tau.sum() - st[:, 2]))
    return g1 + g2 + g3 + g4


class _SortedQuantileHuber(torch.autograd.Function):
    """Per-row quantile Huber loss ``[R, N], [R, N'] -> [R]`` with a hand-written backward."""

    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, tau: Tensor, kappa: float) -> Tensor:
        want_pred, want_target = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        loss, grad_pred, grad_target = _sorted_loss_and_grads(pred, target, tau, kappa,
                                                              want_target)
        ctx.save_for_backward(grad_pred.to(pred.dtype) if want_pred else None,
                              grad_target.to(target.dtype) if want_target else None)
        return loss.to(pred.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        grad_pred, grad_target = ctx.saved_tensors
        g = grad_out.unsqueeze(-1)
        return (None if grad_pred is None else grad_pred * g,
                None if grad_target is None else grad_target * g,
                None, None)


def quantile_huber_loss(
    pred: Tensor,
    target: Tensor,
    tau_hat: Tensor | None = None,
    kappa: float = 1.0,
    *,
    reduction: str = "mean",
    impl: str = "sorted",
) -> Tensor:
    """Quantile Huber loss of QR-DQN (see the module docstring for the convention).

    Args:
        pred: ``[..., N]`` predicted quantiles of Z(s, a_data).
        target: ``[..., N']`` target quantiles (normally without grad). Leading dims
            must broadcast with ``pred``'s (ensemble and batch dims are batch dims here).
        tau_hat: ``[N]`` quantile fractions of ``pred``; default ``quantile_midpoints(N)``.
        kappa: Huber threshold (> 0).
        reduction: ``"mean"`` (scalar, mean over all leading dims) or ``"none"``
            (``[...]``: the per-sample loss ``sum_i mean_j rho_ij``).
        impl: ``"sorted"`` (default; exact, O(N log N) per sample, hand-written
            backward, first derivatives only) or ``"pairwise"`` (plain autograd over
            the ``[..., N, N']`` tensor; supports double backward).

    Returns:
        scalar, or ``[...]`` for ``reduction="none"``.
    """
    if kappa <= 0:
        raise ValueError(f"kappa must be > 0, got {kappa}")
    n = pred.shape[-1]
    if tau_hat is None:
        tau_hat = quantile_midpoints(n, device=pred.device, dtype=pred.dtype)
    if tau_hat.shape != (n,):
        raise ValueError(f"tau_hat must have shape [{n}], got {list(tau_hat.shape)}")
    tau_hat = tau_hat.to(device=pred.device, dtype=pred.dtype)
    lead = torch.broadcast_shapes(pred.shape[:-1], target.shape[:-1])
    if impl == "pairwise":
        per_sample = _pairwise_loss(pred, target, tau_hat, kappa).expand(lead)
    elif impl == "sorted":
        p2 = pred.expand(*lead, n).reshape(-1, n)
        t2 = target.expand(*lead, target.shape[-1]).reshape(-1, target.shape[-1])
        per_sample = _SortedQuantileHuber.apply(p2, t2, tau_hat, float(kappa)).reshape(lead)
    else:
        raise ValueError(f"impl must be 'sorted' or 'pairwise', got {impl!r}")
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "none":
        return per_sample
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
