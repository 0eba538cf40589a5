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
