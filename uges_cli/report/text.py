"""The report in words and tables: the scores table (``scores.csv``, the terminal), the headline, ``summary.md``."""

from __future__ import annotations

import csv
import io
import math
import shlex
from dataclasses import fields
from pathlib import Path, PurePath
from typing import Any, Sequence

from uges_cli.config.report import METRIC_LABELS, ReportOptions, parse_formats
from uges_cli.config.schema import default_of, flag_of, meta_of
from uges_cli.report import stats
from uges_cli.report.groups import Report

#: Figure formats a markdown viewer shows inline, in order of preference.
EMBEDDABLE = (".png", ".svg")
#: Report options the regenerating command states even at their defaults (what a reader looks for first).
STATED_OPTIONS = ("metric", "target", "match", "tolerance")


def fmt(v: float | None, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant digits, thousands separated, ``-`` for none."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:,.0f}"


def score_rows(rep: Report) -> list[dict[str, Any]]:
    """One row per group: the table of ``scores.csv`` and the terminal."""
    rows = []
    for g in rep.groups:
        rows.append({
            "data": g.data,
            "expert_trajectories": g.expert_trajectories,
            "soa_trajectories": g.soa_trajectories,
            "sampler": g.sampler,
            "seeds": len(g.seeds),
            "last_step": int(g.last_step) if math.isfinite(g.last_step) else None,
            "final_mean": g.final[0],
            "final_lo": g.final[1],
            "final_hi": g.final[2],
            "best": g.best,
            "best_step": int(g.best_step) if g.best_step is not None else None,
            "steps_to_target": g.steps_to_target,
            "auc": g.auc,
            "eval_mean": (g.final_eval or {}).get("mean"),
        })
    return rows


def csv_text(rows: list[dict[str, Any]]) -> str:
    """``rows`` as CSV with a header; missing and non-finite values as empty cells."""
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                        for k, v in r.items()})
    return buf.getvalue()


def _measured(claim: str, est: stats.Estimate, no_effect: float, fmt: str, seeds: int) -> str:
    """``claim = value [interval]: verdict``, or the value alone where a group has fewer than 2 seeds."""
    if seeds < 2:
        return f"{claim} = {est.text(fmt, 'x', interval=False)} (fewer than 2 seeds a group: no interval, no verdict)"
    return stats.verdict(claim, est, no_effect, fmt, "x")


def headline(rep: Report) -> list[str]:
    """The two sample-complexity measures in sentences, each stated once (terminal and summary)."""
    o = rep.options
    lines = []

    def reach(sampler: str, steps: float | None) -> str:
        return f"{sampler} in {fmt(steps)} steps" if steps is not None else f"{sampler} never"

    for s in rep.speed:
        claim = f"speed-up ({o.baseline} / {o.uges} steps)"
        lines.append(
            f"speed of learning ({s.data}, threshold {rep.threshold:.3g}, IQM over seeds on the evaluation grid): "
            f"{reach(o.uges, s.uges_steps)}, {reach(o.baseline, s.baseline_steps)}; "
            f"{_measured(claim, s.speedup, 1.0, '.2f', min(s.seeds))} (paper: about 2x)"
            + (f"; {s.note}" if s.note else "")
        )
    if not rep.speed:
        lines.append(f"speed of learning: needs {o.uges} and {o.baseline} runs on the same data")
    for m in rep.multipliers:
        need = f"{m.baseline_needed}" if m.baseline_needed is not None else "more than the sweep's largest"
        sweep = ", ".join(str(k) for k, _ in m.sweep)
        lines.append(
            f"human-data efficiency: {o.uges} with {m.uges_expert} expert trajectories scores "
            f"{m.uges_score:.3g} ({o.match}, IQM over seeds); {o.baseline} needs {need} "
            f"(sweep {sweep}; tolerance {m.tolerance:g}); "
            f"{_measured('multiplier', m.multiplier, 1.0, '.1f', m.min_seeds)} (paper: about 5x)"
            + (f"; {m.note}" if m.note else "")
        )
    if not rep.multipliers:
        lines.append("human-data efficiency: needs a sweep over the amount of expert data")
    return lines


