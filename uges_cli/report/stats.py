"""The statistics of ``uges report``, one definition each, following rliable (Agarwal et al., NeurIPS 2021).

"Deep RL at the Edge of the Statistical Precipice" defines the aggregates the
field reports; this module implements those definitions on numpy, vectorised
over bootstrap replicates (the ``rliable`` package computes the same point
estimates; the tests check both agree where it is installed):

- **IQM**, the interquartile mean: the mean of the middle 50% of all run x task
  scores (``scipy.stats.trim_mean(x, 0.25)``: ``int(0.25 n)`` scores cut at each end).
- **Stratified bootstrap** intervals: each replicate resamples runs with
  replacement *within each task*; the interval is the percentile interval of
  the statistic over replicates. Two groups compared are resampled independently
  (unpaired), or, when their runs are matched one to one (same seed and data),
  with the same rows for both (paired: :func:`aggregate_difference`).
- **Probability of improvement** P(X > Y): per task, the Mann-Whitney U statistic
  over all run pairs divided by ``n m`` (ties count 1/2), averaged over tasks.
- **Performance profiles**: the share of runs with a score above tau (strictly
  greater, as rliable's score distribution), for each tau, with intervals.

Built on these, the two sample-complexity measures, read on evaluations that
exist (no interpolation, so a claim never rests on a value nobody measured):

- **steps to threshold**: the first step of the common evaluation grid at which
  the IQM curve over runs reaches the threshold; the **speed-up** is the ratio of
  two groups' step counts (slow / fast);
- **expert-data multiplier**: the smallest amount of expert data on a sweep at
  which the baseline's IQM score matches a reference's, over the reference amount;

The tests behind verdicts, at ``alpha = 1 - level``, with bootstrap p-values dual
to the percentile intervals (``p < alpha`` exactly when the interval decides so):

- **a difference**: the ``level`` interval of ``agg(x) - agg(y)`` excludes 0;
- **equivalence** (two one-sided tests, TOST): the ``1 - 2 alpha`` interval (90%
  for 95%) lies inside ``+-margin``: the only ground for "no difference";
- **Holm's correction** for a family of comparisons (:func:`holm`); neither test
  passing is "not shown", never "no effect".

Verdict lines claim an effect only where its interval excludes the value of no effect
(:func:`verdict`), and say which of the three outcomes a difference has (:func:`difference_verdict`).

The curve helpers put seeds' curves on one grid, draw the mean curve's bootstrap
band (the figures) and give a curve's area (the AUC of ``scores.csv``).

Score arrays are ``[runs]`` or ``[runs, tasks]``; curves are ``[runs, grid points]``.
Every bootstrap takes a ``seed``, so reports are reproducible.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

DEFAULT_REPS = 2000
DEFAULT_LEVEL = 0.95


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its bootstrap interval (``inf`` marks "not reached")."""

    point: float
    lo: float
    hi: float
    level: float = DEFAULT_LEVEL

    def excludes(self, value: float) -> bool:
        """Whether the interval lies entirely above or below ``value``."""
        return bool(self.lo > value or self.hi < value)

    def text(self, fmt: str = ".2f", unit: str = "", interval: bool = True) -> str:
        """``0.63 [0.55, 0.71]``, or ``0.63`` without the interval (``inf`` written as ``not reached``)."""
        def one(v: float) -> str:
            if math.isnan(v):
                return "n/a"
            return "not reached" if math.isinf(v) else f"{v:{fmt}}{unit}"

        return f"{one(self.point)} [{one(self.lo)}, {one(self.hi)}]" if interval else one(self.point)

    def without_interval(self) -> "Estimate":
        """The point alone (NaN bounds): for fewer than two runs, where a bootstrap has nothing to resample."""
        return Estimate(self.point, math.nan, math.nan, self.level)

    def to_dict(self) -> dict[str, float]:
        return {"point": self.point, "lo": self.lo, "hi": self.hi, "level": self.level}


