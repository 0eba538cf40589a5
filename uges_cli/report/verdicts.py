"""The report's statistics section: rliable aggregates, matched controls and verdicts (see :mod:`uges_cli.report.stats`).

For every amount of data with UGES runs it compares UGES with each other sampler
trained on the same amount, over seeds (each seed with its own mix draw):

- final score: IQM with a stratified-bootstrap interval per sampler, the
  probability that a UGES run beats a run of the other sampler, and the IQM
  difference, tested for a difference and for equivalence within the report's
  margin (:func:`uges_cli.report.stats.difference_test`); the final score is a
  run's separate ``uges eval`` (unseen starts) when there is one, else its last
  training-time evaluation;
- several horizons (a quarter, half and all of training): the probability of
  improvement on the evaluations at those steps;
- speed of learning against the samplers other than the baseline: the ratio of
  grid steps to the threshold (other / UGES, :func:`uges_cli.report.groups.compare_speed`);
- whether UGES's timing adds anything over its expert share: UGES against the
  matched controls, in both directions, and "nothing" only where they are equivalent.

Runs of two samplers on the same dataset with the same seed share their data draw
and their evaluation starts; where every run has its match, the IQM difference and
the speed-up resample them as pairs (:func:`uges_cli.report.groups.matched_rows`).

The tests: one primary comparison (``--primary``, default UGES against the baseline on
the smallest amount of data both ran on) is read uncorrected; the other final-score
comparisons, UGES against every other sampler at every amount of data, are one family
under Holm's correction (:func:`uges_cli.report.stats.holm`), for the difference and
the equivalence tests each. The probability-of-improvement, horizon and speed-up lines
describe, each at its own level, uncorrected.

The speed-up and the human-data multiplier against the baseline are the report's
headline (:mod:`uges_cli.report.groups` computes them, :func:`uges_cli.report.text.headline`
states them); this section's data carries the same estimates and no line of its own
for them. It also reads the decisions logs to say when UGES's expert batches came
(:func:`timing_figure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from uges_cli.config.report import parse_primary
from uges_cli.report import stats
from uges_cli.report.groups import GroupSummary, SpeedComparison, compare_speed, data_label, final_score, matched_rows
from uges_cli.sampling.decisions import FILENAME as DECISIONS
from uges_cli.sampling.decisions import read_decisions, timing_stats

HORIZONS = (0.25, 0.5, 1.0)
#: The controls that hold UGES's expert share fixed and change only when the expert data comes.
MATCHED_CONTROLS = ("ratio", "shuffled", "schedule")
#: How the timing verdict names each matched control.
_CONTROL_WORDS = {"ratio": "ratio at its share", "shuffled": "its expert batches at random steps",
                  "schedule": "its expert batches on a fixed schedule"}
#: Samplers whose batches are whole-pool (all D_SOA or all D_H), so their timing can be read per step.
_WHOLE_BATCH = ("uges", "shuffled", "schedule")


@dataclass
class StatsSection:
    """What the section found: plain data for stats.json and the verdict lines."""

    lines: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    #: the lines a terminal shows: the tests, UGES against the baseline and the matched controls
    key_lines: list[str] = field(default_factory=list)
    #: how the verdicts were tested: which comparison is primary, the family Holm's correction covers
    method: str = ""


@dataclass
class Comparison:
    """UGES against one other sampler on one amount of data: the estimates, then the test's role in the family."""

    data: str
    other: str
    runs: tuple[int, int]
    poi: stats.Estimate | None = None
    diff: stats.Difference | None = None  # None with fewer than 2 seeds a group: nothing tested
    speed: SpeedComparison | None = None
    in_headline: bool = False  # the speed-up is the headline's, stated there
    horizons: dict[str, Any] = field(default_factory=dict)
    role: str = ""  # "primary" or "secondary" once tested
    p_adjusted: float | None = None  # Holm's, for a secondary comparison
    p_equivalence_adjusted: float | None = None

    @property
    def outcome(self) -> str:
        """``higher``, ``lower``, ``equivalent``, ``not shown`` or ``not measurable`` (the adjusted p where corrected)."""
        if self.diff is None:
            return "not measurable"
        return self.diff.outcome(self.p_adjusted, self.p_equivalence_adjusted)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for stats.json."""
        out: dict[str, Any] = {"other": self.other, "runs": list(self.runs)}
        if self.diff is None:
            return out
        out["final_poi"] = self.poi.to_dict()
        out["final_iqm_difference"] = {**self.diff.to_dict(), "role": self.role, "p_adjusted": self.p_adjusted,
                                       "p_equivalence_adjusted": self.p_equivalence_adjusted,
                                       "outcome": self.outcome}
        out["horizons"] = self.horizons
        out["speedup"] = self.speed.speedup.to_dict()
        out["speedup_paired"] = self.speed.paired
        return out


def _at_horizons(group) -> dict[float, np.ndarray]:
    """Each seed's score at the grid step nearest each horizon share of the grid: ``{h: [S]}``."""
    out = {}
    for h in HORIZONS:
        j = int(np.argmin(np.abs(group.grid - h * group.grid[-1])))
        out[h] = group.values[:, j]
    return out


