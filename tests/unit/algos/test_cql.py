"""Discrete CQL: the penalty, sigma, and the learner (update, act, uncertainty, checkpoints)."""

import dataclasses
import io
import math

import pytest
import torch

from uges_cli.algos import (
    DiscreteCQLConfig,
    DiscreteCQLLearner,
    discrete_cql_penalty,
    ensemble_sigma,
)

SMALL = dict(n_quantiles=8, hidden_sizes=(32, 32))


pytestmark = pytest.mark.usefixtures("one_thread")


def random_batch(obs_shape=(7,), b=16, n_actions=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    if len(obs_shape) == 3:
        obs = torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g)
        next_obs = torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g)
    else:
        obs = torch.randn(b, *obs_shape, generator=g)
        next_obs = torch.randn(b, *obs_shape, generator=g)
    return {
        "obs": obs,
        "actions": torch.randint(0, n_actions, (b,), generator=g),
        "rewards": torch.rand(b, generator=g),
        "next_obs": next_obs,
        "terminated": (torch.rand(b, generator=g) < 0.2).float(),
    }


def test_cql_penalty_hand_computed():
    q = torch.tensor([[1.0, 2.0], [0.0, 0.0]])  # [B=2, A=2]
    actions = torch.tensor([1, 0])
    per_sample = [math.log(math.e + math.e ** 2) - 2.0, math.log(2.0)]
    got = discrete_cql_penalty(q, actions, reduction="none")
    assert got.tolist() == pytest.approx(per_sample)
    assert discrete_cql_penalty(q, actions).item() == pytest.approx(sum(per_sample) / 2)
    # ensemble: [M=2, B=2, A=2]; "member" is each member's batch mean
    q2 = torch.stack([q, q + torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]])])
    member = discrete_cql_penalty(q2, actions, reduction="member")
    second = [per_sample[0], math.log(1.0 + 3.0)]
    assert member.tolist() == pytest.approx([sum(per_sample) / 2, sum(second) / 2])
    assert discrete_cql_penalty(q2, actions).item() == pytest.approx(member.mean().item())
    with pytest.raises(ValueError):
        discrete_cql_penalty(q, actions, reduction="sum")


def test_ensemble_sigma_is_population_std():
    q = torch.tensor([[1.0, 0.0], [3.0, 0.0], [5.0, 3.0]])  # [M=3, B=2]
    mean = q.mean(0)
    expected = ((q - mean) ** 2).mean(0).sqrt()
    torch.testing.assert_close(ensemble_sigma(q), expected)
    assert ensemble_sigma(q[:1]).tolist() == [0.0, 0.0]


def test_default_config_is_the_papers_monolith_setup():
    cfg = DiscreteCQLConfig()
    assert (cfg.n_critics, cfg.n_quantiles, cfg.lr, cfg.gamma) == (10, 200, 1e-4, 0.99)
    assert cfg.alpha == 4.0 and cfg.target_update_interval == 500
    with pytest.raises(ValueError):
        DiscreteCQLConfig(n_critics=0)


@pytest.mark.parametrize("m", [1, 4])
def test_update_returns_finite_metrics_and_sigma(m):
    learner = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=m, **SMALL))
    metrics = learner.update(random_batch())
    assert set(metrics) == {"loss", "td_loss", "cql_loss", "q_mean", "sigma"}
    assert all(isinstance(v, float) and math.isfinite(v) for v in metrics.values())
    assert metrics["loss"] == pytest.approx(metrics["td_loss"] + DiscreteCQLConfig().alpha * metrics["cql_loss"],
                                            rel=1e-5)
    if m == 1:
        assert metrics["sigma"] == 0.0
    else:
        assert metrics["sigma"] > 0.0
    assert learner.num_updates == 1


def test_sigma_metric_is_spread_of_q_data_from_the_forward_pass():
    learner = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=5, **SMALL))
    batch = random_batch()
    before = learner.uncertainty(batch["obs"], batch["actions"])  # [B], pre-update params
    assert before.shape == (16,) and (before > 0).all()
    q = learner.q_values(batch["obs"]).gather(-1, batch["actions"].expand(5, 16)[..., None])
    torch.testing.assert_close(before, q.squeeze(-1).std(0, correction=0))
    metrics = learner.update(batch)
    assert metrics["sigma"] == pytest.approx(before.mean().item(), rel=1e-5)
    single = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=1, **SMALL))
    assert single.uncertainty(batch["obs"], batch["actions"]).tolist() == [0.0] * 16


@pytest.mark.parametrize("enc", ["per_member", "shared"])
def test_update_on_images(enc):
    cfg = DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(16,), image_encoder=enc)
    learner = DiscreteCQLLearner((2, 48, 48), 4, cfg)
    metrics = learner.update(random_batch((2, 48, 48), b=4))
    assert all(math.isfinite(v) for v in metrics.values()) and metrics["sigma"] > 0


