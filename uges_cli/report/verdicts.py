"""The report's statistics section: rliable aggregates, matched controls and verdicts (see :mod:`uges_cli.report.stats`).

For every amount of data with UGES runs it compares UGES with each other sampler
trained on the same amount, over seeds (each seed with its own mix draw):

- final score: IQM with a stratified-bootstrap interval per sampler, the
  probability that a UGES run beats a run of the other sampler, and the IQM
  difference; the final score is a run's separate ``uges eval`` (unseen starts)
  when there is one, else its last training-time evaluation;
- several horizons (a quarter, half and all of training): the same comparison
  on the evaluations at those steps;
- speed of learning against the samplers other than the baseline: the ratio of
  grid steps to the threshold (other / UGES, :func:`uges_cli.report.groups.compare_speed`);
- whether UGES's timing adds anything over its expert share: UGES against the
  matched controls, in both directions.

The speed-up and the human-data multiplier against the baseline are the report's
headline (:mod:`uges_cli.report.groups` computes them, :func:`uges_cli.report.text.headline`
states them); this section's data carries the same estimates and no line of its own
for them. Each comparison ends in a verdict line that claims an effect only where the
interval excludes no effect (:func:`uges_cli.report.stats.verdict`). It also reads the
decisions logs to say when UGES's expert batches came (:func:`timing_figure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from uges_cli.report import stats
from uges_cli.report.groups import compare_speed, data_label, final_score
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
    #: the lines a terminal shows: UGES against the baseline and the matched controls, and the multipliers
    key_lines: list[str] = field(default_factory=list)


def _at_horizons(group) -> dict[float, np.ndarray]:
    """Each seed's score at the grid step nearest each horizon share of the grid: ``{h: [S]}``."""
    out = {}
    for h in HORIZONS:
        j = int(np.argmin(np.abs(group.grid - h * group.grid[-1])))
        out[h] = group.values[:, j]
    return out


def build_section(rep, runs: Sequence, reps: int = stats.DEFAULT_REPS) -> StatsSection:
    """The statistics section of a report (``rep``: a :class:`uges_cli.report.groups.Report`)."""
    opts, sec = rep.options, StatsSection()
    level, seed = opts.ci, opts.seed
    by_group: dict[tuple, list] = {}
    for r in runs:
        if r.evals:
            by_group.setdefault((r.sampler, r.data_key), []).append(r)
    groups = {(g.sampler, g.data_key): g for g in rep.groups}
    comparisons = []
    for (sampler, key), g in groups.items():
        if sampler != opts.uges:
            continue
        u_final = np.array([final_score(r, opts.metric) for r in by_group[(sampler, key)]])
        block = {"data": g.data, "samplers": {}, "comparisons": []}
        for (other, okey), og in groups.items():
            if okey != key:
                continue
            o_final = np.array([final_score(r, opts.metric) for r in by_group[(other, okey)]])
            agg = stats.aggregate(o_final, reps=reps, level=level, seed=seed)
            block["samplers"][other] = {"n": len(o_final), "final_iqm": agg.to_dict()}
            if other == sampler:
                continue
            headline = next((sp for sp in rep.speed if sp.data == g.data and sp.other == other), None)
            comp = _compare(g, og, u_final, o_final, rep.threshold, opts, reps, headline)
            block["comparisons"].append(comp["data"])
            sec.lines.extend(comp["lines"])
            if other in (opts.baseline, *MATCHED_CONTROLS):
                sec.key_lines.extend(line for line in comp["lines"] if "IQM(" not in line)
        comparisons.append(block)
        sec.lines.extend(_horizon_lines(g.data, opts.uges, block["comparisons"]))
        timing_line = _timing_adds_line(g.data, opts.uges, block["comparisons"])
        if timing_line:
            sec.lines.append(timing_line)
            sec.key_lines.append(timing_line)
    sec.data["by_data"] = comparisons
    sec.data["multipliers"] = [m.to_dict() for m in rep.multipliers]
    sec.data["timing"] = timing_summary(runs)
    for name, t in sec.data["timing"].items():
        sec.lines.append(f"expert batches of {name}: share {t['share']:.2f}, pool switches {t['switch_ratio']:.2f}x "
                         f"those of independent draws, longest expert run {t['longest_expert_run']}")
    return sec


def _compare(g, og, u_final, o_final, threshold, opts, reps, headline=None) -> dict[str, Any]:
    """UGES's group ``g`` against ``og``; ``headline``: the report's speed comparison of the pair, if it has one."""
    level, seed, u, o = opts.ci, opts.seed, opts.uges, og.sampler
    if min(len(u_final), len(o_final)) < 2:
        return {"data": {"other": o, "runs": [len(u_final), len(o_final)]},
                "lines": [f"[{g.data}] {u} against {o}: fewer than 2 seeds each, no interval and no verdict"]}
    poi = stats.probability_of_improvement(u_final, o_final, reps=reps, level=level, seed=seed)
    diff = stats.aggregate_difference(u_final, o_final, reps=reps, level=level, seed=seed)
    lines = [stats.verdict(f"[{g.data}] final score, P({u} > {o})", poi, 0.5),
             stats.verdict(f"[{g.data}] final score, IQM({u}) - IQM({o})", diff, 0.0, ".3f")]
    data: dict[str, Any] = {"other": o, "final_poi": poi.to_dict(), "final_iqm_difference": diff.to_dict(),
                            "horizons": {}}
    if len(g.grid) == len(og.grid) and np.allclose(g.grid, og.grid):
        uh, oh = _at_horizons(g), _at_horizons(og)
        for h in HORIZONS:
            est = stats.probability_of_improvement(uh[h], oh[h], reps=reps, level=level, seed=seed)
            data["horizons"][str(h)] = {"step": float(g.grid[int(np.argmin(np.abs(g.grid - h * g.grid[-1])))]),
                                        "poi": est.to_dict()}
    speed = headline or compare_speed(g, og, threshold, opts)
    data["speedup"] = speed.speedup.to_dict()
    if headline is None:
        lines.append(stats.verdict(f"[{g.data}] steps to {threshold:g} (on the evaluation grid), {o} / {u}",
                                   speed.speedup, 1.0, ".2f", "x"))
    return {"data": data, "lines": lines}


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

    An interval above no effect against a matched control is a gain, one below it a
    loss; only where neither exists does the timing add nothing measurable.
    """
    against = {c["other"]: c for c in comparisons if c["other"] in MATCHED_CONTROLS and "final_poi" in c}
    if not against:
        return None
    gains, losses = [], []
    for o, c in against.items():
        poi = stats.Estimate(**c["final_poi"])
        sp = stats.Estimate(**c["speedup"]) if "speedup" in c else None
        if poi.lo > 0.5 or (sp is not None and sp.lo > 1.0):
            gains.append(o)
        if poi.hi < 0.5:
            losses.append(f"scores lower than {o}")
        if sp is not None and sp.hi < 1.0:
            losses.append(f"is slower than {o}")
    names = " and ".join(f"{o} ({_CONTROL_WORDS[o]})" for o in against)
    if losses:
        head = (f"[{data}] {u}'s timing costs against its expert share: it " if not gains else
                f"[{data}] {u}'s timing has mixed effects over its expert share: it beats {' and '.join(gains)} "
                "but ")
        return head + f"{' and '.join(losses)}, with an interval excluding no effect"
    if not gains:
        return (f"[{data}] {u}'s timing adds nothing measurable over its expert share: against {names} "
                f"no interval excludes no effect")
    return (f"[{data}] {u}'s timing adds to its expert share: it beats {' and '.join(gains)} "
            "with an interval excluding no effect")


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
