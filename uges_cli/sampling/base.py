"""The sampler interface and the samplers that need no uncertainty: naive, one pool, ratio.

A sampler knows two index pools, D_SOA and D_H, and answers which transitions the
learner trains on next. It never sees a network: samplers that need the
ensemble's uncertainty get it from the learner, either after the update
(:meth:`Sampler.observe`, the batch just trained on) or before it, through a
*probe* (:data:`Probe`) that :meth:`Sampler.next_batch` may call on candidate
transitions. Every sampler is seeded and resumable (``state_dict`` /
``load_state_dict``, plain JSON-able values).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from uges_cli.errors import UsageError


def rng_state(rng: np.random.Generator) -> str:
    """A generator's state as JSON text (PCG64 states hold 128-bit ints; text keeps them exact)."""
    return json.dumps(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, state: str) -> None:
    """Restore a state written by :func:`rng_state`."""
    rng.bit_generator.state = json.loads(state)


@dataclass(frozen=True)
class Uncertainty:
    """The ensemble's uncertainty about a set of transitions, as the learner measures it.

    Attributes:
        sigma: mean over the transitions of the population std over the M members
            of Q(s, a) (Algorithm 1's sigma; units of Q).
        q_abs: mean over the transitions of |ensemble-mean Q(s, a)| (units of Q),
            so that samplers can judge sigma relative to the size of the values.
    """

    sigma: float
    q_abs: float


#: ``probe(indices) -> Uncertainty``: the learner's uncertainty about the given
#: transitions under the current networks, measured without training on them. The
#: learner's probe (:class:`uges_cli.algos.probe.EnsembleProbe`) also has
#: ``per_transition(indices) -> [n] float32``: each transition's spread at the
#: policy's action, which the per-transition sampler reads.
Probe = Callable[[np.ndarray], Uncertainty]


class Sampler:
    """Base class: uniform batches from index pools.

    Args:
        soa: indices of D_SOA transitions.
        expert: indices of D_H transitions.
        batch_size: transitions per batch.
        seed: seeds the sampler's own generator.

    After each :meth:`next_batch`, ``last_expert_share`` is the expert share of
    that batch and ``last_signal`` / ``last_eps`` the uncertainty signal and
    threshold the decision used (NaN for samplers that use none); the trainer
    logs them per step (:mod:`uges_cli.sampling.decisions`).
    """

    name = "base"
    #: Whether :meth:`next_batch` needs a probe (the learner's uncertainty before the update).
    needs_probe = False

    def __init__(self, soa: np.ndarray, expert: np.ndarray, batch_size: int, seed: int):
        self.soa = np.asarray(soa, dtype=np.int64)
        self.expert = np.asarray(expert, dtype=np.int64)
        self.batch_size = int(batch_size)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.steps = 0
        self.expert_batches = 0.0  # expert share of each batch, summed over batches
        #: expert share of the last batch (0..1)
        self.last_expert_share = 0.0
        self.last_signal = math.nan
        self.last_eps = math.nan

    def _draw(self, pool: np.ndarray, n: int) -> np.ndarray:
        return pool[self.rng.integers(0, len(pool), size=n)]

    def _choose(self, probe: Probe | None) -> tuple[np.ndarray, float]:
        raise NotImplementedError

    def propose(self) -> np.ndarray | None:
        """The candidate transitions the next decision will probe, drawn now; None for a sampler that probes none.

        A trainer that measures the uncertainty of several runs in one pass
        (:mod:`uges_cli.algos.cql_group`) calls this first, then :meth:`next_batch`
        with a probe that returns what it measured on them. The draw is the one
        :meth:`next_batch` would make itself, so the decisions are the same either way.
        """
        return None

    def next_batch(self, probe: Probe | None = None) -> np.ndarray:
        """Indices of the next batch (with replacement, as is usual for offline RL).

        Args:
            probe: the learner's uncertainty on candidate transitions; samplers
                with ``needs_probe`` require it, the others ignore it.
        """
        if self.needs_probe and probe is None:
            raise UsageError(f"sampler {self.name!r} decides on the ensemble's uncertainty before each update, "
                             f"but this trainer gives it no probe")
        idx, share = self._choose(probe)
        self.steps += 1
        self.last_expert_share = share
        self.expert_batches += share
        return idx

    def observe(self, sigma: float) -> None:
        """The ensemble's uncertainty of the batch just trained on. Ignored by most samplers."""

    @property
    def expert_share(self) -> float:
        """Mean share of expert transitions over all batches so far."""
        return self.expert_batches / self.steps if self.steps else 0.0

    def metrics(self) -> dict[str, float]:
        """Sampler facts for the metrics log."""
        return {"expert_share": self.expert_share}

    def state_dict(self) -> dict[str, Any]:
        return {"rng": rng_state(self.rng), "steps": self.steps, "expert_batches": self.expert_batches,
                "last_expert_share": self.last_expert_share}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        set_rng_state(self.rng, state["rng"])
        self.steps = int(state["steps"])
        self.expert_batches = float(state["expert_batches"])
        self.last_expert_share = float(state["last_expert_share"])


class NaiveSampler(Sampler):
    """Uniform over D_SOA and D_H together: the paper's naive mixing baseline."""

    name = "naive"

    def __init__(self, soa, expert, batch_size, seed):
        super().__init__(soa, expert, batch_size, seed)
        self.all = np.concatenate([self.soa, self.expert])
        self._is_expert = np.concatenate([np.zeros(len(self.soa), bool), np.ones(len(self.expert), bool)])

    def _choose(self, probe):
        k = self.rng.integers(0, len(self.all), size=self.batch_size)
        return self.all[k], float(self._is_expert[k].mean())


class SoaOnlySampler(Sampler):
    """Only D_SOA."""

    name = "soa-only"

    def _choose(self, probe):
        return self._draw(self.soa, self.batch_size), 0.0


class ExpertOnlySampler(Sampler):
    """Only D_H."""

    name = "expert-only"

    def _choose(self, probe):
        return self._draw(self.expert, self.batch_size), 1.0


class RatioSampler(Sampler):
    """A fixed share of expert transitions in every batch (``expert_ratio``; RLPD uses 0.5).

    When ``expert_ratio x batch_size`` is not a whole number (a share matched to
    another run, say 0.23 of 32), each batch takes the whole part and one more
    expert transition with probability equal to the fraction, so the long-run
    share is exactly ``expert_ratio``. Whole numbers draw exactly as before.
    """

    name = "ratio"

    def __init__(self, soa, expert, batch_size, seed, expert_ratio: float = 0.5):
        super().__init__(soa, expert, batch_size, seed)
        if not (0.0 <= expert_ratio <= 1.0):
            raise UsageError(f"--expert-ratio must be in [0, 1], got {expert_ratio}")
        self.expert_ratio = float(expert_ratio)
        exact = expert_ratio * batch_size
        self.n_expert = int(round(exact))
        self._fraction = 0.0
        if abs(exact - self.n_expert) > 1e-9:
            self.n_expert = int(math.floor(exact))
            self._fraction = exact - self.n_expert

    def _choose(self, probe):
        n_e = self.n_expert
        if self._fraction and self.rng.random() < self._fraction:
            n_e += 1
        idx = np.concatenate([self._draw(self.expert, n_e), self._draw(self.soa, self.batch_size - n_e)])
        return idx, n_e / self.batch_size
