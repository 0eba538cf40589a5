"""Per-transition sampling by the ensemble's spread at the policy's action (issue 26, part D).

``uncertainty-weighted``: every ``refresh_every`` steps the sampler asks the
learner for sigma_i, the population std over the M members of Q_m(s_i, a*_i), on
every transition i of D_SOA and D_H, where a*_i is the policy's action at s_i (the
greedy action of the ensemble-mean Q for discrete CQL, the actor's mean action
for CQL-SAC), not the dataset's action that UGES probes. Each batch then takes
``ceil(expert_floor x B)`` transitions uniformly from D_H first (the expert
floor), and the rest i.i.d. from the union with

    p_i ∝ exp(z_i / T),   z_i = (sigma_i - mean(sigma)) / std(sigma)   (over the union)

Before the first refresh, and where every sigma_i is equal, the rest is uniform
over the union (naive's draw). A refresh costs one forward pass per transition of
the pool, without autograd: on 20,000 transitions with the Monolith recipes'
critics (M = 5, hidden [128, 128], 32 quantiles) about 40 updates' time on one
CPU thread, so ``refresh_every = 100`` adds about 40% to such a run.

Why standardised and not sigma_i / mean(sigma): both are free of Q's units, but
the standardised score is also free of the level of spread that every transition
shares, which grows and shrinks over training, so one temperature means the same
thing throughout: a transition one pool standard deviation above the mean is
e^(1/T) times as likely as an average one. The ratio to the mean would tie the
sharpness to the coefficient of variation of sigma, which drifts.

Sources and direction. The weighting is this project's design, not a published
method: it is the paper's idea (Kumar & Kuzovkin 2022, Algorithm 1: turn to D_H
where the ensemble disagrees) applied per transition instead of per batch, drawn
the way prioritised replay draws (Schaul et al. 2016: each transition with a
probability that grows with its priority; there the TD error, here the ensemble's
disagreement at the policy's action, through a softmax instead of a power). The
uncertainty-weighting literature mostly goes the *other* way: UWAC (Wu et al. 2021,
"Uncertainty Weighted Actor-Critic for Offline RL") down-weights transitions whose
Q is uncertain (a loss weight beta / Var), because offline the uncertain actions are
the out-of-distribution ones, and SUNRISE (Lee et al. 2021) down-weights Bellman
targets by the ensemble's std. A positive T prioritises uncertain transitions
(train where the ensemble disagrees, UGES's direction); a negative T down-weights
them, UWAC's direction, though as a sampling weight ``exp(-z / |T|)`` rather than
UWAC's weight on the loss.
"""

from __future__ import annotations

import base64
import math
from typing import Any

import numpy as np

from uges_cli.errors import UgesError, UsageError
from uges_cli.sampling.base import Sampler

#: The smallest |--uw-temperature|: below it z / T leaves float64's range for large pools.
MIN_TEMPERATURE = 1e-3


def check_temperature(temperature: float, flag: str = "--uw-temperature") -> None:
    """Raise UsageError unless ``temperature`` is finite with ``|T| >= MIN_TEMPERATURE`` (either sign)."""
    if not (math.isfinite(temperature) and abs(temperature) >= MIN_TEMPERATURE):
        raise UsageError(f"{flag} must be a finite number at least {MIN_TEMPERATURE:g} from 0 (positive: "
                         f"prioritise uncertain transitions, negative: down-weight them), got {temperature}")


def floor_count(expert_floor: float, batch_size: int) -> int:
    """Transitions of each batch drawn from D_H first: ``ceil(expert_floor x batch_size)``, so at least the share.

    A product that is a whole number up to rounding (0.1 x 30) is not pushed to the next one.
    """
    return min(batch_size, int(math.ceil(expert_floor * batch_size - 1e-9)))


