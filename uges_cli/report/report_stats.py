"""Statistics of ``uges report``: curves on one grid, bootstrap bands, and the two sample-complexity measures.

Pure numpy on arrays (no runs, no files); :mod:`uges_cli.report.groups` applies it to groups of runs.

**Bands.** A percentile bootstrap over seeds: whole seed curves are resampled with
replacement (``n_boot`` times), so a band reflects seed-to-seed variation of the
curve, not per-step noise. With one seed a band has zero width.

**Speed of learning.** Gradient steps for a mean curve to reach the threshold,
linearly interpolated between the two eval points that bracket the first crossing.
The speed-up is the baseline's steps over UGES's at the same dataset. If UGES gets
there and the baseline never does, the speed-up is only bounded from below (the
baseline's last eval step over UGES's steps). A bootstrap over the seeds of both
groups gives its interval.

**Human-data efficiency.** From a sweep over the amount of expert data, each group
has one score (``auc``: the mean of its mean curve over gradient steps; or
``final``). For UGES at K0 expert trajectories, the baseline needs K*: the smallest
amount at which its score reaches UGES's score minus a tolerance, linearly
interpolated in K between the two sweep points that bracket the crossing. The
multiplier is K*/K0; "not reached" (a lower bound K_max/K0) when the baseline
never matches within the sweep, an upper bound when it already does at the
smallest K.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np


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


def nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    """``np.nanmean`` without the warning for all-NaN slices (they stay NaN: no seed has a value there)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def bootstrap_band(
    values: np.ndarray, n_boot: int = 2000, ci: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean curve and its percentile-bootstrap confidence band over seeds.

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


def bootstrap_mean_ci(x: Sequence[float], n_boot: int = 2000, ci: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """Mean of ``x`` and its percentile-bootstrap interval (zero width for one value)."""
    m, lo, hi = bootstrap_band(np.asarray(x, dtype=float)[:, None], n_boot, ci, seed)
    return float(m[0]), float(lo[0]), float(hi[0])


def bootstrap_auc_ci(
    grid: np.ndarray, values: np.ndarray, n_boot: int = 2000, ci: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean curve's AUC (:func:`area_under_curve`) over seeds.

    Args:
        grid: ``[T]`` steps; values: ``[S, T]`` seed curves on it.

    Returns:
        ``(lo, hi)``; zero width around the AUC for one seed.
    """
    values = np.asarray(values, dtype=float)
    if values.shape[0] <= 1:
        auc = area_under_curve(grid, nanmean(values, 0)) if values.size else math.nan
        return auc, auc
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], size=(n_boot, values.shape[0]))  # [B, S]
    aucs = np.array([area_under_curve(grid, nanmean(values[i], 0)) for i in idx])
    aucs = aucs[np.isfinite(aucs)]
    if len(aucs) == 0:
        return math.nan, math.nan
    a = (1 - ci) / 2
    return float(np.quantile(aucs, a)), float(np.quantile(aucs, 1 - a))


def steps_to_threshold(steps: np.ndarray, values: np.ndarray, threshold: float) -> float | None:
    """Gradient steps at which a curve first reaches ``threshold``.

    Linearly interpolated between the last eval below the threshold and the first
    at or above it (a curve that starts above it reaches it at its first step).
    NaN points are skipped. None if the curve never reaches it.
    """
    steps, values = finite_points(steps, values)
    hits = np.flatnonzero(values >= threshold)
    if len(hits) == 0:
        return None
    i = int(hits[0])
    if i == 0:
        return float(steps[0])
    s0, s1, v0, v1 = steps[i - 1], steps[i], values[i - 1], values[i]
    return float(s0 + (threshold - v0) / (v1 - v0) * (s1 - s0))


def area_under_curve(steps: np.ndarray, values: np.ndarray) -> float:
    """Mean value of a curve over its step range (trapezoid rule); the value itself for one point."""
    steps, values = finite_points(steps, values)
    if len(steps) == 0:
        return math.nan
    if len(steps) == 1 or steps[-1] == steps[0]:
        return float(values.mean())
    trap = np.sum((values[1:] + values[:-1]) / 2 * np.diff(steps))
    return float(trap / (steps[-1] - steps[0]))


@dataclass
class Estimate:
    """A ratio that may be exact, only bounded, or undefined.

    Attributes:
        value: the point estimate (or the bound).
        kind: ``exact``, ``at_least``, ``at_most`` or ``undefined``.
        ci: bootstrap interval ``(lo, hi)`` where computed (``hi`` may be inf).
        note: what it means, in words.
    """

    value: float | None
    kind: str
    ci: tuple[float, float] | None = None
    note: str = ""

    def text(self) -> str:
        """``2.10x [1.40, 3.00]``, ``<= 1x``, ``not reached (> 5x)``..."""
        if self.value is None or self.kind == "undefined":
            return "n/a"
        if self.kind == "at_least":
            return f"not reached (> {self.value:.2g}x)"
        if self.kind == "at_most":
            return f"<= {self.value:.2g}x"
        s = f"{self.value:.2f}x"
        if self.ci is not None:
            lo, hi = self.ci
            s += f" [{lo:.2f}, {'inf' if math.isinf(hi) else f'{hi:.2f}'}]"
        return s

    def to_dict(self) -> dict[str, Any]:
        """Plain data, with an infinite interval end as None and the text form."""
        d = asdict(self)
        if self.ci is not None:
            d["ci"] = [None if not math.isfinite(c) else c for c in self.ci]
        d["text"] = self.text()
        return d


def speedup(
    grid_base: np.ndarray, base: np.ndarray, grid_uges: np.ndarray, uges: np.ndarray,
    threshold: float, n_boot: int = 2000, ci: float = 0.95, seed: int = 0,
) -> tuple[Estimate, float | None, float | None]:
    """Speed of learning: steps for the baseline's mean curve to reach ``threshold`` over UGES's.

    Args:
        grid_base, base: the baseline's step grid ``[T1]`` and seed curves ``[S1, T1]``.
        grid_uges, uges: UGES's ``[T2]`` and ``[S2, T2]``.
        threshold: in the metric's units.

    Returns:
        ``(speed-up, baseline steps or None, UGES steps or None)``.
    """
    t_b = steps_to_threshold(grid_base, nanmean(base, 0), threshold)
    t_u = steps_to_threshold(grid_uges, nanmean(uges, 0), threshold)
    if t_u is None:
        note = "UGES does not reach the threshold" + ("" if t_b is not None else ", nor does the baseline")
        return Estimate(None, "undefined", note=note), t_b, t_u
    if t_u <= 0:
        return Estimate(None, "undefined", note="UGES is above the threshold from its first evaluation"), t_b, t_u
    if t_b is None:
        last = float(np.nanmax(grid_base)) if len(grid_base) else math.nan
        return (Estimate(last / t_u, "at_least", note=f"the baseline does not reach the threshold within {last:.0f} steps"),
                t_b, t_u)
    # Bootstrap: resample seeds of both groups; a resample where the baseline never
    # reaches the threshold is an infinite speed-up, one where UGES does not is dropped.
    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(n_boot):
        b = base[rng.integers(0, base.shape[0], base.shape[0])]
        u = uges[rng.integers(0, uges.shape[0], uges.shape[0])]
        tb = steps_to_threshold(grid_base, nanmean(b, 0), threshold)
        tu = steps_to_threshold(grid_uges, nanmean(u, 0), threshold)
        if tu is None or tu <= 0:
            continue
        ratios.append(math.inf if tb is None else tb / tu)
    interval = None
    if ratios:
        r = np.sort(np.array(ratios))
        a = (1 - ci) / 2
        interval = (float(r[int(math.floor(a * (len(r) - 1)))]), float(r[int(math.ceil((1 - a) * (len(r) - 1)))]))
    return Estimate(t_b / t_u, "exact", interval, note="baseline steps / UGES steps to the threshold"), t_b, t_u


def data_multiplier(
    ks: Sequence[int], baseline_scores: Sequence[float], uges_k: int, uges_score: float, tolerance: float
) -> tuple[Estimate, float | None, tuple[int, int] | None]:
    """Human-data efficiency: how many times more expert trajectories the baseline needs to match UGES.

    Args:
        ks: the sweep's expert trajectory counts where the baseline was trained.
        baseline_scores: the baseline's score at each (``auc`` or ``final``).
        uges_k: UGES's expert trajectory count.
        uges_score: UGES's score there.
        tolerance: the baseline matches when its score >= ``uges_score - tolerance``.

    Returns:
        ``(multiplier K*/uges_k, K* or None, the bracketing sweep points or None)``.
    """
    pts = sorted((int(k), float(s)) for k, s in zip(ks, baseline_scores) if math.isfinite(float(s)))
    if not pts or not math.isfinite(uges_score):
        return Estimate(None, "undefined", note="no baseline runs with scores in the sweep"), None, None
    target = uges_score - tolerance
    prev = None
    for k, s in pts:
        if s >= target:
            if prev is None:
                return (Estimate(k / uges_k, "at_most",
                                 note=f"the baseline already matches UGES at its smallest sweep point ({k} trajectories)"),
                        float(k), (k, k))
            k0, s0 = prev
            k_star = k0 + (target - s0) / (s - s0) * (k - k0)
            return (Estimate(k_star / uges_k, "exact",
                             note=f"interpolated linearly between {k0} and {k} expert trajectories"),
                    float(k_star), (k0, k))
        prev = (k, s)
    k_max = pts[-1][0]
    return (Estimate(k_max / uges_k, "at_least",
                     note=f"the baseline does not match UGES even with {k_max} expert trajectories"),
            None, None)