def equivalence_margin(rep) -> float:
    """The report's equivalence margin in the metric's units: its share of the reference optimum (1 without one)."""
    return rep.options.equivalence_margin * (rep.optimum if rep.optimum is not None else 1.0)


def build_section(rep, runs: Sequence, reps: int = stats.DEFAULT_REPS) -> StatsSection:
    """The statistics section of a report (``rep``: a :class:`uges_cli.report.groups.Report`)."""
    opts, sec = rep.options, StatsSection()
    margin = equivalence_margin(rep)
    groups = {(g.sampler, g.data_key): g for g in rep.groups}
    blocks: list[tuple[dict[str, Any], list[Comparison]]] = []
    for (sampler, key), g in groups.items():
        if sampler != opts.uges:
            continue
        block: dict[str, Any] = {"data": g.data, "samplers": {}, "comparisons": []}
        comps = []
        for (other, okey), og in groups.items():
            if okey != key:
                continue
            agg = stats.aggregate(og.final_scores, reps=reps, level=opts.ci, seed=opts.seed)
            block["samplers"][other] = {"n": len(og.final_scores), "final_iqm": agg.to_dict()}
            if other != sampler:
                headline = next((sp for sp in rep.speed if sp.data == g.data and sp.other == other), None)
                comps.append(_compare(g, og, rep.threshold, opts, reps, margin, headline))
        blocks.append((block, comps))
    tests = _test_family([c for _, comps in blocks for c in comps], opts, margin, rep.optimum)
    sec.method = tests.pop("sentence")
    sec.key_lines.append(tests["summary"])
    for block, comps in blocks:
        data = block["data"]
        for c in comps:
            block["comparisons"].append(c.to_dict())
            lines = _comparison_lines(c, opts, rep.threshold)
            sec.lines.extend(lines)
            if c.other in (opts.baseline, *MATCHED_CONTROLS):
                sec.key_lines.extend(line for line in lines if "P(" not in line)
        sec.lines.extend(_horizon_lines(data, opts.uges, block["comparisons"]))
        timing_line = _timing_adds_line(data, opts.uges, block["comparisons"])
        if timing_line:
            sec.lines.append(timing_line)
            sec.key_lines.append(timing_line)
    sec.data["tests"] = tests
    sec.data["by_data"] = [block for block, _ in blocks]
    sec.data["multipliers"] = [m.to_dict() for m in rep.multipliers]
    sec.data["timing"] = timing_summary(runs)
    for name, t in sec.data["timing"].items():
        sec.lines.append(f"expert batches of {name}: share {t['share']:.2f}, pool switches {t['switch_ratio']:.2f}x "
                         f"those of independent draws, longest expert run {t['longest_expert_run']}")
    return sec


def _compare(g: GroupSummary, og: GroupSummary, threshold, opts, reps, margin,
             headline: SpeedComparison | None = None) -> Comparison:
    """UGES's group ``g`` against ``og``; ``headline``: the report's speed comparison of the pair, if it has one."""
    level, seed = opts.ci, opts.seed
    u_final, o_final = g.final_scores, og.final_scores
    c = Comparison(g.data, og.sampler, (len(u_final), len(o_final)))
    if min(c.runs) < 2:
        return c
    c.poi = stats.probability_of_improvement(u_final, o_final, reps=reps, level=level, seed=seed)
    rows = matched_rows(g, og)
    if rows is not None:  # the same seed's runs side by side: resampled as pairs
        u_final, o_final = u_final[rows[0]], o_final[rows[1]]
    c.diff = stats.difference_test(u_final, o_final, margin, reps=reps, level=level, seed=seed,
                                   paired=rows is not None)
    if len(g.grid) == len(og.grid) and np.allclose(g.grid, og.grid):
        uh, oh = _at_horizons(g), _at_horizons(og)
        for h in HORIZONS:
            est = stats.probability_of_improvement(uh[h], oh[h], reps=reps, level=level, seed=seed)
            c.horizons[str(h)] = {"step": float(g.grid[int(np.argmin(np.abs(g.grid - h * g.grid[-1])))]),
                                  "poi": est.to_dict()}
    c.speed, c.in_headline = headline or compare_speed(g, og, threshold, opts), headline is not None
    return c


