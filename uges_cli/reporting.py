"""The numbers of ``uges report``: learning curves, bootstrap bands, and the paper's two sample-complexity measures.

Pure computation on eval records (no files, no typer); :mod:`uges_cli.commands.report`
reads the runs and writes the outputs.

**Curves.** Each training run contributes its ``eval`` records (``metrics.jsonl``,
see :mod:`uges_cli.commands.train`): a value of the chosen metric at a gradient
step. Runs are grouped by sampler and dataset (same expert and SOA trajectory
counts); within a group each seed's curve is linearly interpolated onto the union
of the group's eval steps (never extrapolated past a seed's last eval, so a run
still in progress shortens nothing else), and the group curve is the mean over the
seeds present at each step. The 95% band is a percentile bootstrap over seeds:
whole seed curves are resampled with replacement (``n_boot`` times), so the band
reflects seed-to-seed variation of the curve, not per-step noise. With one seed the
band has zero width.

**Speed of learning.** Gradient steps for the group's mean curve to reach the
threshold (``target`` x the metric's reference optimum, 0.8 by default; for
``return`` the optimum is the dataset's ``ref_max_score``, the scripted expert's
mean return on Monolith), linearly interpolated between the two eval points that
bracket the first crossing. The speed-up is naive's steps over UGES's at the same
dataset (the paper: about 2x). If UGES gets there and naive never does, the
speed-up is only bounded from below (naive's last eval step over UGES's steps).
A bootstrap over seeds of both groups gives its 95% interval.

**Human-data efficiency.** From a sweep over the amount of expert data, each group
gets one score: ``auc`` (the mean of the mean curve over gradient steps, trapezoid
rule: how closely it follows the curve over the whole run) or ``final`` (the last
eval). For UGES at K0 expert trajectories, naive needs K* trajectories: the
smallest amount at which naive's score reaches UGES's score minus ``tolerance``
(a share of the reference optimum, 0.05 by default), linearly interpolated in K
between the two sweep points that bracket the crossing. The multiplier is K*/K0
(the paper: about 5x on Monolith). If naive does not reach it within the sweep,
the multiplier is reported as "not reached" with the lower bound K_max/K0; if it
already does at the smallest K, as an upper bound.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from uges_cli.errors import UsageError

#: Metrics a report can plot: name -> the field of an eval record.
METRICS = {"return": "return_mean", "success": "success_rate", "normalized": "normalized_score"}
#: Scores that summarise a curve for the human-data multiplier.
MATCH_SCORES = ("auc", "final")


@dataclass
class ReportOptions:
    """Options of ``uges report``.

    Attributes:
        metric: ``return`` (eval return), ``success`` (success rate) or
            ``normalized`` (0 = random, 100 = reference optimum).
        target: share of the reference optimum that counts as "learned" for
            the speed of learning.
        threshold: an absolute threshold in the metric's units, instead of ``target``.
        match: how a curve is summarised for the human-data multiplier: ``auc``
            or ``final``.
        tolerance: naive "follows" UGES when its score is at least UGES's minus
            this share of the reference optimum.
        uges: the sampler measured (``uges``).
        baseline: the sampler it is compared with (``naive``).
        uges_expert: the expert trajectory count of the UGES runs the multiplier
            starts from; default the smallest one trained with both samplers.
        n_boot: bootstrap resamples.
        ci: confidence level of bands and intervals.
        seed: seed of the bootstrap.
    """

    metric: str = "return"
    target: float = 0.8
    threshold: float | None = None
    match: str = "auc"
    tolerance: float = 0.05
    uges: str = "uges"
    baseline: str = "naive"
    uges_expert: int | None = None
    n_boot: int = 2000
    ci: float = 0.95
    seed: int = 0

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        if self.metric not in METRICS:
            raise UsageError(f"unknown metric {self.metric!r} (known: {', '.join(METRICS)})")
        if self.match not in MATCH_SCORES:
            raise UsageError(f"unknown --match {self.match!r} (known: {', '.join(MATCH_SCORES)})")
        if not 0 < self.target <= 1.5:
            raise UsageError(f"--target is a share of the optimum, in (0, 1.5], got {self.target}")
        if self.tolerance < 0:
            raise UsageError(f"--tolerance must be >= 0, got {self.tolerance}")
        if self.n_boot < 1:
            raise UsageError(f"--n-boot must be a positive number, got {self.n_boot}")
        if not 0 < self.ci < 1:
            raise UsageError(f"--ci must be in (0, 1), got {self.ci}")
        if self.uges_expert is not None and self.uges_expert <= 0:
            raise UsageError(f"--uges-expert must be a positive number, got {self.uges_expert}")


def metric_optimum(metric: str, ref_max_score: float | None) -> float | None:
    """The reference optimum in the metric's units (None: unknown, so give an absolute threshold)."""
    if metric == "normalized":
        return 100.0
    if metric == "success":
        return 1.0
    return ref_max_score