def _as_matrix(scores) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"scores must be [runs] or [runs, tasks] with at least one run, got shape {x.shape}")
    return x


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    """Percentile interval; no interpolation, so grid values and ``inf`` stay as they are.

    NaN marks a resample where the quantity does not exist (a speed-up where neither
    group reaches the target). Dropping those would condition on the rare resamples
    where it does, so when more of them than one tail's mass ``(1 - level) / 2`` are
    NaN the interval is undefined (NaN, NaN): not measurable, never an effect.
    """
    a = (1.0 - level) / 2.0
    s = np.asarray(samples, dtype=np.float64)
    if np.isnan(s).mean() > a:
        return math.nan, math.nan
    s = s[~np.isnan(s)]
    if np.isinf(s).any():
        return (float(np.quantile(s, a, method="inverted_cdf")), float(np.quantile(s, 1 - a, method="inverted_cdf")))
    return float(np.percentile(s, 100 * a)), float(np.percentile(s, 100 * (1 - a)))


def _stratified_resample(x: np.ndarray, reps: int, rng: np.random.Generator, *more: np.ndarray):
    """``[runs, tasks] -> [reps, runs, tasks]``: runs resampled with replacement within each task.

    Arrays in ``more`` (of ``x``'s shape) get the same draw: one tuple of all.
    """
    n, k = x.shape
    idx = rng.integers(0, n, size=(reps, n, k))
    picked = [a[idx, np.arange(k)[None, None, :]] for a in (x, *more)]
    return tuple(picked) if more else picked[0]


