"""CQL-SAC: the losses on hand-made tensors, the networks, and the learner's invariants."""

import copy
import math

import pytest
import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner, continuous_cql_gap, reduce_ensemble
from uges_cli.nets.continuous import (
    ActionScaler,
    EnsembleContinuousCritic,
    TanhGaussianActor,
    data_log_prob,
    softplus,
    squashed_log_prob,
)
from uges_cli.nets.ensemble import VectorizedMLP

pytestmark = pytest.mark.usefixtures("one_thread")


def test_cql_gap_by_hand():
    # M=1, n=1, B=1, A=2: logsumexp{2 - 0.5, 0 - (-1), 1 - 2 log 0.5} - 1
    q_data = torch.tensor([[1.0]])
    q_pi_t, logp_t = torch.tensor([[[2.0]]]), torch.tensor([[0.5]])
    q_pi_tp1, logp_tp1 = torch.tensor([[[0.0]]]), torch.tensor([[-1.0]])
    q_rand = torch.tensor([[[1.0]]])
    want = math.log(math.exp(1.5) + math.exp(1.0) + math.exp(1.0 - 2 * math.log(0.5))) - 1.0
    got = continuous_cql_gap(q_data, q_pi_t, logp_t, q_pi_tp1, logp_tp1, q_rand, act_dim=2)
    assert got.shape == (1,)
    assert got.item() == pytest.approx(want, rel=1e-6)


def test_cql_gap_is_per_member_batch_mean():
    # Two members, two states, n=2: member m's gap is the mean over states of its own logsumexp.
    g = torch.Generator().manual_seed(0)
    q_data = torch.randn(2, 2, generator=g)
    q = [torch.randn(2, 2, 2, generator=g) for _ in range(3)]
    logp = [torch.randn(2, 2, generator=g) for _ in range(2)]
    got = continuous_cql_gap(q_data, q[0], logp[0], q[1], logp[1], q[2], act_dim=3)
    for m in range(2):
        per_state = []
        for b in range(2):
            terms = [q[0][m, k, b] - logp[0][k, b] for k in range(2)]
            terms += [q[1][m, k, b] - logp[1][k, b] for k in range(2)]
            terms += [q[2][m, k, b] - 3 * math.log(0.5) for k in range(2)]
            per_state.append(math.log(sum(math.exp(float(t)) for t in terms)) - float(q_data[m, b]))
        assert got[m].item() == pytest.approx(sum(per_state) / 2, rel=1e-5)


def test_gap_is_small_when_data_actions_dominate():
    # Q(s, a_data) far above every sampled action: the gap is very negative (no penalty to pay).
    q_data = torch.tensor([[100.0]])
    low = torch.full((1, 4, 1), -100.0)
    gap = continuous_cql_gap(q_data, low, torch.zeros(4, 1), low, torch.zeros(4, 1), low, act_dim=1)
    assert gap.item() < -150  # the penalty rewards Q(s, a_data) above the sampled actions


def test_reduce_ensemble():
    q = torch.tensor([[1.0, 5.0], [3.0, 2.0]])
    assert torch.equal(reduce_ensemble(q, "min"), torch.tensor([1.0, 2.0]))
    assert torch.equal(reduce_ensemble(q, "mean"), torch.tensor([2.0, 3.5]))
    with pytest.raises(ValueError):
        reduce_ensemble(q, "max")


def test_softplus_is_torchs_and_an_elements_value_does_not_depend_on_the_tensors_size(one_thread):
    x = torch.randn(64, generator=torch.Generator().manual_seed(0)) * 5
    assert torch.allclose(softplus(x), torch.nn.functional.softplus(x), rtol=1e-6, atol=1e-7)
    # torch's own rounds the elements after the last full SIMD block otherwise (scalar code)
    for n in (1, 7, 16, 31, 33):
        assert torch.equal(softplus(x[:n].clone()), softplus(x)[:n]), n
    assert torch.isfinite(softplus(torch.tensor([-1e4, 1e4]))).all()