# --------------------------------------------------------------------------- inputs


@dataclass
class RunRecord:
    """One training run, as the report sees it.

    Attributes:
        name: the training run's name (``mix-uges-s0``).
        path: where it lives (for messages).
        sampler, seed: from its config.
        dataset: the dataset's name (``mix``, ``mix-e10``).
        env_id: the env it was trained and evaluated on.
        expert_trajectories, soa_trajectories: successful trajectories of each
            side of the mix (``uges.composition``), None for other datasets.
        evals: its ``eval`` records, in step order.
        planned_steps: the gradient steps it was configured for.
        final_eval: the record of a separate ``uges eval`` of its last checkpoint, if any.
    """

    name: str
    path: str
    sampler: str
    seed: int
    dataset: str
    env_id: str
    expert_trajectories: int | None
    soa_trajectories: int | None
    evals: list[dict[str, Any]]
    planned_steps: int
    final_eval: dict[str, Any] | None = None

    @property
    def data_key(self) -> tuple:
        """Runs on the same amount of data (or the same non-mix dataset) share a key."""
        if self.expert_trajectories is not None:
            return ("mix", self.expert_trajectories, self.soa_trajectories)
        return ("dataset", self.dataset)

    def curve(self, metric: str) -> tuple[np.ndarray, np.ndarray]:
        """``(steps [T], values [T])`` of ``metric`` at this run's evaluations (NaN where missing)."""
        key = METRICS[metric]
        steps = np.array([float(r["step"]) for r in self.evals])
        vals = np.array([_num(r.get(key)) for r in self.evals])
        order = np.argsort(steps, kind="stable")
        return steps[order], vals[order]


def _num(v: Any) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def data_label(key: tuple, datasets: Sequence[str]) -> str:
    """A short name of a data key: ``e10+s50`` for mixes (expert + SOA trajectories), else the dataset name."""
    if key[0] == "mix":
        return f"e{key[1]}" + (f"+s{key[2]}" if key[2] is not None else "")
    return str(key[1]) if datasets else "?"


# --------------------------------------------------------------------------- curves


