"""The learner's side of UGES's probe: the ensemble's uncertainty on transitions it has not trained on yet.

:mod:`uges_cli.sampling` decides without seeing networks; samplers that decide on
the data they are about to learn from (UGES's ``detrended`` and ``quantile`` rules) are handed a
probe, ``probe(indices) -> Uncertainty``, made here from a learner and the
replay data. It runs the critics once on the transitions' (s, a), without
touching any random state, so a run with a probe trains exactly as it would
have on the same batches. A discrete-CQL learner keeps that forward pass
(``DiscreteCQLLearner.probe_q_values``) and trains on it when the candidate
becomes the batch, so the probe costs no forward pass of its own.
"""

from __future__ import annotations

import numpy as np
import torch

from uges_cli.algos.cql import ensemble_sigma
from uges_cli.algos.qrdqn import gather_actions
from uges_cli.sampling import Probe, Uncertainty


def make_probe(learner, data, keep_pass: bool = True) -> Probe:
    """A probe over ``data`` (:class:`~uges_cli.data.replay.ReplayData`) for a discrete-CQL or CQL-SAC learner.

    The probe returns the batch means of sigma (population std over the M members
    of Q(s, a)) and of |ensemble-mean Q(s, a)|, as one host sync. ``keep_pass=False``:
    a discrete learner's forward pass is not kept for its next update (a learner
    trained in a group, :mod:`uges_cli.algos.cql_group`, never reads it).
    """
    discrete = not torch.is_floating_point(data.actions)
    q_of = getattr(learner, "probe_q_values", learner.q_values) if keep_pass else learner.q_values

    @torch.no_grad()
    def probe(idx: np.ndarray) -> Uncertainty:
        i = torch.as_tensor(idx, device=data.device)
        obs = data.observations[data.obs_index[i]]
        actions = data.actions[i]
        if discrete:
            q_all = q_of(obs)  # [M, B, A]
            q = gather_actions(q_all, actions.long())  # [M, B]
        else:
            q = learner.q_values(obs, actions)  # [M, B]
        q = q.float()
        sigma, q_abs = torch.stack([ensemble_sigma(q).mean(), q.mean(dim=0).abs().mean()]).tolist()
        return Uncertainty(sigma=sigma, q_abs=q_abs)

    return probe