def test_squashed_log_prob_matches_torch_distributions():
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    g = torch.Generator().manual_seed(1)
    mu, log_std = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g) * 0.5
    u = mu + log_std.exp() * torch.randn(5, 3, generator=g)
    ref = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()]).log_prob(torch.tanh(u)).sum(-1)
    assert torch.allclose(squashed_log_prob(u, mu, log_std), ref, atol=1e-4)
    # and it stays finite where tanh saturates
    assert torch.isfinite(squashed_log_prob(torch.tensor([[30.0]]), torch.tensor([[0.0]]), torch.tensor([[0.0]]))).all()


def test_data_log_prob_is_the_squashed_density_of_given_actions_and_finite_on_the_bounds():
    g = torch.Generator().manual_seed(2)
    mu, log_std = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g) * 0.5
    u = mu + log_std.exp() * torch.randn(6, 3, generator=g)
    assert torch.allclose(data_log_prob(torch.tanh(u), mu, log_std), squashed_log_prob(u, mu, log_std), atol=1e-3)
    edge = data_log_prob(torch.tensor([[1.0, -1.0, 0.0]]), torch.zeros(1, 3), torch.zeros(1, 3))
    assert torch.isfinite(edge).all()
    # an element's value does not depend on how many share its tensor (fused cells stack them)
    a = torch.rand(40, 1, generator=g) * 2 - 1
    m, s = torch.randn(40, 1, generator=g), torch.randn(40, 1, generator=g)
    for n in (1, 7, 16, 33):
        assert torch.equal(data_log_prob(a[:n].clone(), m[:n].clone(), s[:n].clone()), data_log_prob(a, m, s)[:n]), n


def test_actor_samples_in_bounds_with_batched_draws():
    torch.manual_seed(0)
    actor = TanhGaussianActor(4, 2, (16,))
    a, logp = actor.sample(torch.randn(7, 4), n=3)
    assert a.shape == (3, 7, 2) and logp.shape == (3, 7)
    assert (a.abs() <= 1).all()
    assert actor.deterministic(torch.randn(7, 4)).shape == (7, 2)


def test_action_scaler_round_trip_and_bounds():
    s = ActionScaler([-2.0, 0.0], [2.0, 1.0])
    a = torch.tensor([[-2.0, 0.0], [2.0, 1.0], [0.0, 0.5]])
    n = s.normalize(a)
    assert torch.allclose(n, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    assert torch.allclose(s.denormalize(n), a)
    with pytest.raises(ValueError):
        ActionScaler([1.0], [1.0])


def test_critic_members_are_independent_and_impls_agree():
    g = torch.Generator().manual_seed(0)
    critic = EnsembleContinuousCritic(5, 2, n_members=3, hidden_sizes=(16, 16), generator=g)
    obs, act = torch.randn(9, 5), torch.rand(9, 2) * 2 - 1
    critic.mlp.impl = "batched"
    q_b = critic(obs, act)
    critic.mlp.impl = "loop"
    q_l = critic(obs, act)
    assert q_b.shape == (3, 9)
    assert torch.allclose(q_b, q_l, atol=1e-6)
    assert not torch.allclose(q_b[0], q_b[1])  # members differ at init


@pytest.mark.parametrize("impl", ["batched", "loop"])
def test_bf16_hidden_layers_stay_close_and_keep_float32_grads(impl):
    g = torch.Generator().manual_seed(0)
    mlp = VectorizedMLP(2, 8, (64, 64), 1, impl=impl, generator=g)
    x = torch.randn(32, 8)
    full = mlp(x)
    low = mlp(x, torch.bfloat16)
    assert low.dtype == torch.float32
    assert torch.allclose(full, low, atol=3e-2 * full.abs().max().item() + 1e-3)
    low.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in mlp.parameters())


