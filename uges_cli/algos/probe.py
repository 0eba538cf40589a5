"""The learner's side of UGES's probe: the ensemble's uncertainty on transitions it has not trained on yet.

:mod:`uges_cli.sampling` decides without seeing networks; samplers that decide on
the data they are about to learn from (UGES's ``detrended`` and ``quantile`` rules) are handed a
probe, ``probe(indices) -> Uncertainty``, made here from a learner and the
replay data. It runs the critics once on the transitions' (s, a), without
touching any random state, so a run with a probe trains exactly as it would
have on the same batches. A discrete-CQL learner keeps that forward pass
(``DiscreteCQLLearner.probe_q_values``) and trains on it when the candidate
becomes the batch, so the probe costs no forward pass of its own.

The same probe measures each transition's spread at the policy's action
(``probe.per_transition(indices) -> [n]``) for the per-transition sampler
(:mod:`uges_cli.sampling.per_transition`).
"""

from __future__ import annotations

import numpy as np
import torch

from uges_cli.algos.cql import ensemble_sigma
from uges_cli.algos.qrdqn import gather_actions
from uges_cli.sampling import Uncertainty

#: Elements of observation (rows x features) per chunk of :meth:`EnsembleProbe.per_transition`, and the
#: most rows: the chunk's activations stay a few tens of MB whatever the pool's size.
CHUNK_ELEMENTS = 1 << 20
CHUNK_ROWS = 1024


class EnsembleProbe:
    """The learner's uncertainty on transitions of ``data``, without training on them.

    Called, ``probe(indices) -> Uncertainty``: the batch means of sigma (population std
    over the M members of Q(s, a) at the dataset's actions) and of |ensemble-mean Q(s, a)|,
    as one host sync (UGES's probe). :meth:`per_transition`: sigma of each transition at
    the policy's action (the per-transition samplers).
    """

    def __init__(self, learner, data, keep_pass: bool = True):
        self.learner, self.data = learner, data
        self.discrete = not torch.is_floating_point(data.actions)
        self._q_of = getattr(learner, "probe_q_values", learner.q_values) if keep_pass else learner.q_values

    @torch.no_grad()
    def __call__(self, idx: np.ndarray) -> Uncertainty:
        data = self.data
        i = torch.as_tensor(idx, device=data.device)
        obs = data.observations[data.obs_index[i]]
        actions = data.actions[i]
        if self.discrete:
            q_all = self._q_of(obs)  # [M, B, A]
            q = gather_actions(q_all, actions.long())  # [M, B]
        else:
            q = self.learner.q_values(obs, actions)  # [M, B]
        q = q.float()
        sigma, q_abs = torch.stack([ensemble_sigma(q).mean(), q.mean(dim=0).abs().mean()]).tolist()
        return Uncertainty(sigma=sigma, q_abs=q_abs)

    @torch.no_grad()
    def per_transition(self, idx: np.ndarray) -> np.ndarray:
        """sigma_i at the policy's action: the population std over the M members of Q_m(s_i, a*_i).

        a*_i is the greedy action of the ensemble-mean Q (discrete CQL, as ``learner.act``) or the
        actor's mean action ``tanh(mu)`` (CQL-SAC). Measured in chunks of at most
        :data:`CHUNK_ROWS` rows, so memory stays bounded; never through ``probe_q_values``, so a
        kept forward pass of the next update is left alone. Draws no random numbers.

        Returns:
            ``[len(idx)]`` float32.
        """
        data = self.data
        per_row = max(1, int(np.prod(data.observations.shape[1:])))
        rows = max(1, min(CHUNK_ROWS, CHUNK_ELEMENTS // per_row))
        i_all = torch.as_tensor(np.asarray(idx, dtype=np.int64), device=data.device)
        out = []
        for start in range(0, len(i_all), rows):
            obs = data.observations[data.obs_index[i_all[start:start + rows]]]
            if self.discrete:
                q_all = self.learner.q_values(obs).float()  # [M, b, A]
                q = gather_actions(q_all, q_all.mean(dim=0).argmax(dim=-1))  # [M, b] at the greedy action
            else:
                q = self.learner.q_values(obs, self.learner.act(obs)).float()  # [M, b] at the actor's mean
            out.append(ensemble_sigma(q))
        if not out:
            return np.zeros(0, dtype=np.float32)
        return torch.cat(out).cpu().numpy().astype(np.float32)


def make_probe(learner, data, keep_pass: bool = True) -> EnsembleProbe:
    """A probe over ``data`` (:class:`~uges_cli.data.replay.ReplayData`) for a discrete-CQL or CQL-SAC learner.

    See :class:`EnsembleProbe`. ``keep_pass=False``: a discrete learner's forward pass is not
    kept for its next update (a learner trained in a group, :mod:`uges_cli.algos.cql_group`,
    never reads it).
    """
    return EnsembleProbe(learner, data, keep_pass)