def spread_weights(sigma: np.ndarray, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """The standardised spread and the sampling probabilities of a pool.

    Args:
        sigma: ``[n]`` the ensemble's spread on each transition of the pool (finite).
        temperature: T; positive favours high spread, negative low spread.

    Returns:
        ``(z, p)``: ``z [n]`` sigma standardised over the pool (all 0 when sigma is
        constant), ``p [n]`` float64 probabilities ``∝ exp(z / T)``, summing to 1.
    """
    s = np.asarray(sigma, dtype=np.float64)
    sd = s.std()
    z = (s - s.mean()) / sd if sd > 0 else np.zeros_like(s)
    logits = z / temperature
    w = np.exp(logits - logits.max())  # the largest weight is 1: no overflow
    return z, w / w.sum()


def _encode(a: np.ndarray) -> str:
    """A float32 array as base64 text: exact and about a quarter of JSON's list of floats."""
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


def _decode(text: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype="<f4").astype(np.float32)


class UncertaintyWeightedSampler(Sampler):
    """``uncertainty-weighted``: transitions drawn by the ensemble's spread at the policy's action.

    See the module docstring for the weights and their sources. The spread is read
    through the probe's ``per_transition(indices) -> [n]`` (:mod:`uges_cli.algos.probe`)
    at steps ``refresh_every, 2 refresh_every, ...``, before that step's draw (so
    on the networks after exactly that many updates). The spread of the last refresh
    is part of the state, so a resumed run draws with the weights the networks of
    that refresh gave, as an uninterrupted run does.

    ``last_signal`` is the mean z of the batch's weighted draws (how far above the
    pool's average spread the sampler went; NaN before the first refresh).

    Args:
        temperature: T of ``exp(z / T)``; ``|T| >= MIN_TEMPERATURE``.
        expert_floor: at least this share of every batch comes from D_H.
        refresh_every: steps between two measurements of the spread.
    """

    name = "uncertainty-weighted"
    needs_probe = True

    def __init__(self, soa, expert, batch_size, seed, temperature: float = 1.0, expert_floor: float = 0.1,
                 refresh_every: int = 100):
        super().__init__(soa, expert, batch_size, seed)
        check_temperature(float(temperature))
        if not 0.0 <= expert_floor <= 1.0:
            raise UsageError(f"--expert-floor must be a share in [0, 1], got {expert_floor}")
        if int(refresh_every) < 1:
            raise UsageError(f"--uw-refresh-every must be a positive number of steps, got {refresh_every}")
        if len(self.expert) == 0 and expert_floor > 0:
            raise UsageError("--sampler uncertainty-weighted with --expert-floor > 0 needs D_H transitions")
        self.temperature = float(temperature)
        self.expert_floor = float(expert_floor)
        self.refresh_every = int(refresh_every)
        self.n_floor = floor_count(self.expert_floor, self.batch_size)
        self.pool = np.concatenate([self.soa, self.expert])
        self._is_expert = np.concatenate([np.zeros(len(self.soa), bool), np.ones(len(self.expert), bool)])
        self.sigma: np.ndarray | None = None  # [len(pool)] float32, the spread at the last refresh
        self.refreshed_at: int | None = None
        self._z: np.ndarray | None = None
        self._cdf: np.ndarray | None = None
        self._ess = 1.0

    def _set_spread(self, sigma: np.ndarray, step: int) -> None:
        """Weights from the spread measured at ``step``: a pure function of it (a resume recomputes them)."""
        self.sigma, self.refreshed_at = sigma, int(step)
        self._z, p = spread_weights(sigma, self.temperature)
        self._cdf = np.cumsum(p)
        self._cdf[-1] = 1.0
        self._ess = float(1.0 / (len(p) * np.square(p).sum()))

    def _refresh(self, probe) -> None:
        measure = getattr(probe, "per_transition", None)
        if measure is None:
            raise UsageError("--sampler uncertainty-weighted needs the spread of every transition, but this "
                             "trainer's probe measures batches only")
        sigma = np.asarray(measure(self.pool), dtype=np.float32)
        if sigma.shape != self.pool.shape:
            raise ValueError(f"per_transition gave {sigma.shape} values for {len(self.pool)} transitions")
        bad = int((~np.isfinite(sigma)).sum())
        if bad:
            raise UgesError(f"--sampler uncertainty-weighted: the ensemble's spread is not finite on {bad} of "
                            f"{len(sigma)} transitions at step {self.steps} (the critics have diverged)")
        self._set_spread(sigma, self.steps)

    def _choose(self, probe):
        if self.steps and self.steps % self.refresh_every == 0:
            self._refresh(probe)
        floor = self._draw(self.expert, self.n_floor)
        n_rest = self.batch_size - self.n_floor
        if self._cdf is None:
            k = self.rng.integers(0, len(self.pool), size=n_rest)
            self.last_signal = math.nan
        else:
            k = np.minimum(np.searchsorted(self._cdf, self.rng.random(n_rest), side="right"), len(self.pool) - 1)
            self.last_signal = float(self._z[k].mean()) if n_rest else math.nan
        share = (self.n_floor + int(self._is_expert[k].sum())) / self.batch_size
        return np.concatenate([floor, self.pool[k]]), share

    def metrics(self) -> dict[str, float]:
        """Besides the share: the weights' effective sample size as a share of the pool (1: uniform) and the
        pool's mean spread at the last refresh (NaN before it)."""
        out = super().metrics()
        out["uw_ess"] = self._ess
        out["uw_sigma"] = float(self.sigma.mean()) if self.sigma is not None else math.nan
        return out

    def state_dict(self) -> dict[str, Any]:
        s = super().state_dict()
        s.update(sigma=None if self.sigma is None else _encode(self.sigma), refreshed_at=self.refreshed_at,
                 pool_size=len(self.pool))
        return s

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if int(state["pool_size"]) != len(self.pool):
            raise UgesError(f"the sampler state holds the spread of {state['pool_size']} transitions, this "
                            f"dataset's pools have {len(self.pool)}")
        if state["sigma"] is None:
            self.sigma = self.refreshed_at = self._z = self._cdf = None
            self._ess = 1.0
        else:
            self._set_spread(_decode(state["sigma"]), int(state["refreshed_at"]))