def figure_lines(figures: Sequence[str]) -> list[str]:
    """Markdown for the figure files: each figure shown once (PNG, else SVG), its other formats linked."""
    by_stem: dict[str, list[str]] = {}
    for f in figures:
        by_stem.setdefault(PurePath(f).stem, []).append(f)
    out = []
    for files in by_stem.values():
        shown = next((f for ext in EMBEDDABLE for f in files if f.endswith(ext)), None)
        others = [f for f in files if f != shown]
        line = f"![{shown}]({shown})" if shown else ""
        if others:
            links = ", ".join(f"[{f}]({f})" for f in others)
            line = f"{line} (also {links})" if shown else links
        out.append(line)
    return out


def summary_md(rep: Report, rows: list[dict[str, Any]], figures: Sequence[str], command: str) -> str:
    """``summary.md``: the scores table, the headline, the figures, notes and the command that regenerates it."""
    o = rep.options
    n_runs = sum(len(g.runs) for g in rep.groups)
    thr = (f"{o.target:g} x the reference optimum {rep.optimum:.3g} = {rep.threshold:.3g}"
           if o.threshold is None else f"{rep.threshold:.3g} (given)")
    out = [
        f"# uges report: {rep.env_id}",
        "",
        f"{n_runs} training runs in {len(rep.groups)} groups (sampler x amount of data). "
        f"Metric: {METRIC_LABELS[o.metric]} of the periodic online evaluations; threshold {thr}. "
        f"Bands and intervals: {o.ci:.0%} percentile bootstrap over seeds ({o.n_boot} resamples).",
        "",
        "## Scores",
        "",
        "| data | sampler | seeds | steps | final [CI] | best (step) | steps to threshold | AUC |",
        "|---|---|---:|---:|---|---|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r['data']} | {r['sampler']} | {r['seeds']} | {fmt(r['last_step'])} | "
            f"{fmt(r['final_mean'])} [{fmt(r['final_lo'])}, {fmt(r['final_hi'])}] | "
            f"{fmt(r['best'])} ({fmt(r['best_step'])}) | "
            f"{fmt(r['steps_to_target']) if r['steps_to_target'] is not None else 'not reached'} | "
            f"{fmt(r['auc'])} |"
        )
    if rep.behaviour:
        out += ["", "## The data's own behaviour", ""] + [f"- {line}" for line in rep.behaviour]
    out += ["", "## Sample complexity", ""] + [f"- {line}" for line in headline(rep)]
    out += ["", "## Plots", ""] + figure_lines(figures)
    if rep.notes:
        out += ["", "## Notes", ""] + [f"- {n}" for n in rep.notes]
    out += ["", "## Regenerate", "", "From the folder that holds this report folder (the run directory, for a report in "
            "RUN/report):", "", "    " + command, ""]
    return "\n".join(out)


def _cli_value(value: Any) -> str:
    """An option's value as typed: floats in their shortest exact form, so the command gives the same numbers."""
    return repr(float(value)) if isinstance(value, float) else str(value)


def regenerate_command(paths: Sequence[Path], opts: ReportOptions, out: Path) -> str:
    """The ``uges report`` command line that writes this report again, into ``out``.

    Every option that is not at its default is on it (the main ones always), so
    running it gives the same numbers, whether the report came from the command
    line, a ``--config`` file or a recipe's ``[report]`` table.

    Raises:
        ValueError: an option that the command line cannot set differs from its default
            (a new option declared with ``cli=False``: it needs a flag before it can be stated).
    """
    args = ["uges", "report", *map(str, paths)]
    for f in fields(ReportOptions):
        value, default = getattr(opts, f.name), default_of(f)
        if f.name == "formats":
            value, default = parse_formats(value), parse_formats(default)
            if value != default:
                args.append(f"{flag_of(f)}={','.join(value)}")
            continue
        if value is None or (value == default and f.name not in STATED_OPTIONS):
            continue
        if not meta_of(f).cli:
            raise ValueError(f"report option {f.name} = {value!r} has no command-line flag to regenerate it with")
        args += [flag_of(f), _cli_value(value)]
    return shlex.join(args + ["--out", str(out), "--force"])