def _batch(g, B=16, D=3, A=2, low=-2.0, high=2.0):
    return {
        "obs": torch.randn(B, D, generator=g),
        "actions": torch.rand(B, A, generator=g) * (high - low) + low,
        "rewards": torch.randn(B, generator=g),
        "next_obs": torch.randn(B, D, generator=g),
        "terminated": (torch.rand(B, generator=g) < 0.2).float(),
    }


def _learner(**kw):
    cfg = dict(n_critics=3, hidden_sizes=(16, 16), n_action_samples=4, precision="fp32", seed=0)
    cfg.update(kw)
    return CQLSACLearner(3, [-2.0, -2.0], [2.0, 2.0], CQLSACConfig(**cfg))


def test_deterministic_backup_is_the_ensemble_min_at_the_mean_action():
    torch.manual_seed(0)
    L = _learner()
    b = _batch(torch.Generator().manual_seed(3))
    with torch.no_grad():
        mu, log_std = L.actor.distribution(b["next_obs"])
        y = L._target(b["next_obs"], b["rewards"], b["terminated"], 0.9, mu, log_std)
        q_next = L.target(b["next_obs"], torch.tanh(mu))  # [M, B]
        want = b["rewards"] + 0.9 * (1 - b["terminated"]) * q_next.min(dim=0).values
    assert torch.allclose(y, want)


def test_member_targets_keep_members_independent():
    L = _learner(target_reduction="member")
    b = _batch(torch.Generator().manual_seed(3))
    with torch.no_grad():
        mu, log_std = L.actor.distribution(b["next_obs"])
        y = L._target(b["next_obs"], b["rewards"], b["terminated"], 0.9, mu, log_std)
    assert y.shape == (3, 16)


def test_update_reports_metrics_and_td_loss_by_hand():
    torch.manual_seed(0)
    L = _learner()
    b = _batch(torch.Generator().manual_seed(4))
    with torch.no_grad():
        mu, log_std = L.actor.distribution(b["next_obs"])
        y = L._target(b["next_obs"], b["rewards"], b["terminated"], L.config.gamma, mu, log_std)
        q = L.critic(b["obs"], L.scaler.normalize(b["actions"]))
        td_want = (q - y).pow(2).mean(dim=-1).mean().item()
        sigma_want = q.std(dim=0, correction=0).mean().item()
    m = L.update(b)
    assert set(m) == {"loss", "td_loss", "cql_loss", "q_mean", "sigma", "actor_loss", "temperature", "alpha"}
    assert m["td_loss"] == pytest.approx(td_want, rel=1e-5)
    assert m["sigma"] == pytest.approx(sigma_want, rel=1e-5)
    assert m["q_mean"] == pytest.approx(q.mean().item(), rel=1e-5)
    assert all(math.isfinite(v) for v in m.values())


def test_conservative_step_raises_data_q_against_sampled_q():
    # A large fixed conservative weight dominates the TD term: a few steps on one
    # batch must widen Q(s, a_data) - Q(s, random action).
    torch.manual_seed(0)
    L = _learner(conservative_weight=50.0, alpha_lr=0.0, critic_lr=1e-2)
    b = _batch(torch.Generator().manual_seed(5))
    rand = torch.rand_like(b["actions"]) * 4 - 2
    before = (L.q_values(b["obs"], b["actions"]) - L.q_values(b["obs"], rand)).mean()
    for _ in range(20):
        L.update(b)
    after = (L.q_values(b["obs"], b["actions"]) - L.q_values(b["obs"], rand)).mean()
    assert after > before + 0.5


def test_no_conservative_weight_is_plain_sac():
    L = _learner(conservative_weight=0.0, soft_q_backup=True)
    m = L.update(_batch(torch.Generator().manual_seed(6)))
    assert m["cql_loss"] == 0.0
    assert m["loss"] == pytest.approx(m["td_loss"], rel=1e-6)


