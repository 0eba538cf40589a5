"""The numbers of ``uges report``: runs grouped by sampler and data, each group's curve and scores, the comparisons.

Pure computation on eval records (no files, no typer): :mod:`uges_cli.report.runs`
reads the runs, :mod:`uges_cli.report.stats` holds the statistics,
:mod:`uges_cli.report.text` and :mod:`uges_cli.report.figures` present the result.

**Curves.** Each training run contributes its ``eval`` records (``metrics.jsonl``):
a value of the chosen metric at a gradient step. Runs are grouped by sampler and
dataset (same expert and SOA trajectory counts); within a group each seed's curve is
interpolated onto the union of the group's eval steps, and the group curve is the
mean over the seeds present at each step, with a bootstrap band over seeds.

**Threshold.** ``target`` x the metric's reference optimum (for ``return`` the
dataset's ``ref_max_score``, the scripted expert's mean return on Monolith), or an
absolute ``threshold``.

**Sample complexity** (the definitions are :mod:`uges_cli.report.stats`'). Speed of
learning compares UGES with the baseline on each dataset both were trained on: the
first step of their common evaluation grid at which each IQM curve over seeds
reaches the threshold, and the ratio of the two. Human-data efficiency needs the
baseline at two or more expert trajectory counts: each run scores its AUC or its
final score (``match``), and the multiplier reads the baseline's IQM score on the
sweep. Both come with stratified-bootstrap intervals over seeds (none with fewer
than two seeds a group; the speed-up's paired where every run has its match on the
same dataset and seed, :func:`matched_rows`) and are computed once, here; the
statistics section (:mod:`uges_cli.report.verdicts`) reuses them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from uges_cli.config.report import METRICS, ReportOptions  # declared with the other commands' options
from uges_cli.errors import UsageError
from uges_cli.report import stats
from uges_cli.report.behaviour import Pool, behaviour_lines
from uges_cli.report.stats import Estimate, align_curves, area_under_curve, bootstrap_band, bootstrap_mean_ci

#: The fields of a separate ``uges eval`` record that hold each metric.
FINAL_KEYS = {"return": "return_mean", "success": "success_rate", "normalized": "normalized_score"}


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
    #: role -> the pool each side of the mix was drawn from: the behaviour policy's own score on its
    #: collection starts (empty for other datasets).
    pools: dict[str, Pool] = field(default_factory=dict)
    #: the share of expert transitions in its batches, over the whole run (None where it logged none)
    expert_share: float | None = None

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


def final_score(run: RunRecord, metric: str) -> float:
    """A run's final score: its separate ``uges eval`` (unseen starts) if any, else its last evaluation."""
    v = (run.final_eval or {}).get(FINAL_KEYS[metric])
    if v is not None:
        return float(v)
    _, vals = stats.finite_points(*run.curve(metric))
    return float(vals[-1]) if len(vals) else math.nan


def data_label(key: tuple, datasets: Sequence[str]) -> str:
    """A short name of a data key: ``e10+s50`` for mixes (expert + SOA trajectories), else the dataset name."""
    if key[0] == "mix":
        return f"e{key[1]}" + (f"+s{key[2]}" if key[2] is not None else "")
    return str(key[1]) if datasets else "?"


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
    steps_to_target: float | None  # first step of the grid where the IQM curve over seeds reaches the threshold
    auc: float
    last_step: float
    #: each seed's score for the human-data sweep (``match``: its AUC or :func:`final_score`)
    run_scores: np.ndarray
    #: their IQM with its stratified-bootstrap interval: what the multiplier and the sweep figure read
    match_score: Estimate
    #: each seed's :func:`final_score` (rows as ``values``): what the statistics section compares
    final_scores: np.ndarray
    #: each row's ``(dataset, seed)``: runs of two samplers with the same key are matched (see :func:`matched_rows`)
    pair_keys: list[tuple[str, int]]
    final_eval: dict[str, Any] | None = None  # mean over seeds of separate ``uges eval`` results
    #: the mean over its runs of each run's expert share (None where no run logged one)
    expert_share: float | None = None

    @property
    def label(self) -> str:
        return f"{self.sampler} ({self.data})"

    def to_dict(self) -> dict[str, Any]:
        """Plain data for report.json, with the mean curve, its band and every seed's curve."""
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
    """Speed of learning of UGES against another sampler at one amount of data (:func:`compare_speed`)."""

    data: str
    other: str
    baseline_steps: float | None  # the other sampler's steps to the threshold (None: not reached)
    uges_steps: float | None
    speedup: Estimate  # other's steps / UGES's; no interval with fewer than 2 seeds a group
    seeds: tuple[int, int]  # (UGES, other)
    note: str = ""
    paired: bool = False  # runs matched by dataset and seed, resampled together

    def to_dict(self) -> dict[str, Any]:
        return {"data": self.data, "other": self.other, "baseline_steps": self.baseline_steps,
                "uges_steps": self.uges_steps, "speedup": self.speedup.to_dict(), "seeds": list(self.seeds),
                "paired": self.paired, "note": self.note}