def _test_family(comps: list[Comparison], opts, margin: float, optimum: float | None) -> dict[str, Any]:
    """Mark the primary comparison and Holm-adjust the others (in place); what was done, for stats.json and the report.

    The primary is ``opts.primary`` (default UGES against the baseline), on its ``@DATA``
    or else on the first amount of data (fewest expert trajectories) where both ran.
    """
    u, other, data = parse_primary(opts.primary or f"{opts.uges}-vs-{opts.baseline}", opts.uges)
    asked = f"{u}-vs-{other}" + (f"@{data}" if data else "")
    tested = [c for c in comps if c.diff is not None]
    primary = next((c for c in tested if c.other == other and data in (None, c.data)), None)
    family = [c for c in tested if c is not primary]
    for c, p, pe in zip(family, stats.holm([c.diff.p for c in family]),
                        stats.holm([c.diff.p_equivalence for c in family])):
        c.role, c.p_adjusted, c.p_equivalence_adjusted = "secondary", float(p), float(pe)
    if primary is not None:
        primary.role = "primary"
    found = f"{u}-vs-{other}@{primary.data}" if primary is not None else None
    summary = (f"tests: primary {u} against {other} on {primary.data} (uncorrected)" if primary is not None
               else f"tests: primary {asked} not found")
    if family:
        summary += f"; Holm's correction over the {len(family)} other final-score comparisons"
    return {"primary": found, "primary_asked": asked,
            "family": f"final-score IQM differences of {u} against every other sampler at every amount of data, "
                      "except the primary", "family_size": len(family), "correction": "holm",
            "alpha": 1.0 - opts.ci, "equivalence_margin": margin, "equivalence_margin_share": opts.equivalence_margin,
            "summary": f"{summary}; equivalence within +-{margin:.3g}",
            "sentence": _method_sentence(opts, margin, optimum, primary, asked, len(family))}


def _method_sentence(opts, margin: float, optimum: float | None, primary: Comparison | None, asked: str,
                     family: int) -> str:
    """How the section tested, in words: the tests, the primary comparison, the family Holm's correction covers."""
    share = (f"{opts.equivalence_margin:g} of the optimum {optimum:.3g}" if optimum is not None
             else "in the metric's units: no reference optimum")
    out = [f"Tests at alpha = {1.0 - opts.ci:.3g} on the final scores' IQM difference, paired by dataset and seed "
           f"where every run has its match: a difference where the {opts.ci:.0%} interval excludes 0, equivalence "
           f"where the {max(2.0 * opts.ci - 1.0, 0.0):.0%} interval lies within +-{margin:.3g} ({share}; two "
           "one-sided tests), otherwise not shown."]
    if primary is not None:
        out.append(f"Primary comparison: {opts.uges} against {primary.other} on {primary.data}, uncorrected.")
    else:
        out.append(f"Primary comparison {asked}: no such pair with 2 or more seeds each here, so every "
                   "comparison is in the family.")
    if family:
        out.append(f"Holm's correction over the family of the {family} other final-score comparisons "
                   f"({opts.uges} against every other sampler at every amount of data), for the difference and the "
                   "equivalence tests each.")
    else:
        out.append("No other final-score comparison is tested, so there is no family to correct.")
    out.append(f"The P(...), horizon and speed-up lines describe, each at its own {opts.ci:.0%} level, uncorrected.")
    return " ".join(out)