# ------------------------------------------------------------------ aggregates
def iqm(scores, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the 25%-trimmed mean of all scores (``axis=None``) or along ``axis``."""
    x = np.asarray(scores, dtype=np.float64)
    if axis is None:
        x, axis = x.reshape(-1), 0
    x = np.sort(x, axis=axis)
    n = x.shape[axis]
    cut = int(0.25 * n)
    kept = np.take(x, np.arange(cut, n - cut), axis=axis)
    out = kept.mean(axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def _iqm_reps(samples: np.ndarray) -> np.ndarray:
    """IQM over runs x tasks of each replicate: ``[reps, runs, tasks] -> [reps]``."""
    return iqm(samples.reshape(samples.shape[0], -1), axis=1)


AGGREGATES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "iqm": _iqm_reps,
    "mean": lambda s: s.reshape(s.shape[0], -1).mean(axis=1),
    "median": lambda s: np.median(s.reshape(s.shape[0], -1), axis=1),
}


def aggregate(scores, how: str = "iqm", reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
              seed: int = 0) -> Estimate:
    """IQM (or ``mean`` / ``median``) of a score matrix with a stratified bootstrap interval."""
    x = _as_matrix(scores)
    f = AGGREGATES[how]
    point = float(f(x[None])[0])
    boot = f(_stratified_resample(x, reps, np.random.Generator(np.random.PCG64(seed))))
    return Estimate(point, *_interval(boot, level), level)


def _difference_samples(x, y, how: str, reps: int, seed: int, paired: bool) -> tuple[float, np.ndarray]:
    """``agg(x) - agg(y)`` and its ``[reps]`` bootstrap replicates (paired: one draw of rows for both)."""
    x, y = _as_matrix(x), _as_matrix(y)
    if paired and x.shape != y.shape:
        raise ValueError(f"a paired difference needs runs matched one to one, got shapes {x.shape} and {y.shape}")
    f = AGGREGATES[how]
    rng = np.random.Generator(np.random.PCG64(seed))
    if paired:
        xs, ys = _stratified_resample(x, reps, rng, y)  # the same rows for x and y
        boot = f(xs) - f(ys)
    else:
        boot = f(_stratified_resample(x, reps, rng)) - f(_stratified_resample(y, reps, rng))
    return float(f(x[None])[0] - f(y[None])[0]), boot


def aggregate_difference(x, y, how: str = "iqm", reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
                         seed: int = 0, paired: bool = False) -> Estimate:
    """``agg(x) - agg(y)`` with a stratified bootstrap interval.

    Unpaired (the default), ``x`` and ``y`` are resampled independently. Paired,
    row ``i`` of ``x`` and of ``y`` are runs that share what they were drawn
    from (a seed, a data mix, evaluation starts): each replicate draws one set
    of rows for both, so what the pair shares cancels out of the interval.
    """
    point, boot = _difference_samples(x, y, how, reps, seed, paired)
    return Estimate(point, *_interval(boot, level), level)


# ------------------------------------------------- probability of improvement
def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of ``[..., n, tasks]`` against ``[..., m, tasks]``, averaged over tasks -> ``[...]``."""
    gt = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    eq = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (gt + 0.5 * eq).mean(axis=-1)


def probability_of_improvement(x, y, reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
                               seed: int = 0) -> Estimate:
    """P(a run of X scores higher than a run of Y), with independent stratified bootstrap intervals.

    0.5 is no effect; rliable calls an improvement meaningful when the interval's
    lower bound is above 0.5.
    """
    x, y = _as_matrix(x), _as_matrix(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"both score matrices need the same tasks, got {x.shape[1]} and {y.shape[1]}")
    rng = np.random.Generator(np.random.PCG64(seed))
    bx, by = _stratified_resample(x, reps, rng), _stratified_resample(y, reps, rng)
    boot = np.concatenate([_poi(bx[i:i + 250], by[i:i + 250]) for i in range(0, reps, 250)])
    return Estimate(float(_poi(x, y)), *_interval(boot, level), level)


# ------------------------------------------------------ performance profiles
def performance_profile(scores, taus: Sequence[float], reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Share of runs scoring above each tau (averaged over tasks), with interval bounds.

    Returns:
        ``(profile, lo, hi)``, each ``[len(taus)]``.
    """
    x = _as_matrix(scores)
    t = np.asarray(taus, dtype=np.float64)
    point = (x[None, :, :] > t[:, None, None]).mean(axis=(1, 2))
    boot = _stratified_resample(x, reps, np.random.Generator(np.random.PCG64(seed)))
    prof = (boot[:, None, :, :] > t[None, :, None, None]).mean(axis=(2, 3))  # [reps, taus]
    a = (1 - level) / 2
    return point, np.percentile(prof, 100 * a, axis=0), np.percentile(prof, 100 * (1 - a), axis=0)


# ------------------------------------------------------- curves on one grid
def finite_points(steps: Sequence[float], values: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The points of a curve whose value is finite (NaN: not evaluated), as float arrays."""
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    return steps[ok], values[ok]


def align_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Put several seeds' curves on one step grid.

    Args:
        curves: ``(steps [T_i], values [T_i])`` per seed.

    Returns:
        ``grid [T]`` (the union of the steps) and ``values [S, T]``: each seed
        linearly interpolated onto the grid within its own step range, NaN outside
        (never extrapolated, so a run still in progress shortens nothing else).
    """
    if not curves:
        return np.zeros(0), np.zeros((0, 0))
    grid = np.unique(np.concatenate([np.asarray(s, dtype=float) for s, _ in curves]))
    out = np.full((len(curves), len(grid)), np.nan)
    for i, (s, v) in enumerate(curves):
        s, v = finite_points(s, v)
        if len(s) == 0:
            continue
        inside = (grid >= s[0]) & (grid <= s[-1])
        out[i, inside] = np.interp(grid[inside], s, v)
    return grid, out


def common_grid(*groups: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The steps at which every run of every group has a value, and each group's curves there.

    Args:
        groups: ``(grid [T_i], curves [S_i, T_i])`` per group, grids sorted.

    Returns:
        ``(grid [T], [curves [S_i, T] per group])``: the steps in every grid where no
        curve is NaN, so an aggregate over runs at a step never drops a run.
    """
    steps = np.asarray(groups[0][0], dtype=float)
    for g, _ in groups[1:]:
        steps = np.intersect1d(steps, np.asarray(g, dtype=float))
    ok = np.ones(len(steps), dtype=bool)
    out = []
    for g, c in groups:
        c = np.asarray(c, dtype=float)[:, np.searchsorted(np.asarray(g, dtype=float), steps)]
        ok &= np.isfinite(c).all(axis=0)
        out.append(c)
    return steps[ok], [c[:, ok] for c in out]


def nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    """``np.nanmean`` without the warning for all-NaN slices (they stay NaN: no seed has a value there)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def bootstrap_band(
    values: np.ndarray, n_boot: int = DEFAULT_REPS, ci: float = DEFAULT_LEVEL, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean curve and its percentile-bootstrap band over seeds (the curves figures).

    Whole seed curves are resampled with replacement, so the band reflects
    seed-to-seed variation of the curve, not per-step noise; one seed gives a band
    of zero width.

    Args:
        values: ``[S, T]`` seed curves on one grid (NaN where a seed has no value).
        n_boot: resamples; each draws S whole seed curves with replacement.
        ci: confidence level.
        seed: seed of the resampling.

    Returns:
        ``(mean [T], lo [T], hi [T])``.
    """
    values = np.asarray(values, dtype=float)
    mean = nanmean(values, axis=0)
    s = values.shape[0]
    if s <= 1:
        return mean, mean.copy(), mean.copy()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, s, size=(n_boot, s))  # [B, S]
    boot = nanmean(values[idx], axis=1)  # [B, T]
    a = (1 - ci) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lo = np.nanquantile(boot, a, axis=0)
        hi = np.nanquantile(boot, 1 - a, axis=0)
    return mean, lo, hi


def bootstrap_mean_ci(x: Sequence[float], n_boot: int = DEFAULT_REPS, ci: float = DEFAULT_LEVEL,
                      seed: int = 0) -> tuple[float, float, float]:
    """Mean of ``x`` and its percentile-bootstrap interval, as the band of a one-point curve (``scores.csv``)."""
    m, lo, hi = bootstrap_band(np.asarray(x, dtype=float)[:, None], n_boot, ci, seed)
    return float(m[0]), float(lo[0]), float(hi[0])


def area_under_curve(steps: np.ndarray, values: np.ndarray) -> float:
    """Mean value of a curve over its step range (trapezoid rule); the value itself for one point."""
    steps, values = finite_points(steps, values)
    if len(steps) == 0:
        return math.nan
    if len(steps) == 1 or steps[-1] == steps[0]:
        return float(values.mean())
    trap = np.sum((values[1:] + values[:-1]) / 2 * np.diff(steps))
    return float(trap / (steps[-1] - steps[0]))


# ------------------------------------------------------- steps to threshold
def _first_reach(grid: np.ndarray, agg_curves: np.ndarray, target: float) -> np.ndarray:
    """First grid step where each aggregate curve ``[..., grid]`` is >= target (inf if never)."""
    if grid.size == 0:
        return np.full(agg_curves.shape[:-1], np.inf)
    hit = agg_curves >= target
    first = np.argmax(hit, axis=-1)
    return np.where(hit.any(axis=-1), grid[first], np.inf)


def _curve_agg(curves: np.ndarray, how: str) -> np.ndarray:
    """Aggregate over runs (axis -2) of ``[..., runs, grid]``."""
    if how == "iqm":
        return iqm(curves, axis=-2)
    return curves.mean(axis=-2) if how == "mean" else np.median(curves, axis=-2)


def _resample_runs(curves: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    return curves[rng.integers(0, curves.shape[0], size=(reps, curves.shape[0]))]


def first_reach(grid, curves, target: float, how: str = "iqm") -> float:
    """The first grid step at which the aggregate over runs of ``curves [runs, G]`` reaches ``target`` (inf: never)."""
    g = np.asarray(grid, dtype=np.float64)
    return float(_first_reach(g, _curve_agg(np.atleast_2d(np.asarray(curves, dtype=np.float64)), how), target))


def steps_to_threshold(grid, curves, target: float, how: str = "iqm", reps: int = DEFAULT_REPS,
                       level: float = DEFAULT_LEVEL, seed: int = 0) -> Estimate:
    """The first evaluation step at which the aggregate curve reaches ``target``.

    Read on the evaluation grid only (no interpolation between evaluations); the
    interval comes from resampling runs. ``inf`` = not reached within the grid.

    Args:
        grid: ``[G]`` evaluation steps (see :func:`common_grid`). curves: ``[runs, G]`` scores at them.
    """
    g = np.asarray(grid, dtype=np.float64)
    c = np.atleast_2d(np.asarray(curves, dtype=np.float64))
    point = first_reach(g, c, target, how)
    boot = _first_reach(g, _curve_agg(_resample_runs(c, reps, np.random.Generator(np.random.PCG64(seed))), how),
                        target)
    return Estimate(point, *_interval(boot, level), level)


def speedup(grid, fast_curves, slow_curves, target: float, how: str = "iqm", reps: int = DEFAULT_REPS,
            level: float = DEFAULT_LEVEL, seed: int = 0, paired: bool = False) -> Estimate:
    """``steps(slow) / steps(fast)`` to ``target`` on one grid (e.g. naive's over UGES's), with an interval.

    Both step counts are :func:`steps_to_threshold`'s; each group's runs are
    resampled independently, or, ``paired``, row ``i`` of both (matched runs) is
    drawn together, as in :func:`aggregate_difference`. inf when only the slow
    group never reaches the target, 0 when only the fast one never does, NaN when
    neither does and when the fast one is there at step 0 while the slow one gets
    there later (the grid cannot resolve that ratio, and inf would read as "not reached").
    """
    g = np.asarray(grid, dtype=np.float64)
    f = np.atleast_2d(np.asarray(fast_curves, float))
    s = np.atleast_2d(np.asarray(slow_curves, float))
    rng = np.random.Generator(np.random.PCG64(seed))

    def ratio(sf, ss):
        tf, ts = _first_reach(g, _curve_agg(sf, how), target), _first_reach(g, _curve_agg(ss, how), target)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where((tf == 0) & np.isfinite(ts), np.nan, ts / tf)

    point = float(ratio(f, s))
    if paired:
        if f.shape != s.shape:
            raise ValueError(f"a paired speed-up needs runs matched one to one, got shapes {f.shape} and {s.shape}")
        idx = rng.integers(0, f.shape[0], size=(reps, f.shape[0]))  # the same rows for both groups
        boot = ratio(f[idx], s[idx])
    else:
        boot = ratio(_resample_runs(f, reps, rng), _resample_runs(s, reps, rng))
    return Estimate(point, *_interval(boot, level), level)


# ------------------------------------------------------ expert-data multiplier
def data_multiplier(reference_scores, sweep: dict[float, np.ndarray], reference_amount: float,
                    tolerance: float, how: str = "iqm", reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
                    seed: int = 0) -> Estimate:
    """How many times the expert data the baseline needs to match a reference score.

    The reference (e.g. UGES at ``reference_amount`` expert trajectories) scores
    ``R = agg(reference_scores)``; the multiplier is ``k / reference_amount`` for
    the smallest swept amount ``k`` whose baseline score ``agg(sweep[k])`` is at
    least ``R - tolerance``: read on the sweep, no interpolation (so it is an upper
    bound when the smallest amount already matches); inf when no swept amount
    gets there. The interval resamples the runs (seeds, each with its own mix
    draw) of every group independently.

    Args:
        reference_scores: ``[runs]`` the reference group's scores.
        sweep: amount of expert data -> ``[runs]`` the baseline's scores there.
        tolerance: how far below the reference still counts as matching it
            (report it next to the multiplier: the result depends on it).
    """
    amounts = np.array(sorted(sweep), dtype=np.float64)
    rng = np.random.Generator(np.random.PCG64(seed))
    f = AGGREGATES[how]
    ref = _as_matrix(reference_scores)

    def multiplier(ref_agg: np.ndarray, sweep_aggs: np.ndarray) -> np.ndarray:
        ok = sweep_aggs >= (ref_agg[:, None] - tolerance)  # [reps, amounts]
        first = np.argmax(ok, axis=1)
        return np.where(ok.any(axis=1), amounts[first] / reference_amount, np.inf)

    point_sweep = np.array([[f(_as_matrix(sweep[k])[None])[0] for k in amounts]])
    point = float(multiplier(f(ref[None]), point_sweep)[0])
    boot_ref = f(_stratified_resample(ref, reps, rng))
    boot_sweep = np.stack([f(_stratified_resample(_as_matrix(sweep[k]), reps, rng)) for k in amounts], axis=1)
    return Estimate(point, *_interval(multiplier(boot_ref, boot_sweep), level), level)


# ------------------------------------------- tests: a difference, equivalence, Holm
def _share_below(s: np.ndarray, v: float) -> float:
    """The tail ``q`` past which ``np.percentile(s, 100 q)`` is above ``v`` (``s`` sorted, finite).

    The lower bound of a percentile interval with tail mass ``a`` each side lies
    above ``v`` exactly when ``a > q``: ``q`` is where the linearly interpolated
    quantile function of the replicates crosses ``v``, over ``len(s) - 1``.
    """
    n = len(s)
    k = int(np.searchsorted(s, v, side="right"))  # replicates <= v
    if k == 0:
        return 0.0
    if k == n:
        return 1.0
    return ((k - 1) + (v - s[k - 1]) / (s[k] - s[k - 1])) / (n - 1)


def _share_above(s: np.ndarray, v: float) -> float:
    """The tail ``q`` past which ``np.percentile(s, 100 (1 - q))`` is below ``v`` (mirror of :func:`_share_below`)."""
    n = len(s)
    k = int(np.searchsorted(s, v, side="left"))  # replicates < v
    if k == n:
        return 0.0
    if k == 0:
        return 1.0
    return 1.0 - ((k - 1) + (v - s[k - 1]) / (s[k] - s[k - 1])) / (n - 1)


def p_no_difference(samples, value: float = 0.0) -> float:
    """Two-sided bootstrap p-value of "the statistic is ``value``", dual to the percentile interval.

    ``p < alpha`` exactly when the ``1 - alpha`` percentile interval of ``samples``
    excludes ``value``, so a verdict from the p-value and one from the interval agree.
    NaN when a replicate is NaN.
    """
    s = np.sort(np.asarray(samples, dtype=np.float64))
    if np.isnan(s).any() or s.size == 0:
        return math.nan
    return min(1.0, 2.0 * min(_share_below(s, value), _share_above(s, value)))


def p_equivalence(samples, margin: float) -> float:
    """TOST's bootstrap p-value for "the statistic lies within ``+-margin``": the larger one-sided p.

    The two one-sided tests reject "below ``-margin``" and "above ``+margin``" at
    ``alpha`` each exactly when the ``1 - 2 alpha`` percentile interval lies
    inside ``(-margin, margin)`` (the 90% interval for ``alpha = 0.05``); the
    p-value is below ``alpha`` exactly then. NaN when a replicate is NaN.
    """
    s = np.sort(np.asarray(samples, dtype=np.float64))
    if np.isnan(s).any() or s.size == 0:
        return math.nan
    return max(_share_below(s, -margin), _share_above(s, margin))


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values; hypothesis ``i`` is rejected at ``alpha`` when ``adjusted[i] < alpha``.

    Sorted ascending, the ``j``-th smallest p (from 0) is scaled by ``m - j`` and the
    running maximum taken, so the family-wise error rate stays at most ``alpha`` for
    the ``m`` hypotheses. NaN entries (nothing tested) stay NaN and do not count in ``m``.
    """
    p = np.asarray(p_values, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    tested = np.flatnonzero(~np.isnan(p))
    order = tested[np.argsort(p[tested], kind="stable")]
    m = len(order)
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled) if m else scaled
    return out


@dataclass(frozen=True)
class Difference:
    """``agg(x) - agg(y)`` tested both ways: for a difference, and for equivalence within ``+-margin``.

    Attributes:
        estimate: the difference with its interval at ``level`` (the report's 95%).
        equivalence: the same point with the TOST interval, at ``1 - 2 alpha`` (90% for a 95% level).
        margin: the equivalence margin, in the scores' units.
        p: two-sided p-value of "no difference" (below ``alpha`` exactly when ``estimate`` excludes 0).
        p_equivalence: TOST's p-value (below ``alpha`` exactly when ``equivalence`` lies inside ``+-margin``).
        paired: whether matched runs were resampled together.
    """

    estimate: Estimate
    equivalence: Estimate
    margin: float
    p: float
    p_equivalence: float
    paired: bool

    @property
    def alpha(self) -> float:
        """The tests' level: ``1 - level`` of the interval (0.05 for 95%)."""
        return 1.0 - self.estimate.level

    def outcome(self, p: float | None = None, p_equivalence: float | None = None) -> str:
        """``higher``, ``lower``, ``equivalent``, ``not shown`` or ``not measurable`` at ``alpha``.

        ``p`` and ``p_equivalence`` replace the uncorrected p-values (Holm's adjusted
        ones for a comparison in a family). A significant difference wins over
        equivalence: a difference smaller than the margin is still a difference.
        """
        p = self.p if p is None else p
        pe = self.p_equivalence if p_equivalence is None else p_equivalence
        if math.isnan(p) or math.isnan(pe):
            return "not measurable"
        if p < self.alpha:  # the side the interval lies on (an adjusted p < alpha implies the raw one is)
            lo, hi = self.estimate.lo, self.estimate.hi
            return "higher" if lo > 0 or (not hi < 0 and self.estimate.point > 0) else "lower"
        return "equivalent" if pe < self.alpha else "not shown"

    def to_dict(self) -> dict[str, Any]:
        return {"estimate": self.estimate.to_dict(), "equivalence": self.equivalence.to_dict(),
                "margin": self.margin, "p": self.p, "p_equivalence": self.p_equivalence, "paired": self.paired}


def difference_test(x, y, margin: float, how: str = "iqm", reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL,
                    seed: int = 0, paired: bool = False) -> Difference:
    """``agg(x) - agg(y)`` with a test of no difference and an equivalence test (TOST) within ``+-margin``.

    The bootstrap is :func:`aggregate_difference`'s (the same replicates for the
    same seed), paired where row ``i`` of ``x`` and ``y`` are matched runs. At
    ``alpha = 1 - level``: a difference when the ``level`` interval excludes 0;
    equivalence when the ``1 - 2 alpha`` interval lies inside ``(-margin, margin)``;
    otherwise neither is shown.
    """
    if not margin > 0:
        raise ValueError(f"an equivalence margin must be > 0, got {margin}")
    point, boot = _difference_samples(x, y, how, reps, seed, paired)
    tost_level = max(2.0 * level - 1.0, 0.0)
    return Difference(Estimate(point, *_interval(boot, level), level),
                      Estimate(point, *_interval(boot, tost_level), tost_level), float(margin),
                      p_no_difference(boot), p_equivalence(boot, margin), paired)


def difference_verdict(claim: str, d: Difference, subject: str, p: float | None = None,
                       p_equivalence: float | None = None, fmt: str = ".3f") -> str:
    """One line with three outcomes: ``subject`` better/worse (significant), equivalent within the margin, not shown.

    e.g. ``"IQM(uges) - IQM(ratio) = -0.010 [-0.061, 0.040], 90% [-0.050, 0.031] (paired):
    equivalent within +-0.05 (90% interval inside the margin)"``. Given ``p`` and
    ``p_equivalence`` (Holm-adjusted, both), the outcome is read from them and the line says so.
    """
    margin = f"+-{d.margin:.3g}"
    tost = d.equivalence.text(fmt).split(" ", 1)[1]  # its interval alone: the point is the estimate's
    head = f"{claim} = {d.estimate.text(fmt)}, {d.equivalence.level:.0%} {tost} ({'paired' if d.paired else 'unpaired'})"
    outcome = d.outcome(p, p_equivalence)
    holm_p = None if p is None else {"higher": p, "lower": p, "equivalent": p_equivalence}.get(outcome)
    after = f"adjusted p = {holm_p:.3g} after Holm's correction" if holm_p is not None else ""
    if outcome == "not measurable":
        return f"{head}: not measurable (a run without a score)"
    if outcome in ("higher", "lower"):
        pe = d.p_equivalence if p_equivalence is None else p_equivalence
        within = f"; smaller than the {margin} margin" if pe < d.alpha else ""
        why = after or f"{d.estimate.level:.0%} interval excludes 0"
        return f"{head}: {subject} {'better' if outcome == 'higher' else 'worse'} (significant: {why}{within})"
    if outcome == "equivalent":
        return f"{head}: equivalent within {margin} ({after or f'{d.equivalence.level:.0%} interval inside the margin'})"
    corrected = " after Holm's correction" if p is not None else ""
    return f"{head}: not shown (neither a difference nor equivalence within {margin}{corrected})"


# ------------------------------------------------------------------ verdicts
def verdict(claim: str, estimate: Estimate, no_effect: float, fmt: str = ".2f", unit: str = "") -> str:
    """One line that states ``claim`` only if the interval excludes ``no_effect``.

    e.g. ``verdict("UGES beats naive: P(UGES > naive)", poi, 0.5)`` ->
    ``"UGES beats naive: P(UGES > naive) = 0.74 [0.58, 0.88]: supported (95% interval excludes 0.5)"``
    or ``"... = 0.55 [0.38, 0.71]: not shown (95% interval includes 0.5)"``: never "no effect",
    which only an equivalence test can show (:func:`difference_verdict`).
    """
    pct = f"{estimate.level:.0%}"
    head = f"{claim} = {estimate.text(fmt, unit)}"
    if math.isnan(estimate.point) or math.isnan(estimate.lo) or math.isnan(estimate.hi):
        return f"{head}: not measurable (too few runs reach it)"
    if estimate.lo > no_effect:
        return f"{head}: supported ({pct} interval above {no_effect:g})"
    if estimate.hi < no_effect:
        return f"{head}: the opposite holds ({pct} interval below {no_effect:g})"
    return f"{head}: not shown ({pct} interval includes {no_effect:g})"