def test_act_is_greedy_on_ensemble_mean():
    learner = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=3, **SMALL))
    obs = random_batch()["obs"]
    actions = learner.act(obs)
    assert actions.shape == (16,) and actions.dtype == torch.int64
    assert torch.equal(actions, learner.q_values(obs).mean(0).argmax(-1))


def test_alpha_zero_is_plain_qrdqn_with_nstep_discount():
    cfg = DiscreteCQLConfig(n_critics=2, alpha=0.0, **SMALL)
    learner = DiscreteCQLLearner((7,), 4, cfg)
    batch = random_batch()
    batch["discount"] = torch.full((16,), 0.99 ** 3)
    metrics = learner.update(batch)
    assert metrics["loss"] == pytest.approx(metrics["td_loss"])
    assert metrics["cql_loss"] > 0  # still reported


def test_double_q_and_single_quantile_variants_update():
    for cfg in (DiscreteCQLConfig(n_critics=2, double_q=True, **SMALL),
                DiscreteCQLConfig(n_critics=2, n_quantiles=1, hidden_sizes=(16,)),
                DiscreteCQLConfig(n_critics=2, max_grad_norm=1.0, **SMALL)):
        metrics = DiscreteCQLLearner((7,), 4, cfg).update(random_batch())
        assert all(math.isfinite(v) for v in metrics.values())


def test_members_train_independently():
    """Perturbing members 1 and 2 (online and target) leaves member 0's update unchanged."""
    cfg = DiscreteCQLConfig(n_critics=3, **SMALL)
    a = DiscreteCQLLearner((7,), 4, cfg)
    b = DiscreteCQLLearner((7,), 4, cfg)
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        for net in (b.critic, b.target):
            for p in net.parameters():
                p[1:] += torch.randn_like(p[1:])
    batch = random_batch()
    for _ in range(3):
        a.update(batch)
        b.update(batch)
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters()):
        torch.testing.assert_close(pa[0], pb[0], rtol=1e-6, atol=1e-7)
        assert not torch.allclose(pa[1], pb[1])


def test_target_network_sync_interval():
    cfg = DiscreteCQLConfig(n_critics=2, target_update_interval=3, **SMALL)
    learner = DiscreteCQLLearner((7,), 4, cfg)
    batch = random_batch()

    def same():
        return all(torch.equal(p, t) for p, t in zip(learner.critic.parameters(),
                                                     learner.target.parameters()))

    assert same()
    learner.update(batch)
    learner.update(batch)
    assert not same()
    learner.update(batch)
    assert same()
    assert not any(p.requires_grad for p in learner.target.parameters())


def test_state_dict_round_trip_with_weights_only():
    cfg = DiscreteCQLConfig(n_critics=3, **SMALL)
    a = DiscreteCQLLearner((7,), 4, cfg)
    batches = [random_batch(seed=s) for s in range(4)]
    for bt in batches[:2]:
        a.update(bt)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    b = DiscreteCQLLearner((7,), 4, dataclasses.replace(cfg, seed=123))
    b.load_state_dict(state)
    assert b.num_updates == 2
    obs = batches[0]["obs"]
    assert torch.equal(a.q_values(obs), b.q_values(obs))
    for bt in batches[2:]:  # training continues identically (optimizer state included)
        assert a.update(bt) == b.update(bt)
    for pa, pb in zip(a.target.parameters(), b.target.parameters()):
        assert torch.equal(pa, pb)


def test_checkpoint_loads_across_impls():
    a = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=3, impl="batched", **SMALL))
    b = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=3, impl="loop", **SMALL))
    b.load_state_dict(a.state_dict())
    obs = random_batch()["obs"]
    torch.testing.assert_close(a.q_values(obs), b.q_values(obs), rtol=1e-5, atol=1e-6)


# Two states, two actions, gamma 0.9 (a tiny chain):
#   s0 --a0--> s1 (r 0)    s0 --a1--> end (r 0.5)
#   s1 --a0--> end (r 1)   s1 --a1--> s0 (r 0)
# Q*(s1,a0) = 1, Q*(s0,a0) = 0.9, Q*(s0,a1) = 0.5, Q*(s1,a1) = 0.9 * 0.9 = 0.81.
def chain_batch(copies=2):
    s0, s1 = [1.0, 0.0], [0.0, 1.0]
    rows = [  # obs, action, reward, next_obs, terminated
        (s0, 0, 0.0, s1, 0.0),
        (s0, 1, 0.5, s0, 1.0),
        (s1, 0, 1.0, s1, 1.0),
        (s1, 1, 0.0, s0, 0.0),
    ] * copies
    obs, act, rew, nxt, term = zip(*rows)
    return {"obs": torch.tensor(obs), "actions": torch.tensor(act), "rewards": torch.tensor(rew),
            "next_obs": torch.tensor(nxt), "terminated": torch.tensor(term)}