def _comparison_lines(c: Comparison, opts, threshold: float) -> list[str]:
    """The verdict lines of one comparison: P(UGES > other), the tested IQM difference, the speed-up if not the headline's."""
    u, o = opts.uges, c.other
    if c.diff is None:
        return [f"[{c.data}] {u} against {o}: fewer than 2 seeds each, no interval and no verdict"]
    role = "primary" if c.role == "primary" else "secondary"
    lines = [stats.verdict(f"[{c.data}] final score, P({u} > {o})", c.poi, 0.5),
             stats.difference_verdict(f"[{c.data}] final score ({role}), IQM({u}) - IQM({o})", c.diff, u,
                                      c.p_adjusted, c.p_equivalence_adjusted)]
    if not c.in_headline:
        lines.append(stats.verdict(f"[{c.data}] steps to {threshold:g} (on the evaluation grid), {o} / {u}",
                                   c.speed.speedup, 1.0, ".2f", "x"))
    return lines


def _horizon_lines(data: str, u: str, comparisons: list[dict[str, Any]]) -> list[str]:
    """P(UGES > other) at a quarter, half and all of training, one line per comparison."""
    lines = []
    for c in comparisons:
        for h, v in (c.get("horizons") or {}).items():
            est = stats.Estimate(**v["poi"])
            lines.append(stats.verdict(f"[{data}] at step {v['step']:g} ({float(h):.0%} of training), "
                                       f"P({u} > {c['other']})", est, 0.5))
    return lines


def _timing_adds_line(data: str, u: str, comparisons: list[dict[str, Any]]) -> str | None:
    """Whether UGES's timing adds anything over its expert share, in words (None without the controls).

    Against each matched control, the final score's tested IQM difference (its
    outcome, Holm-adjusted where it is in the family) and the speed-up's interval,
    both ways: higher or faster is a gain, lower or slower a loss. "Adds nothing"
    only where every control is equivalent within the margin and no speed-up
    interval excludes 1; where neither a difference nor equivalence is shown,
    the line says so.
    """
    against = {c["other"]: c for c in comparisons if c["other"] in MATCHED_CONTROLS and "final_iqm_difference" in c}
    if not against:
        return None
    gains, losses, equivalent, open_ = [], [], [], []
    by_speed = False
    for o, c in against.items():
        diff = c["final_iqm_difference"]
        sp = stats.Estimate(**c["speedup"]) if "speedup" in c else None
        if diff["outcome"] == "higher":
            gains.append(f"scores higher than {o}")
        elif diff["outcome"] == "lower":
            losses.append(f"scores lower than {o}")
        elif diff["outcome"] == "equivalent":
            equivalent.append(o)
        else:
            open_.append(o)
        if sp is not None and sp.lo > 1.0:
            gains.append(f"learns faster than {o}")
        if sp is not None and sp.hi < 1.0:
            losses.append(f"is slower than {o}")
        by_speed = by_speed or (sp is not None and sp.excludes(1.0))
    margin = next(iter(against.values()))["final_iqm_difference"]["margin"]
    head = f"[{data}] {u}'s timing"
    why = ", each significant" + (" (a speed-up by its interval, uncorrected)" if by_speed else "")
    if gains and losses:
        return (f"{head} has mixed effects over its expert share: it {' and '.join(gains)} but "
                f"{' and '.join(losses)}{why}")
    if losses:
        return f"{head} costs against its expert share: it {' and '.join(losses)}{why}"
    if gains:
        return f"{head} adds to its expert share: it {' and '.join(gains)}{why}"
    names = " and ".join(f"{o} ({_CONTROL_WORDS[o]})" for o in against)
    if not open_:
        return (f"{head} adds nothing beyond +-{margin:.3g} to the final score over its expert share: equivalent "
                f"to {names} (two one-sided tests), and no speed-up interval excludes 1")
    eq = f"equivalent to {' and '.join(equivalent)}; " if equivalent else ""
    return (f"{head}: a gain or a loss over its expert share is not shown: {eq}against {' and '.join(open_)} "
            f"neither a difference nor equivalence within +-{margin:.3g}")


def timing_summary(runs: Sequence) -> dict[str, dict[str, float]]:
    """Timing statistics of every run with a decisions log whose batches are whole-pool (UGES, its timing controls)."""
    out = {}
    for r in runs:
        path = Path(r.path) / DECISIONS
        if r.sampler not in _WHOLE_BATCH or not path.exists():
            continue
        d = read_decisions(path)
        t = timing_stats(d.expert_share >= 1.0)
        out[r.name] = {"share": t.share, "switch_ratio": t.switch_ratio if math.isfinite(t.switch_ratio) else 0.0,
                       "longest_expert_run": t.longest_expert_run, "mean_expert_run": t.mean_expert_run}
    return out