def test_alpha_rises_when_the_gap_is_above_threshold():
    L = _learner(alpha_threshold=-100.0, alpha_lr=1e-2)  # the gap is always above -100
    for i in range(5):
        m = L.update(_batch(torch.Generator().manual_seed(i)))
    assert m["alpha"] > 1.0


@pytest.mark.parametrize("sampled_pass", ["autograd", "chunked"])
def test_state_dict_round_trip_continues_identically(sampled_pass):
    torch.manual_seed(0)
    a = _learner(sampled_pass=sampled_pass)
    for i in range(3):
        a.update(_batch(torch.Generator().manual_seed(i)))
    b = _learner(seed=5, sampled_pass=sampled_pass)
    # a copy, as from disk: optimizers load state tensors without copying them
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    rng = torch.get_rng_state()
    ma = a.update(_batch(torch.Generator().manual_seed(9)))
    torch.set_rng_state(rng)
    mb = b.update(_batch(torch.Generator().manual_seed(9)))
    assert ma == mb
    for p, q in zip(a.critic.parameters(), b.critic.parameters()):
        assert torch.equal(p, q)


def test_the_actor_warm_start_clones_the_data_then_hands_over_to_the_critics():
    # Learning, not plumbing: the data's actions are a fixed function of the state; during the warm start
    # the deterministic action must approach it (no Q term), and after it the actor loss reads the critics.
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(11)
    w = torch.randn(3, 2, generator=g)
    obs = torch.randn(256, 3, generator=g)
    batch = {"obs": obs, "actions": 1.6 * torch.tanh(obs @ w), "rewards": torch.zeros(256),
             "next_obs": torch.randn(256, 3, generator=g), "terminated": torch.zeros(256)}
    L = _learner(bc_steps=300, actor_lr=3e-3)
    before = (L.act(obs) - batch["actions"]).pow(2).mean().item()
    for _ in range(300):
        m = L.update(batch)
    after = (L.act(obs) - batch["actions"]).pow(2).mean().item()
    assert after < 0.2 * before
    # the last warm-start step's actor loss is T log pi(a) - log pi(a_data) on that batch
    temp = L.log_temp.exp().item()
    assert m["actor_loss"] < 0 and m["temperature"] == pytest.approx(temp, rel=1e-2)
    plain = _learner(bc_steps=0, actor_lr=3e-3)
    plain.load_state_dict(copy.deepcopy(L.state_dict()))
    L.config.bc_steps = plain.config.bc_steps = 300  # both past the warm start now: the same Q-step
    rng = torch.get_rng_state()
    a = L.update(batch)
    torch.set_rng_state(rng)
    assert a == plain.update(batch)


def test_the_warm_start_leaves_the_critic_step_as_it_is():
    b = _batch(torch.Generator().manual_seed(8))
    warm, cold = _learner(bc_steps=5), _learner()
    torch.manual_seed(3)
    warm.update(b)
    torch.manual_seed(3)
    cold.update(b)
    for p, q in zip(warm.critic.parameters(), cold.critic.parameters()):
        assert torch.equal(p, q)
    assert not all(torch.equal(p, q) for p, q in zip(warm.actor.parameters(), cold.actor.parameters()))


def test_act_returns_env_units_inside_bounds():
    L = CQLSACLearner(3, [-2.0, 0.0], [2.0, 10.0], CQLSACConfig(n_critics=2, hidden_sizes=(8,), precision="fp32"))
    a = L.act(torch.randn(50, 3) * 10)
    assert a.shape == (50, 2)
    assert (a[:, 0] >= -2).all() and (a[:, 0] <= 2).all() and (a[:, 1] >= 0).all() and (a[:, 1] <= 10).all()


def test_config_rejects_bad_values():
    for bad in (dict(n_critics=0), dict(precision="fp8"), dict(actor_reduction="max"), dict(critic_lr=0.0),
                dict(conservative_weight=-1.0), dict(target_reduction="mean"), dict(bc_steps=-1)):
        with pytest.raises(ValueError):
            CQLSACConfig(**bad)