@dataclass
class MultiplierResult:
    """Human-data efficiency for UGES at one expert trajectory count (:func:`stats.data_multiplier`)."""

    uges_expert: int
    uges_score: float  # IQM of the UGES runs' scores
    baseline_needed: int | None  # the smallest swept amount where the baseline matches (None: none)
    multiplier: Estimate  # baseline_needed / uges_expert; no interval with fewer than 2 seeds a group
    sweep: list[tuple[int, float]]  # the baseline's IQM score at each swept amount
    tolerance: float
    match: str
    min_seeds: int
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"uges_expert": self.uges_expert, "uges_score": self.uges_score,
                "baseline_needed": self.baseline_needed, "tolerance": self.tolerance, "match": self.match,
                "multiplier": self.multiplier.to_dict(), "min_seeds": self.min_seeds, "note": self.note,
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
    #: One line per data pool: the score of its behaviour policy (:mod:`uges_cli.report.behaviour`).
    behaviour: list[str] = field(default_factory=list)

    @property
    def primary_data(self) -> tuple | None:
        """The amount of data the headline compares on (see :func:`build_report`)."""
        if not self.groups:
            return None
        return self.groups[0].data_key if not self.speed else next(
            g.data_key for g in self.groups if g.data == self.speed[0].data)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for report.json (NaN and infinities become null)."""
        return finite_json({
            "env_id": self.env_id,
            "options": {k: v for k, v in asdict(self.options).items() if k != "formats"},
            "metric_field": METRICS[self.options.metric],
            "optimum": self.optimum,
            "threshold": self.threshold,
            "groups": [g.to_dict() for g in self.groups],
            "speed_of_learning": [s.to_dict() for s in self.speed],
            "human_data_efficiency": [m.to_dict() for m in self.multipliers],
            "notes": self.notes,
            "behaviour": self.behaviour,
        })


def finite_json(x: Any) -> Any:
    """``x`` with NaN and infinite floats replaced by None, tuples by lists (strict JSON)."""
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_json(v) for v in x]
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
    auc_runs = np.array([area_under_curve(grid, v) for v in vals])
    final_scores = np.array([final_score(r, opts.metric) for r in runs])
    run_scores = auc_runs if opts.match == "auc" else final_scores
    scored = run_scores[np.isfinite(run_scores)]
    match_score = (stats.aggregate(scored, reps=opts.n_boot, level=opts.ci, seed=opts.seed) if len(scored)
                   else Estimate(math.nan, math.nan, math.nan, opts.ci))
    steps_grid, (steps_vals,) = stats.common_grid((grid, vals))
    to_target = stats.first_reach(steps_grid, steps_vals, threshold)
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
        steps_to_target=to_target if math.isfinite(to_target) else None, auc=area_under_curve(grid, mean),
        last_step=float(grid[-1]) if len(grid) else math.nan, run_scores=run_scores, match_score=match_score,
        final_scores=final_scores, pair_keys=[(r.dataset, r.seed) for r in runs], final_eval=fe,
        expert_share=float(np.mean(shares)) if (shares := [r.expert_share for r in runs
                                                            if r.expert_share is not None]) else None,
    )


def matched_rows(a: GroupSummary, b: GroupSummary) -> tuple[np.ndarray, np.ndarray] | None:
    """Row indices that put ``a``'s and ``b``'s runs side by side as matched pairs, or None.

    Two runs are matched when they trained on the same dataset with the same seed:
    they share the data draw (a per-seed mix) and the seed of their evaluation
    starts, so a paired comparison cancels both. None unless every run of each group
    has exactly one partner: a paired interval over part of the runs would not be the
    difference of the groups' aggregates.
    """
    if len(set(a.pair_keys)) != len(a.pair_keys) or sorted(a.pair_keys) != sorted(b.pair_keys):
        return None
    where = {k: i for i, k in enumerate(b.pair_keys)}
    return np.arange(len(a.pair_keys)), np.array([where[k] for k in a.pair_keys], dtype=int)



def compare_speed(u: GroupSummary, o: GroupSummary, threshold: float, opts: ReportOptions) -> SpeedComparison:
    """Speed of learning of UGES (``u``) against ``o`` on the steps both groups' seeds were evaluated at.

    Paired (:func:`matched_rows`) where every run of one has its matched run in the other.
    """
    grid, (fast, slow) = stats.common_grid((u.grid, u.values), (o.grid, o.values))
    rows = matched_rows(u, o)
    if rows is not None:
        fast, slow = fast[rows[0]], slow[rows[1]]
    est = stats.speedup(grid, fast, slow, threshold, reps=opts.n_boot, level=opts.ci, seed=opts.seed,
                        paired=rows is not None)
    seeds = (len(u.seeds), len(o.seeds))
    if min(seeds) < 2:
        est = est.without_interval()
    tu, to = stats.first_reach(grid, fast, threshold), stats.first_reach(grid, slow, threshold)
    last = f"{grid[-1]:,.0f} steps" if len(grid) else "no step evaluated in both"
    if math.isinf(tu) and math.isinf(to):
        note = f"neither reaches the threshold within {last}"
    elif math.isinf(tu) or math.isinf(to):
        note = f"{opts.uges if math.isinf(tu) else o.sampler} does not reach the threshold within {last}"
    elif tu == 0:
        note = f"{opts.uges} is at the threshold from its first evaluation"
    else:
        note = ""
    return SpeedComparison(u.data, o.sampler, None if math.isinf(to) else to, None if math.isinf(tu) else tu,
                           est, seeds, note, paired=rows is not None)


def compare_data(u: GroupSummary, sweep: dict[int, np.ndarray], tol: float, opts: ReportOptions) -> MultiplierResult:
    """Human-data efficiency of UGES group ``u`` against the baseline's sweep (amount -> its runs' scores)."""
    ref = u.run_scores[np.isfinite(u.run_scores)]
    runs = {k: v[np.isfinite(v)] for k, v in sweep.items()}
    runs = {k: v for k, v in runs.items() if len(v)}
    k0 = int(u.expert_trajectories)
    if not len(ref) or len(runs) < 2:
        nan = Estimate(math.nan, math.nan, math.nan, opts.ci)
        return MultiplierResult(k0, math.nan, None, nan, [], tol, opts.match, 0,
                                "no scores to compare on the sweep")
    est = stats.data_multiplier(ref, runs, k0, tol, reps=opts.n_boot, level=opts.ci, seed=opts.seed)
    min_seeds = min(len(ref), *(len(v) for v in runs.values()))
    if min_seeds < 2:
        est = est.without_interval()
    ks = sorted(runs)
    needed = int(round(est.point * k0)) if math.isfinite(est.point) else None
    b = opts.baseline
    if needed is None:
        note = f"{b} does not match {opts.uges} within the sweep's largest amount ({ks[-1]} trajectories)"
    elif needed == ks[0]:
        note = f"{b} already matches at the sweep's smallest amount ({ks[0]} trajectories): at most this"
    else:
        note = f"{b} matches at {needed} trajectories, not at {ks[ks.index(needed) - 1]}"
    sweep_iqm = [(k, float(stats.iqm(runs[k]))) for k in ks]
    return MultiplierResult(k0, float(stats.iqm(ref)), needed, est, sweep_iqm, tol, opts.match, min_seeds, note)


def build_report(runs: list[RunRecord], opts: ReportOptions, ref_max_score: float | None) -> Report:
    """Group the runs, summarise each group and compute both sample-complexity measures (once: see the module).

    Args:
        runs: training runs, all on one env.
        opts: the options.
        ref_max_score: the reference optimum's mean return (for the ``return`` metric).

    Raises:
        UsageError: no runs, runs on different envs, no run records the metric, or no
            threshold can be set.
    """
    opts.validate()
    if not runs:
        raise UsageError("no training runs to report on")
    envs = sorted({r.env_id for r in runs})
    if len(envs) > 1:
        by_env = "; ".join(f"{e}: {next(r.path for r in runs if r.env_id == e)}" for e in envs)
        raise UsageError(f"runs on different envs cannot be compared ({by_env})")
    if not any(np.isfinite(r.curve(opts.metric)[1]).any() for r in runs):
        # e.g. --metric success on a dense task: every curve would be NaN, every verdict empty
        why = " (success is not defined on this task)" if opts.metric == "success" else ""
        raise UsageError(f"no evaluation of these runs records --metric {opts.metric}{why}; "
                         "use --metric return")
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

    speed = [compare_speed(g, index[(opts.baseline, g.data_key)], threshold, opts) for g in groups
             if g.sampler == opts.uges and (opts.baseline, g.data_key) in index]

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
                         "the sweep pools their runs")
        sweep = {k: np.concatenate([g.run_scores for g in gs]) for k, gs in base_sweep.items()}
        uges_groups = [g for g in groups if g.sampler == opts.uges and g.expert_trajectories is not None]
        if opts.uges_expert is not None:
            uges_groups = [g for g in uges_groups if g.expert_trajectories == opts.uges_expert]
            if not uges_groups:
                raise UsageError(f"no {opts.uges} runs with {opts.uges_expert} expert trajectories")
        multipliers = [compare_data(g, sweep, tol, opts) for g in uges_groups]
    elif any(g.expert_trajectories is not None for g in groups):
        notes.append("human-data efficiency needs baseline runs at two or more expert trajectory counts (a sweep)")

    # Headline data: the smallest expert amount compared in the speed table.
    speed.sort(key=lambda s: next((g.expert_trajectories or 0) for g in groups if g.data == s.data))
    return Report(envs[0], opts, optimum, threshold, groups, speed, multipliers, notes, behaviour_lines(runs))
