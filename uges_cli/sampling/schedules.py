"""Where a matched control puts a UGES run's expert batches: steps chosen without looking at any signal.

Each function returns a boolean ``[total_steps]`` array with exactly
``n_expert_batches`` True entries (the 0-based steps that take a whole D_H batch),
built from its arguments alone, so a resumed run rebuilds the same one.

- ``random`` (``--sampler shuffled``): uniform random steps, seeded.
- ``front-loaded`` (``--sampler schedule --schedule front-loaded``): the first N
  steps. The far end of "expert data while the ensemble is most uncertain":
  every expert batch before any D_SOA batch.
- ``decaying`` (``--sampler schedule --schedule decaying``): a density that falls
  linearly from the first step to zero at the end of the run (weight
  ``(T - t) / T`` at step t). Linear rather than exponential because it reaches
  zero at the run's end with no rate to choose. The N steps are placed by
  systematic sampling of that density (one seeded offset): as even as a density
  allows, so two seeds differ only by where in each interval the batch falls.
  Where N > T / 2 the density would exceed one batch per step at the start: those
  steps all take D_H and the rest of the density is rescaled (water-filling).

Source: issue 26, part C ("the control that isolates timing"): the same number of
expert batches as a given UGES run, on a schedule unrelated to the signal.
"""

from __future__ import annotations

import numpy as np

from uges_cli.errors import UsageError

#: ``--schedule`` values (``random`` is ``--sampler shuffled``'s placement, not an option value).
SCHEDULES = ("front-loaded", "decaying")
KINDS = ("random", *SCHEDULES)


def _check(n_expert_batches: int, total_steps: int) -> None:
    if total_steps < 1:
        raise UsageError(f"a timing control needs a positive number of steps, got {total_steps}")
    if not 0 <= n_expert_batches <= total_steps:
        raise UsageError(f"a timing control needs 0..{total_steps} expert batches, got {n_expert_batches}")


def random_steps(seed: int, n_expert_batches: int, total_steps: int) -> np.ndarray:
    """N uniform random steps out of T; a generator of its own, apart from the sampler's batch draws."""
    gen = np.random.Generator(np.random.PCG64([seed, 0x5EED]))
    out = np.zeros(total_steps, dtype=bool)
    out[gen.choice(total_steps, size=n_expert_batches, replace=False)] = True
    return out


def front_loaded_steps(n_expert_batches: int, total_steps: int) -> np.ndarray:
    """The first N steps."""
    out = np.zeros(total_steps, dtype=bool)
    out[:n_expert_batches] = True
    return out


def linear_inclusion(n_expert_batches: int, total_steps: int) -> np.ndarray:
    """``[T]`` per-step probability of an expert batch, proportional to ``T - t``, capped at 1, summing to N."""
    n, T = n_expert_batches, total_steps
    w = (T - np.arange(T)) / T  # decreasing, so the capped steps are the first j
    suffix = np.concatenate([np.cumsum(w[::-1])[::-1], [0.0]])  # suffix[j] = sum of w[j:]
    j = np.arange(min(n, T - 1) + 1)
    c = (n - j) / suffix[j]
    # the fewest saturated steps j for which the rest, scaled by c_j, stays at or below 1 per step
    first = int(j[np.flatnonzero(c * w[j] <= 1.0 + 1e-12)[0]]) if n < T else T
    p = np.ones(T)
    if first < T:
        p[first:] = np.minimum(1.0, (n - first) / suffix[first] * w[first:])
    return p


def decaying_steps(seed: int, n_expert_batches: int, total_steps: int) -> np.ndarray:
    """N steps with a density falling linearly to zero (:func:`linear_inclusion`), systematically sampled."""
    n = n_expert_batches
    if n == 0:
        return np.zeros(total_steps, dtype=bool)
    cum = np.cumsum(linear_inclusion(n, total_steps))
    cum *= n / cum[-1]
    u = float(np.random.Generator(np.random.PCG64([seed, 0xDECA])).random())
    edges = np.floor(np.concatenate([[0.0], cum]) + u)
    out = np.diff(edges) > 0
    # Rounding can leave one step short or over (a capped step's increment a hair above 1):
    # the count must be N exactly, so the earliest free steps fill in, or the latest go.
    short = n - int(out.sum())
    if short > 0:
        out[np.flatnonzero(~out)[:short]] = True
    elif short < 0:
        out[np.flatnonzero(out)[short:]] = False
    return out


def expert_steps(kind: str, seed: int, n_expert_batches: int, total_steps: int) -> np.ndarray:
    """The placement ``kind`` (one of :data:`KINDS`) of N expert batches over T steps.

    Raises:
        UsageError: an unknown kind, T < 1, or N outside 0..T.
    """
    _check(n_expert_batches, total_steps)
    if kind == "random":
        return random_steps(seed, n_expert_batches, total_steps)
    if kind == "front-loaded":
        return front_loaded_steps(n_expert_batches, total_steps)
    if kind == "decaying":
        return decaying_steps(seed, n_expert_batches, total_steps)
    raise UsageError(f"--schedule must be one of {', '.join(SCHEDULES)}, got {kind!r}")