Q_STAR = torch.tensor([[0.9, 0.5], [1.0, 0.81]])


def test_learns_true_values_on_a_chain():
    # alpha = 0 (plain QR-DQN): with every (s, a) in the data CQL's penalty would pull
    # Q towards the data's action frequencies, away from Q*.
    cfg = DiscreteCQLConfig(n_critics=2, n_quantiles=8, hidden_sizes=(32,), lr=1e-2, gamma=0.9,
                            alpha=0.0, target_update_interval=10, seed=0)
    learner = DiscreteCQLLearner((2,), 2, cfg)
    batch = chain_batch()
    states = torch.eye(2)

    def error():
        return (learner.q_values(states) - Q_STAR).abs().max().item()

    start = error()
    for _ in range(200):
        metrics = learner.update(batch)
    assert error() < 0.05 and error() < start / 5, (start, error())
    assert torch.equal(learner.act(states), torch.tensor([0, 0]))
    assert metrics["sigma"] < 0.05  # members agree once they fit the same data


def test_cql_is_conservative_on_unseen_actions():
    # Data only ever takes a0: the penalty pushes the unseen a1 below it in both states.
    batch = chain_batch()
    keep = batch["actions"] == 0
    batch = {k: v[keep] for k, v in batch.items()}
    cfg = DiscreteCQLConfig(n_critics=2, n_quantiles=8, hidden_sizes=(32,), lr=1e-2, gamma=0.9,
                            alpha=1.0, target_update_interval=10, seed=0)
    learner = DiscreteCQLLearner((2,), 2, cfg)
    for _ in range(100):
        learner.update(batch)
    q = learner.q_values(torch.eye(2)).mean(0)
    assert (q[:, 0] > q[:, 1] + 0.5).all(), q


def test_precision_sets_the_cnn_arithmetic_only_for_images():
    from uges_cli.nets.kernels.precision import cpu_has_fast_bf16

    img = DiscreteCQLLearner((1, 48, 48), 4, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,),
                                                               precision="bf16"))
    assert img.critic.encoder.compute_dtype == torch.bfloat16
    assert img.target.encoder.compute_dtype == torch.bfloat16
    fp32 = DiscreteCQLLearner((1, 48, 48), 4, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,),
                                                                precision="fp32"))
    assert fp32.critic.encoder.compute_dtype == torch.float32
    auto = DiscreteCQLLearner((1, 48, 48), 4, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,)))
    assert auto.critic.encoder.compute_dtype == (torch.bfloat16 if cpu_has_fast_bf16() else torch.float32)
    with pytest.raises(ValueError, match="precision"):
        DiscreteCQLConfig(precision="fp16")


def test_bf16_image_learner_is_deterministic():
    def run():
        learner = DiscreteCQLLearner((1, 48, 48), 4, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,),
                                                                       precision="bf16"))
        gen = torch.Generator().manual_seed(0)
        for _ in range(3):
            o = torch.randint(0, 256, (16, 1, 48, 48), dtype=torch.uint8, generator=gen)
            learner.update(dict(obs=o[:8], next_obs=o[8:], actions=torch.randint(0, 4, (8,), generator=gen),
                                rewards=torch.rand(8, generator=gen), terminated=torch.zeros(8)))
        return learner.state_dict()["critic"]

    a, b = run(), run()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("obs_shape, precision", [((7,), "auto"), ((1, 48, 48), "fp32"), ((1, 48, 48), "bf16")])
def test_probed_forward_is_reused_with_identical_training(obs_shape, precision):
    """UGES's probe on the batch about to be trained on spares the update its forward pass,
    and training stays bit-identical (also when the probed candidate is not the batch); on images too,
    where the forward pass is most of a step."""
    cfg = DiscreteCQLConfig(n_critics=3, seed=0, target_update_interval=2, precision=precision, **SMALL)
    plain, probed = DiscreteCQLLearner(obs_shape, 4, cfg), DiscreteCQLLearner(obs_shape, 4, cfg)
    calls = []
    probed.critic.register_forward_hook(lambda *_: calls.append(1))
    for step in range(6):
        batch = random_batch(obs_shape, seed=step)
        candidate = batch["obs"] if step % 3 else random_batch(obs_shape, seed=100 + step)["obs"]
        assert torch.equal(probed.probe_q_values(candidate), plain.q_values(candidate))
        calls.clear()
        assert plain.update(batch) == probed.update(batch)
        assert len(calls) == (0 if step % 3 else 1)  # the target's forward is another module
    for a, b in zip(plain.state_dict()["critic"].values(), probed.state_dict()["critic"].values()):
        assert torch.equal(a, b)
    # parameters changed since the probe (here: a checkpoint loaded): not reused
    probed.probe_q_values(batch["obs"])
    probed.load_state_dict(plain.state_dict())
    calls.clear()
    probed.update(batch)
    assert len(calls) == 1
