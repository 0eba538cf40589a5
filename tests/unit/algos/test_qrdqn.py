"""QR-DQN math: quantile fractions, the quantile Huber loss (both forms), targets."""

import math

import numpy as np
import pytest
import torch

from uges_cli.algos.qrdqn import (
    gather_action_quantiles,
    gather_actions,
    q_values,
    qr_targets,
    quantile_huber_loss,
    quantile_midpoints,
)

IMPLS = ("sorted", "pairwise")


pytestmark = pytest.mark.usefixtures("one_thread")


def numpy_quantile_huber(pred, target, tau, kappa):
    """Dabney et al. eq. 10, written out with loops: per sample sum_i mean_j rho_ij."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    lead = pred.shape[:-1]
    out = np.zeros(lead)
    for idx in np.ndindex(*lead):
        total = 0.0
        for i, p in enumerate(pred[idx]):
            acc = 0.0
            for t in target[idx]:
                u = t - p
                huber = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                acc += abs(tau[i] - (1.0 if u < 0 else 0.0)) * huber / kappa
            total += acc / target.shape[-1]
        out[idx] = total
    return out


def test_quantile_midpoints():
    assert torch.allclose(quantile_midpoints(4), torch.tensor([0.125, 0.375, 0.625, 0.875]))
    assert torch.equal(quantile_midpoints(1), torch.tensor([0.5]))
    tau = quantile_midpoints(200, dtype=torch.float64)
    assert tau.shape == (200,)
    assert torch.allclose(tau[1:] - tau[:-1], torch.full((199,), 1 / 200, dtype=torch.float64))
    with pytest.raises(ValueError):
        quantile_midpoints(0)


@pytest.mark.parametrize("impl", IMPLS)
def test_loss_hand_computed(impl):
    # tau = [0.25, 0.75]; pred 0 (tau .25): u = 0.5, 3 -> .25 * (.125 + 2.5) / 2 = 0.328125
    # pred 1 (tau .75): u = -0.5 (w .25, h .125), 2 (w .75, h 1.5)
    #   -> (.03125 + 1.125) / 2 = 0.578125
    pred = torch.tensor([[0.0, 1.0]])
    target = torch.tensor([[0.5, 3.0]])
    loss = quantile_huber_loss(pred, target, impl=impl, reduction="none")
    assert loss.shape == (1,)
    assert loss.item() == pytest.approx(0.90625, abs=1e-6)
    # kappa = 2, one quantile (tau .5): u = 3 -> .5 * 2 * (3 - 1) / 2 = 1.0;
    # u = -1 -> .5 * (.5 * 1) / 2 = .125; mean over the two targets
    loss = quantile_huber_loss(torch.tensor([0.0]), torch.tensor([3.0, -1.0]), kappa=2.0,
                               impl=impl)
    assert loss.item() == pytest.approx((0.5 * 2.0 + 0.5 * 0.25) / 2, abs=1e-6)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("kappa", [1.0, 0.3, 2.5])
def test_loss_matches_numpy_formula(impl, kappa):
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(3, 4, 5, generator=g, dtype=torch.float64) * 2
    target = torch.randn(3, 4, 7, generator=g, dtype=torch.float64) * 2
    tau = quantile_midpoints(5, dtype=torch.float64)
    expected = numpy_quantile_huber(pred.numpy(), target.numpy(), tau.numpy(), kappa)
    got = quantile_huber_loss(pred, target, tau, kappa, reduction="none", impl=impl)
    assert got.shape == (3, 4)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-10, atol=1e-12)
    mean = quantile_huber_loss(pred, target, tau, kappa, impl=impl)
    assert mean.item() == pytest.approx(expected.mean(), rel=1e-10)


def test_sorted_matches_pairwise_in_float32_and_broadcasts():
    g = torch.Generator().manual_seed(1)
    pred = torch.randn(4, 8, 200, generator=g).requires_grad_()
    target = torch.randn(4, 8, 200, generator=g) * 3 + 1
    a = quantile_huber_loss(pred, target, reduction="none")
    b = quantile_huber_loss(pred, target, reduction="none", impl="pairwise")
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    ga, = torch.autograd.grad(a.sum(), pred)
    gb, = torch.autograd.grad(b.sum(), pred)
    torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-6)
    # one target row shared by an ensemble dim of predictions
    shared = quantile_huber_loss(pred[:, :2], target[0, :2], reduction="none")
    assert shared.shape == (4, 2)
    torch.testing.assert_close(shared[3], quantile_huber_loss(pred[3, :2], target[0, :2],
                                                              reduction="none"))


def test_sorted_is_accurate_for_large_returns():
    # Values far from 0 with a small spread: the centred prefix sums must not cancel.
    g = torch.Generator().manual_seed(2)
    pred = 1e4 + torch.randn(6, 50, generator=g, dtype=torch.float64)
    target = 1e4 + torch.randn(6, 40, generator=g, dtype=torch.float64)
    a = quantile_huber_loss(pred, target, reduction="none")
    b = quantile_huber_loss(pred, target, reduction="none", impl="pairwise")
    torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kappa", [1.0, 0.7])
def test_sorted_gradcheck(kappa):
    g = torch.Generator().manual_seed(3)
    pred = (torch.randn(2, 3, 6, generator=g, dtype=torch.float64) * 2).requires_grad_()
    target = (torch.randn(2, 3, 5, generator=g, dtype=torch.float64) * 2).requires_grad_()
    tau = quantile_midpoints(6, dtype=torch.float64)

    def f(p, t):
        return quantile_huber_loss(p, t, tau, kappa, reduction="none")

    assert torch.autograd.gradcheck(f, (pred, target), eps=1e-6, atol=1e-7)


def test_sorted_gradients_match_pairwise_at_ties():
    # Integer values: u = 0 and |u| = kappa happen; both forms use the same subgradient.
    pred = torch.tensor([[0.0, 1.0, 1.0, 2.0, 3.0]], dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[1.0, 1.0, 2.0, 0.0]], dtype=torch.float64, requires_grad=True)
    grads = []
    for impl in IMPLS:
        loss = quantile_huber_loss(pred, target, impl=impl)
        grads.append(torch.autograd.grad(loss, (pred, target)))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_loss_only_target_needs_no_grad():
    pred = torch.randn(4, 8, requires_grad=True)
    target = torch.randn(4, 8)
    quantile_huber_loss(pred, target).backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_loss_rejects_bad_arguments():
    with pytest.raises(ValueError):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 3), kappa=0.0)
    with pytest.raises(ValueError):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 3), tau_hat=torch.zeros(4))
    with pytest.raises(ValueError):
        quantile_huber_loss(torch.zeros(2, 3), torch.zeros(2, 3), impl="nope")


def test_q_values_and_gathers():
    z = torch.arange(2 * 3 * 4 * 2, dtype=torch.float32).view(2, 3, 4, 2)  # [M, B, A, N]
    q = q_values(z)
    assert q.shape == (2, 3, 4) and q[1, 2, 3] == (z[1, 2, 3, 0] + z[1, 2, 3, 1]) / 2
    actions = torch.tensor([3, 0, 2])
    za = gather_action_quantiles(z, actions)
    assert za.shape == (2, 3, 2)
    assert torch.equal(za[1, 0], z[1, 0, 3]) and torch.equal(za[0, 2], z[0, 2, 2])
    qa = gather_actions(q, actions)
    assert torch.equal(qa, za.mean(-1))
    per_member = torch.tensor([[3, 0, 2], [1, 1, 1]])
    assert torch.equal(gather_actions(q, per_member)[1], q[1, :, 1])


def test_qr_targets_hand_computed():
    # B=2, A=2, N=2. Sample 0: action 1 has the larger mean; sample 1 is terminal.
    next_z = torch.tensor([[[0.0, 1.0], [2.0, 4.0]],
                           [[5.0, 5.0], [1.0, 1.0]]])
    rewards = torch.tensor([1.0, -1.0])
    terminated = torch.tensor([0.0, 1.0])
    out = qr_targets(next_z, rewards, terminated, 0.5)
    assert torch.allclose(out, torch.tensor([[2.0, 3.0], [-1.0, -1.0]]))
    # explicit greedy action (e.g. from the online net) and per-sample gamma^n
    out = qr_targets(next_z, rewards, torch.zeros(2), torch.tensor([0.5, 0.25]),
                     greedy_actions=torch.tensor([0, 1]))
    assert torch.allclose(out, torch.tensor([[1.0, 1.5], [-0.75, -0.75]]))
    assert not out.requires_grad


def test_qr_targets_per_member_greedy():
    # Member 0 prefers action 0, member 1 action 1: each uses its own argmax.
    next_z = torch.tensor([[[[3.0], [1.0]]], [[[1.0], [2.0]]]])  # [M=2, B=1, A=2, N=1]
    out = qr_targets(next_z, torch.zeros(1), torch.zeros(1), 1.0)
    assert out.shape == (2, 1, 1)
    assert out.flatten().tolist() == [3.0, 2.0]


def test_huber_limit_is_smooth_l1_for_n1():
    # With one quantile (tau = .5) and kappa = 1 the loss is 0.5 * smooth_l1.
    pred = torch.randn(16, 1)
    target = torch.randn(16, 1)
    loss = quantile_huber_loss(pred, target, reduction="none")
    ref = 0.5 * torch.nn.functional.smooth_l1_loss(pred, target, reduction="none").squeeze(-1)
    torch.testing.assert_close(loss, ref)
    assert math.isfinite(loss.sum().item())


def _bits(x):
    return x.contiguous().view(-1).view(torch.int64 if x.dtype == torch.float64 else torch.int32)


def test_fast_sort_equals_torchs_exactly():
    from uges_cli.algos.qrdqn import _sort_rows

    g = torch.Generator().manual_seed(3)
    for n in (1, 2, 7, 200, 256):
        # many ties; + 0.0 turns rounding's -0.0 into 0.0 (the fast sort is not used where -0.0 can occur)
        t = torch.randn(9, n, generator=g, dtype=torch.float64).round(decimals=1) + 0.0
        assert torch.equal(_bits(_sort_rows(t)), _bits(t.sort(dim=-1).values))
        assert torch.equal(_sort_rows(t.float()), t.float().sort(dim=-1).values)


@pytest.mark.parametrize("kappa", [1.0, 0.5])
def test_fast_sort_gives_the_reference_bits(monkeypatch, kappa):
    """The loss with NumPy's sort must give the bits it gives with torch's."""
    from uges_cli.algos import qrdqn

    g = torch.Generator().manual_seed(4)
    cases = []
    for rows, n, n_t, scale in ((40, 200, 200, 3.0), (17, 32, 50, 100.0), (5, 1, 8, 1.0), (64, 50, 50, 1e4)):
        pred = scale * torch.randn(rows, n, generator=g)
        target = scale * torch.randn(rows, n_t, generator=g) + scale
        cases.append((pred, target))
        cases.append((pred.round(), target.round()))  # ties between and within predictions and targets
    for pred, target in cases:
        tau = quantile_midpoints(pred.shape[-1])
        assert qrdqn._fast_sort_applies(pred.double() - target.double().mean(-1, keepdim=True),
                                        target.double().mean(-1, keepdim=True))
        fast = qrdqn._sorted_loss_and_grads(pred, target, tau, kappa, False)
        with monkeypatch.context() as m:
            m.setattr(qrdqn, "_fast_sort_applies", lambda p, shift: False)
            ref = qrdqn._sorted_loss_and_grads(pred, target, tau, kappa, False)
        assert torch.equal(_bits(fast[0]), _bits(ref[0])) and torch.equal(_bits(fast[1]), _bits(ref[1]))


def test_fast_sort_is_refused_where_it_could_differ():
    from uges_cli.algos.qrdqn import _fast_sort_applies

    p, shift = torch.randn(3, 4, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64)
    assert _fast_sort_applies(p, shift)
    assert not _fast_sort_applies(p, torch.tensor([[1.0], [0.0], [2.0]], dtype=torch.float64))  # -0.0 possible
    for bad in (math.nan, math.inf):
        q = p.clone()
        q[1, 2] = bad
        assert not _fast_sort_applies(q, shift)
    # the loss still works there (through torch's sort)
    target = torch.tensor([[0.0, -0.0, 1.0, -1.0]])
    pred = torch.tensor([[0.5, -0.5, 0.0, 2.0]], requires_grad=True)
    got = quantile_huber_loss(pred, target)
    got.backward()
    ref = quantile_huber_loss(pred.detach(), target, impl="pairwise")
    assert got.item() == pytest.approx(ref.item(), abs=1e-6) and torch.isfinite(pred.grad).all()