def align_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Put several seeds' curves on one step grid.

    Args:
        curves: ``(steps [T_i], values [T_i])`` per seed.

    Returns:
        ``grid [T]`` (the union of the steps) and ``values [S, T]``: each seed
        linearly interpolated onto the grid within its own step range, NaN outside.
    """
    if not curves:
        return np.zeros(0), np.zeros((0, 0))
    grid = np.unique(np.concatenate([np.asarray(s, dtype=float) for s, _ in curves]))
    out = np.full((len(curves), len(grid)), np.nan)
    for i, (s, v) in enumerate(curves):
        s, v = np.asarray(s, dtype=float), np.asarray(v, dtype=float)
        ok = np.isfinite(v)
        s, v = s[ok], v[ok]
        if len(s) == 0:
            continue
        inside = (grid >= s[0]) & (grid <= s[-1])
        out[i, inside] = np.interp(grid[inside], s, v)
    return grid, out


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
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
    mean = _nanmean(values, axis=0)
    s = values.shape[0]
    if s <= 1:
        return mean, mean.copy(), mean.copy()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, s, size=(n_boot, s))  # [B, S]
    boot = _nanmean(values[idx], axis=1)  # [B, T]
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


def steps_to_threshold(steps: np.ndarray, values: np.ndarray, threshold: float) -> float | None:
    """Gradient steps at which a curve first reaches ``threshold``.

    Linearly interpolated between the last eval below the threshold and the first
    at or above it (a curve that starts above it reaches it at its first step).
    NaN points are skipped. None if the curve never reaches it.
    """
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    steps, values = steps[ok], values[ok]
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
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    steps, values = steps[ok], values[ok]
    if len(steps) == 0:
        return math.nan
    if len(steps) == 1 or steps[-1] == steps[0]:
        return float(values.mean())
    trap = np.sum((values[1:] + values[:-1]) / 2 * np.diff(steps))
    return float(trap / (steps[-1] - steps[0]))


# --------------------------------------------------------------------------- measures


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
        """``2.1x [1.4, 3.0]``, ``>= 3.0x``, ``not reached (> 5.0x)``..."""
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
    t_b = steps_to_threshold(grid_base, _nanmean(base, 0), threshold)
    t_u = steps_to_threshold(grid_uges, _nanmean(uges, 0), threshold)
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
        tb = steps_to_threshold(grid_base, _nanmean(b, 0), threshold)
        tu = steps_to_threshold(grid_uges, _nanmean(u, 0), threshold)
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


# --------------------------------------------------------------------------- the report


@dataclass
class GroupSummary:
    """One sampler on one dataset (amount of data), over seeds."""

    sampler: str
    data_key: tuple
    data: str
    datasets: list[str]
    expert_trajectories: int | None
    soa_trajectories: int | None
    runs: list[str]
    seeds: list[int]
    grid: np.ndarray
    values: np.ndarray  # [S, T]
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    final: tuple[float, float, float]  # each seed's last evaluation: mean, lo, hi over seeds
    best: float  # the maximum of the mean curve
    best_step: float | None
    steps_to_target: float | None
    auc: float
    last_step: float
    final_eval: dict[str, Any] | None = None  # mean over seeds of separate ``uges eval`` results

    @property
    def label(self) -> str:
        return f"{self.sampler} ({self.data})"

    def score(self, match: str) -> float:
        return self.auc if match == "auc" else self.final[0]

    def to_dict(self) -> dict[str, Any]:
        return {
            "sampler": self.sampler,
            "data": self.data,
            "datasets": self.datasets,
            "expert_trajectories": self.expert_trajectories,
            "soa_trajectories": self.soa_trajectories,
            "runs": self.runs,
            "seeds": self.seeds,
            "final": {"mean": self.final[0], "ci": [self.final[1], self.final[2]]},
            "best": {"value": self.best, "step": self.best_step},
            "steps_to_target": self.steps_to_target,
            "auc": self.auc,
            "last_step": self.last_step,
            "final_eval": self.final_eval,
            "curve": {"step": self.grid.tolist(), "mean": _nan_list(self.mean),
                      "lo": _nan_list(self.lo), "hi": _nan_list(self.hi),
                      "per_seed": [_nan_list(v) for v in self.values]},
        }


def _nan_list(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(float(x)) else float(x) for x in a]


@dataclass
class SpeedComparison:
    """Speed of learning at one amount of data."""

    data: str
    baseline_steps: float | None
    uges_steps: float | None
    speedup: Estimate

    def to_dict(self) -> dict[str, Any]:
        return {"data": self.data, "baseline_steps": self.baseline_steps, "uges_steps": self.uges_steps,
                "speedup": self.speedup.to_dict()}


@dataclass
class MultiplierResult:
    """Human-data efficiency for UGES at one expert trajectory count."""

    uges_expert: int
    uges_score: float
    baseline_needed: float | None
    bracket: tuple[int, int] | None
    multiplier: Estimate
    sweep: list[tuple[int, float]]

    def to_dict(self) -> dict[str, Any]:
        return {"uges_expert": self.uges_expert, "uges_score": self.uges_score,
                "baseline_needed": self.baseline_needed, "bracket": list(self.bracket) if self.bracket else None,
                "multiplier": self.multiplier.to_dict(),
                "baseline_sweep": [{"expert_trajectories": k, "score": s} for k, s in self.sweep]}


@dataclass
class Report:
    """Everything ``uges report`` shows."""

    env_id: str
    options: ReportOptions
    optimum: float | None
    threshold: float
    groups: list[GroupSummary]
    speed: list[SpeedComparison]
    multipliers: list[MultiplierResult]
    notes: list[str] = field(default_factory=list)

    @property
    def primary_data(self) -> tuple | None:
        """The amount of data the headline compares on (see :func:`build_report`)."""
        if not self.groups:
            return None
        return self.groups[0].data_key if not self.speed else next(
            g.data_key for g in self.groups if g.data == self.speed[0].data)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for report.json (NaN and infinities become null)."""
        return _finite({
            "env_id": self.env_id,
            "options": asdict(self.options),
            "metric_field": METRICS[self.options.metric],
            "optimum": self.optimum,
            "threshold": self.threshold,
            "groups": [g.to_dict() for g in self.groups],
            "speed_of_learning": [s.to_dict() for s in self.speed],
            "human_data_efficiency": [m.to_dict() for m in self.multipliers],
            "notes": self.notes,
        })


