"""Batch samplers: which transitions the learner trains on next.

A sampler knows two index pools, D_SOA (sub-optimal agent data) and D_H (human or
expert data), and nothing about networks: after each update the learner hands it
the ensemble's uncertainty ``sigma`` of the batch just trained on
(:meth:`Sampler.observe`), and the sampler answers with the indices of the next
batch (:meth:`Sampler.next_batch`). Samplers are seeded and resumable through
``state_dict`` / ``load_state_dict``; no torch is imported here.

Samplers (``--sampler``):

- ``naive``: uniform over the whole mixed dataset (the paper's baseline).
- ``uges``: Algorithm 1 of the paper, see :class:`UgesSampler`.
- ``soa-only``, ``expert-only``: one pool only.
- ``ratio``: a fixed share of expert transitions in every batch (0.5 is RLPD's
  symmetric sampling).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from uges_cli.errors import UsageError

SAMPLERS = ("naive", "uges", "soa-only", "expert-only", "ratio")


def _rng_state(rng: np.random.Generator) -> str:
    # PCG64 states hold 128-bit ints; JSON text keeps them exact and checkpoint-safe.
    return json.dumps(rng.bit_generator.state)


def _set_rng_state(rng: np.random.Generator, state: str) -> None:
    rng.bit_generator.state = json.loads(state)


class Sampler:
    """Base class: uniform batches from one pool of transition indices.

    Args:
        soa: indices of D_SOA transitions.
        expert: indices of D_H transitions.
        batch_size: transitions per batch.
        seed: seeds the sampler's own generator.
    """

    name = "base"

    def __init__(self, soa: np.ndarray, expert: np.ndarray, batch_size: int, seed: int):
        self.soa = np.asarray(soa, dtype=np.int64)
        self.expert = np.asarray(expert, dtype=np.int64)
        self.batch_size = int(batch_size)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.steps = 0
        self.expert_batches = 0.0  # expert share of each batch, summed over batches
        #: expert share of the last batch (0..1)
        self.last_expert_share = 0.0

    def _draw(self, pool: np.ndarray, n: int) -> np.ndarray:
        return pool[self.rng.integers(0, len(pool), size=n)]

    def _choose(self) -> tuple[np.ndarray, float]:
        raise NotImplementedError

    def next_batch(self) -> np.ndarray:
        """Indices of the next batch (with replacement, as is usual for offline RL)."""
        idx, share = self._choose()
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
        return {"rng": _rng_state(self.rng), "steps": self.steps, "expert_batches": self.expert_batches,
                "last_expert_share": self.last_expert_share}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _set_rng_state(self.rng, state["rng"])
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

    def _choose(self):
        k = self.rng.integers(0, len(self.all), size=self.batch_size)
        return self.all[k], float(self._is_expert[k].mean())


class SoaOnlySampler(Sampler):
    """Only D_SOA."""

    name = "soa-only"

    def _choose(self):
        return self._draw(self.soa, self.batch_size), 0.0


class ExpertOnlySampler(Sampler):
    """Only D_H."""

    name = "expert-only"

    def _choose(self):
        return self._draw(self.expert, self.batch_size), 1.0


class RatioSampler(Sampler):
    """A fixed share of expert transitions in every batch (``expert_ratio``; RLPD uses 0.5)."""

    name = "ratio"

    def __init__(self, soa, expert, batch_size, seed, expert_ratio: float = 0.5):
        super().__init__(soa, expert, batch_size, seed)
        if not 0.0 <= expert_ratio <= 1.0:
            raise UsageError(f"--expert-ratio must be in [0, 1], got {expert_ratio}")
        self.n_expert = int(round(expert_ratio * batch_size))

    def _choose(self):
        n_e = self.n_expert
        idx = np.concatenate([self._draw(self.expert, n_e), self._draw(self.soa, self.batch_size - n_e)])
        return idx, n_e / self.batch_size


@dataclass
class Threshold:
    """UGES's threshold eps: a fixed positive number, or ``auto``.

    ``auto`` compares sigma with its own running mean (an exponential moving
    average with half-life ``halflife`` steps) times ``scale``: an expert batch
    comes when the ensemble is more uncertain than it has recently been. It needs
    no per-task tuning because it follows sigma's scale, which depends on the
    reward scale, gamma and the stage of training (the paper's eps=16 was tuned
    for dense MuJoCo returns and means nothing for Monolith's 0/1 reward).
    """

    value: float | None = None  # None = auto
    scale: float = 1.0
    halflife: float = 1000.0

    @classmethod
    def parse(cls, text: str | float, scale: float = 1.0, halflife: float = 1000.0) -> "Threshold":
        """``"auto"`` or a positive number.

        Raises:
            UsageError: anything else.
        """
        if isinstance(text, str) and text.strip().lower() == "auto":
            if not (scale > 0 and math.isfinite(scale)):
                raise UsageError(f"--threshold-scale must be a positive number, got {scale}")
            return cls(None, scale, halflife)
        try:
            v = float(text)
        except (TypeError, ValueError):
            raise UsageError(f"--threshold must be 'auto' or a positive number, got {text!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise UsageError(f"--threshold must be 'auto' or a positive number, got {text!r}")
        return cls(v, scale, halflife)

    def describe(self) -> str:
        if self.value is None:
            return f"auto (sigma > {self.scale:g} x its running mean, half-life {self.halflife:g} steps)"
        return f"{self.value:g}"


class UgesSampler(Sampler):
    """Uncertainty-Guided Expert Sampling, Algorithm 1 of Kumar & Kuzovkin (2022).

    Each step, the ensemble's spread sigma of Q(s, a) is compared with a threshold
    eps: ``sigma < eps`` -> the next batch comes from D_SOA, otherwise from D_H.

    Choices the paper leaves open, made here:

    - *Where sigma is measured*: on the (s, a) pairs of the batch just trained on,
      taken from the forward pass the critic loss already made (no extra forward).
      The learner reports the batch mean of the per-sample sigma.
    - *Std, not variance*: sigma is the population standard deviation over the M
      members of each member's Q(s, a) (for QR critics, the mean over quantiles),
      exactly Algorithm 1's sigma = sqrt(sigma^2); it has the units of Q.
    - *eps's scale*: a fixed eps is in units of Q, so it depends on the task's
      reward scale; ``--threshold auto`` (the default) is relative to sigma's
      running mean, see :class:`Threshold`.
    - *Before any sigma is known* (the first step), the batch comes from D_H: at
      the start the ensemble is untrained and its uncertainty is highest.
    """

    name = "uges"

    def __init__(self, soa, expert, batch_size, seed, threshold: Threshold | None = None):
        super().__init__(soa, expert, batch_size, seed)
        self.threshold = threshold or Threshold()
        self.sigma: float | None = None
        self.sigma_ema: float | None = None
        self._ema_weight = 0.0  # bias correction for the EMA's start

    @property
    def eps(self) -> float | None:
        """The threshold in force for the next decision."""
        if self.threshold.value is not None:
            return self.threshold.value
        return None if self.sigma_ema is None else self.threshold.scale * self.sigma_ema

    def observe(self, sigma: float) -> None:
        sigma = float(sigma)
        if not math.isfinite(sigma):
            return
        self.sigma = sigma
        decay = 0.5 ** (1.0 / self.threshold.halflife)
        prev = 0.0 if self.sigma_ema is None else self.sigma_ema * self._ema_weight
        self._ema_weight = decay * self._ema_weight + (1 - decay)
        self.sigma_ema = (decay * prev + (1 - decay) * sigma) / self._ema_weight

    def wants_expert(self) -> bool:
        """Algorithm 1's test: sigma >= eps (or no sigma yet)."""
        eps = self.eps
        if self.sigma is None or eps is None:
            return True
        return self.sigma >= eps

    def _choose(self):
        if self.wants_expert():
            return self._draw(self.expert, self.batch_size), 1.0
        return self._draw(self.soa, self.batch_size), 0.0

    def metrics(self) -> dict[str, float]:
        out = super().metrics()
        out["eps"] = float("nan") if self.eps is None else float(self.eps)
        return out

    def state_dict(self) -> dict[str, Any]:
        s = super().state_dict()
        s.update(sigma=self.sigma, sigma_ema=self.sigma_ema, ema_weight=self._ema_weight)
        return s

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sigma = state["sigma"]
        self.sigma_ema = state["sigma_ema"]
        self._ema_weight = float(state["ema_weight"])


def make_sampler(
    name: str,
    soa: np.ndarray,
    expert: np.ndarray,
    batch_size: int,
    seed: int,
    threshold: Threshold | None = None,
    expert_ratio: float = 0.5,
) -> Sampler:
    """Build the sampler ``name`` over the two pools.

    Raises:
        UsageError: unknown sampler, or a pool it needs is empty.
    """
    if name not in SAMPLERS:
        raise UsageError(f"unknown sampler {name!r} (known: {', '.join(SAMPLERS)})")
    needs_soa = name in ("naive", "uges", "soa-only", "ratio")
    needs_expert = name in ("uges", "expert-only", "ratio")
    if name == "naive" and len(soa) + len(expert) == 0:
        raise UsageError("the dataset has no transitions")
    if needs_soa and name != "naive" and len(soa) == 0:
        raise UsageError(f"--sampler {name} needs D_SOA transitions (episodes with role 'soa'), the dataset has none")
    if needs_expert and len(expert) == 0:
        raise UsageError(
            f"--sampler {name} needs D_H transitions (episodes with role 'expert'), the dataset has none")
    if name == "naive":
        return NaiveSampler(soa, expert, batch_size, seed)
    if name == "soa-only":
        return SoaOnlySampler(soa, expert, batch_size, seed)
    if name == "expert-only":
        return ExpertOnlySampler(soa, expert, batch_size, seed)
    if name == "ratio":
        return RatioSampler(soa, expert, batch_size, seed, expert_ratio)
    return UgesSampler(soa, expert, batch_size, seed, threshold)
