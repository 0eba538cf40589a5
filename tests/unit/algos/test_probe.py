"""The learner's probe: the ensemble's uncertainty on given transitions, with no side effects."""

import numpy as np
import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.algos.probe import make_probe


class _Data:
    """The few ReplayData fields the probe reads: 20 transitions of 7-D states."""

    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.device = torch.device("cpu")
        self.observations = torch.randn(21, 7, generator=g)
        self.obs_index = torch.arange(20)
        self.actions = torch.randint(0, 4, (20,), generator=g)


def _learner(m):
    return DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=m, n_quantiles=8, hidden_sizes=(16, 16), seed=0))


def test_probe_measures_the_ensemble_without_side_effects():
    data, learner = _Data(), _learner(3)
    probe = make_probe(learner, data)
    idx = np.array([0, 3, 5, 5, 19])
    torch.manual_seed(1)
    state = torch.get_rng_state()
    u = probe(idx)
    assert torch.equal(torch.get_rng_state(), state)  # no random state touched
    q = learner.q_values(data.observations[idx]).gather(-1, data.actions[idx].expand(3, -1).unsqueeze(-1))[..., 0]
    assert abs(u.sigma - float(q.std(dim=0, unbiased=False).mean())) < 1e-6  # population std over members
    assert abs(u.q_abs - float(q.mean(dim=0).abs().mean())) < 1e-6
    assert u.sigma > 0 and probe(idx) == u  # deterministic
    assert make_probe(_learner(1), data)(idx).sigma == 0.0  # one critic: no spread


def test_per_transition_is_the_spread_at_the_ensembles_greedy_action(monkeypatch):
    from uges_cli.algos import probe as probe_module

    data, learner = _Data(), _learner(3)
    probe = make_probe(learner, data)
    idx = np.array([4, 0, 19, 4, 7])
    torch.manual_seed(2)
    state = torch.get_rng_state()
    sigma = probe.per_transition(idx)
    assert torch.equal(torch.get_rng_state(), state)  # no random state touched
    assert sigma.dtype == np.float32 and sigma.shape == (5,)
    q = learner.q_values(data.observations[idx])  # [M, B, A]
    greedy = q.mean(dim=0).argmax(dim=-1)
    assert not torch.equal(greedy, data.actions[idx])  # so the dataset's action would give other numbers
    expected = q.gather(-1, greedy.expand(3, -1).unsqueeze(-1))[..., 0].std(dim=0, unbiased=False)
    np.testing.assert_allclose(sigma, expected.numpy(), rtol=1e-6)
    assert sigma[0] == sigma[3] and (sigma > 0).all()
    monkeypatch.setattr(probe_module, "CHUNK_ROWS", 2)  # three chunks: the same numbers, up to the matmuls' rounding
    np.testing.assert_allclose(make_probe(learner, data).per_transition(idx), sigma, rtol=1e-5)
    assert make_probe(_learner(1), data).per_transition(idx).tolist() == [0.0] * 5
    assert make_probe(learner, data).per_transition(np.zeros(0, np.int64)).shape == (0,)


def test_per_transition_leaves_the_kept_forward_pass_alone():
    data, learner = _Data(), _learner(3)
    probe = make_probe(learner, data)
    probe(np.array([1, 2, 3]))  # UGES's probe keeps this pass for the next update
    kept = learner._probed
    assert kept is not None
    probe.per_transition(np.arange(20))
    assert learner._probed is kept


def test_per_transition_of_cql_sac_is_the_spread_at_the_actors_mean_action():
    from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner

    g = torch.Generator().manual_seed(0)
    data = _Data()
    data.observations = torch.randn(13, 3, generator=g)
    data.obs_index = torch.arange(12)
    data.actions = torch.rand(12, 2, generator=g) * 4 - 2
    learner = CQLSACLearner(3, [-2.0, -2.0], [2.0, 2.0], CQLSACConfig(n_critics=4, hidden_sizes=(16, 16),
                                                                       precision="fp32", seed=0))
    idx = np.arange(12)
    state = torch.get_rng_state()
    sigma = make_probe(learner, data).per_transition(idx)
    assert torch.equal(torch.get_rng_state(), state)
    obs = data.observations[idx]
    expected = learner.q_values(obs, learner.act(obs)).std(dim=0, unbiased=False)
    np.testing.assert_allclose(sigma, expected.numpy(), rtol=1e-6)
    at_data = learner.q_values(obs, data.actions).std(dim=0, unbiased=False)
    assert not np.allclose(sigma, at_data.numpy())  # the policy's action, not the dataset's