def _finite(x: Any) -> Any:
    """``x`` with NaN and infinite floats replaced by None, tuples by lists (strict JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _group_sort_key(g: GroupSummary, opts: ReportOptions) -> tuple:
    order = {opts.uges: 0, opts.baseline: 1}
    k = g.data_key
    kk = (0, k[1] or 0, k[2] or 0, "") if k[0] == "mix" else (1, 0, 0, str(k[1]))
    return (kk, order.get(g.sampler, 2), g.sampler)


def summarise_group(runs: list[RunRecord], opts: ReportOptions, threshold: float) -> GroupSummary:
    """Curves, band, final/best, steps to ``threshold`` and AUC of one group of seeds."""
    runs = sorted(runs, key=lambda r: (r.seed, r.name))
    grid, vals = align_curves([r.curve(opts.metric) for r in runs])
    mean, lo, hi = bootstrap_band(vals, opts.n_boot, opts.ci, opts.seed)
    finals = []
    for v in vals:
        ok = np.flatnonzero(np.isfinite(v))
        finals.append(v[ok[-1]] if len(ok) else math.nan)
    finals = [f for f in finals if math.isfinite(f)]
    final = bootstrap_mean_ci(finals, opts.n_boot, opts.ci, opts.seed) if finals else (math.nan,) * 3
    finite = np.isfinite(mean)
    if finite.any():
        i = int(np.nanargmax(np.where(finite, mean, -np.inf)))
        best, best_step = float(mean[i]), float(grid[i])
    else:
        best, best_step = math.nan, None
    final_evals = [r.final_eval for r in runs if r.final_eval]
    fe = None
    if final_evals:
        key = METRICS[opts.metric]
        xs = [_num(e.get(key)) for e in final_evals]
        fe = {"runs": len(final_evals), "episodes": sorted({int(e.get("episodes", 0)) for e in final_evals}),
              "mean": float(np.nanmean(xs)) if any(math.isfinite(x) for x in xs) else None}
    first = runs[0]
    return GroupSummary(
        sampler=first.sampler, data_key=first.data_key, data=data_label(first.data_key, [first.dataset]),
        datasets=sorted({r.dataset for r in runs}), expert_trajectories=first.expert_trajectories,
        soa_trajectories=first.soa_trajectories, runs=[r.name for r in runs], seeds=[r.seed for r in runs],
        grid=grid, values=vals, mean=mean, lo=lo, hi=hi, final=final, best=best, best_step=best_step,
        steps_to_target=steps_to_threshold(grid, mean, threshold), auc=area_under_curve(grid, mean),
        last_step=float(grid[-1]) if len(grid) else math.nan, final_eval=fe,
    )


def build_report(runs: list[RunRecord], opts: ReportOptions, ref_max_score: float | None) -> Report:
    """Group the runs, summarise each group and compute both sample-complexity measures.

    Args:
        runs: training runs, all on one env.
        opts: the options.
        ref_max_score: the reference optimum's mean return (for the ``return`` metric).

    Raises:
        UsageError: no runs, runs on different envs, or no threshold can be set.
    """
    opts.validate()
    if not runs:
        raise UsageError("no training runs to report on")
    envs = sorted({r.env_id for r in runs})
    if len(envs) > 1:
        by_env = "; ".join(f"{e}: {next(r.path for r in runs if r.env_id == e)}" for e in envs)
        raise UsageError(f"runs on different envs cannot be compared ({by_env})")
    notes = []
    optimum = metric_optimum(opts.metric, ref_max_score)
    if opts.threshold is not None:
        threshold = float(opts.threshold)
    elif optimum is None:
        raise UsageError(f"{envs[0]} has no reference scores: give --threshold in {opts.metric} units")
    else:
        threshold = opts.target * optimum
    no_evals = [r.name for r in runs if not r.evals]
    if no_evals:
        notes.append(f"skipped {len(no_evals)} run(s) without evaluations yet: {', '.join(no_evals)}")
    runs = [r for r in runs if r.evals]
    if not runs:
        raise UsageError("none of the training runs has an evaluation yet")

    by_group: dict[tuple, list[RunRecord]] = {}
    for r in runs:
        by_group.setdefault((r.sampler, r.data_key), []).append(r)
    groups = [summarise_group(g, opts, threshold) for g in by_group.values()]
    groups.sort(key=lambda g: _group_sort_key(g, opts))
    index = {(g.sampler, g.data_key): g for g in groups}

    speed = []
    for g in groups:
        if g.sampler != opts.uges or (opts.baseline, g.data_key) not in index:
            continue
        b = index[(opts.baseline, g.data_key)]
        est, tb, tu = speedup(b.grid, b.values, g.grid, g.values, threshold, opts.n_boot, opts.ci, opts.seed)
        speed.append(SpeedComparison(g.data, tb, tu, est))

    # Human-data efficiency: a sweep over expert data, one multiplier per UGES amount.
    tol = opts.tolerance * (optimum if optimum is not None else 1.0)
    base_sweep: dict[int, list[GroupSummary]] = {}
    for g in groups:
        if g.sampler == opts.baseline and g.expert_trajectories is not None:
            base_sweep.setdefault(g.expert_trajectories, []).append(g)
    multipliers = []
    if len(base_sweep) >= 2:
        if any(len(v) > 1 for v in base_sweep.values()):
            notes.append("several baseline groups share an expert trajectory count (different SOA amounts); "
                         "the sweep uses their mean score")
        ks = sorted(base_sweep)
        scores = [float(np.mean([g.score(opts.match) for g in base_sweep[k]])) for k in ks]
        uges_groups = [g for g in groups if g.sampler == opts.uges and g.expert_trajectories is not None]
        if opts.uges_expert is not None:
            uges_groups = [g for g in uges_groups if g.expert_trajectories == opts.uges_expert]
            if not uges_groups:
                raise UsageError(f"no {opts.uges} runs with {opts.uges_expert} expert trajectories")
        for g in uges_groups:
            est, k_star, bracket = data_multiplier(ks, scores, g.expert_trajectories, g.score(opts.match), tol)
            multipliers.append(MultiplierResult(g.expert_trajectories, g.score(opts.match), k_star, bracket, est,
                                                list(zip(ks, scores))))
    elif any(g.expert_trajectories is not None for g in groups):
        notes.append("human-data efficiency needs baseline runs at two or more expert trajectory counts (a sweep)")

    # Headline data: the smallest expert amount compared in the speed table.
    speed.sort(key=lambda s: next((g.expert_trajectories or 0) for g in groups if g.data == s.data))
    return Report(envs[0], opts, optimum, threshold, groups, speed, multipliers, notes)