def timing_figure(runs: Sequence, bins: int = 40):
    """When expert batches came: a raster per run (UGES and shuffled) over the share per step bin.

    Returns a matplotlib Figure, or None when no run has a decisions log.
    """
    logs = [(r, read_decisions(Path(r.path) / DECISIONS)) for r in runs
            if (Path(r.path) / DECISIONS).exists() and r.sampler in (*_WHOLE_BATCH, "ratio", "naive")]
    if not logs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    rows = [(r, d) for r, d in logs if r.sampler in _WHOLE_BATCH]
    colours = {"uges": "C0", "shuffled": "C1", "schedule": "C2"}
    for i, (r, d) in enumerate(rows):
        steps = d.step[d.expert_share >= 1.0]
        top.vlines(steps, i + 0.1, i + 0.9, linewidth=0.4, color=colours[r.sampler])
    top.set_yticks(np.arange(len(rows)) + 0.5, [r.name for r, _ in rows], fontsize=6)
    top.set_title("expert (D_H) batches per step: UGES (blue), shuffled timing (orange), schedule (green)")
    by_sampler: dict[str, list[np.ndarray]] = {}
    for r, d in logs:
        edges = np.linspace(0, d.step.max(), bins + 1)
        idx = np.clip(np.digitize(d.step, edges) - 1, 0, bins - 1)
        share = np.bincount(idx, weights=d.expert_share, minlength=bins) / np.maximum(np.bincount(idx, minlength=bins), 1)
        by_sampler.setdefault(r.sampler, []).append((0.5 * (edges[1:] + edges[:-1]), share))
    for s, curves in by_sampler.items():
        x = curves[0][0]
        y = np.mean([c[1] for c in curves if len(c[1]) == len(x)], axis=0)
        bottom.plot(x, y, label=f"{s} (n={len(curves)})")
    bottom.set_xlabel("gradient step")
    bottom.set_ylabel("expert share")
    bottom.legend(fontsize=7)
    return fig


def profiles_figure(rep, runs: Sequence, reps: int = 500):
    """Performance profiles of the final scores (rliable): share of runs above each tau, per sampler.

    One panel per amount of data that has UGES runs; returns a matplotlib Figure,
    or None when there are none, and the profiles as plain data.
    """
    opts = rep.options
    by_group: dict[tuple, list] = {}
    for r in runs:
        if r.evals:
            by_group.setdefault(r.data_key, {}).setdefault(r.sampler, []).append(final_score(r, opts.metric))
    keys = [k for k, v in by_group.items() if opts.uges in v]
    if not keys:
        return None, {}
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    everything = np.array([x for k in keys for v in by_group[k].values() for x in v], dtype=float)
    everything = everything[np.isfinite(everything)]
    lo, hi = (float(everything.min()), float(everything.max())) if len(everything) else (0.0, 1.0)
    taus = np.linspace(lo, hi if hi > lo else lo + 1.0, 41)
    fig = Figure(figsize=(3.2 * min(len(keys), 4), 3.0 * math.ceil(len(keys) / 4)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(math.ceil(len(keys) / 4), min(len(keys), 4), sharey=True, squeeze=False)).ravel()
    data = {}
    for ax, key in zip(axes, sorted(keys, key=str)):
        label = data_label(key, [])
        data[label] = {}
        for i, (sampler, scores) in enumerate(sorted(by_group[key].items())):
            x = np.asarray(scores, dtype=float)
            x = x[np.isfinite(x)]
            if not len(x):
                continue
            p, plo, phi = stats.performance_profile(x, taus, reps=reps, level=opts.ci, seed=opts.seed)
            ax.plot(taus, p, label=sampler, color=f"C{i}")
            ax.fill_between(taus, plo, phi, color=f"C{i}", alpha=0.15, linewidth=0)
            data[label][sampler] = {"tau": taus.tolist(), "profile": p.tolist(), "lo": plo.tolist(), "hi": phi.tolist()}
        ax.set_title(label, fontsize=9)
        ax.set_xlabel(f"final {opts.metric} (tau)")
    axes[0].set_ylabel("share of runs > tau")
    axes[0].legend(fontsize=6)
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    return fig, data
