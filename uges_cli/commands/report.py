"""``uges report``: compare training runs across samplers, seeds and amounts of expert data.

Reads every training run under the given run directories (or the training runs
given directly), computes what :mod:`uges_cli.report` describes, and writes into
``<first run>/report/`` (or ``--out``), replacing the folder as a whole with
``--force``:

    curves.<fmt>           learning curves: mean over seeds and 95% bootstrap band, per
                           sampler, against gradient steps; with several amounts of data,
                           one panel per amount, side by side on shared axes
    curves-<data>.<fmt>    one amount of data per figure, when there are several
    sweep.<fmt>            IQM score (AUC or final) against expert trajectories, per
                           sampler, with its bootstrap band: what the multiplier reads
    scores.csv             one row per sampler and amount of data: final and best scores,
                           steps to the threshold, AUC
    report.json            all of it, with the curves, the options and both sample-complexity
                           measures
    summary.md             a short summary, with the command that regenerates it, and the
                           statistics section's verdict lines
    stats.json             the statistics section (:mod:`uges_cli.report.verdicts`):
                           IQM with stratified-bootstrap intervals, probability of
                           improvement at several horizons, speed-ups on the evaluation
                           grid, the expert-data multipliers (the same estimates as
                           report.json's), the final scores' paired difference and
                           equivalence tests with their p-values (raw and Holm-adjusted),
                           which comparison is primary and which family Holm's
                           correction covers, and the verdict lines
    profiles.<fmt>         performance profiles of the final scores, per amount of data
    timing.<fmt>           when the expert batches came (runs with a decisions log)

Figures are PNG unless ``formats`` asks for SVG and/or PDF too (or instead).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from uges_cli.config.report import METRICS, ReportOptions, parse_formats
from uges_cli.report.figures import report_figures, save_figure
from uges_cli.report.groups import Report, build_report, finite_json
from uges_cli.report.runs import REPORT_DIR, default_out, load_runs
from uges_cli.report.text import csv_text, headline, regenerate_command, score_rows, summary_md
from uges_cli.report.verdicts import build_section, profiles_figure, timing_figure
from uges_cli.storage.atomic import atomic_dir, to_json
from uges_cli.storage.run_paths import run_relative


@dataclass
class ReportResult:
    """What ``report`` produced."""

    out: Path
    report: Report
    files: list[Path]
    #: the statistics section's key verdict lines (the terminal shows them)
    verdicts: list[str] = field(default_factory=list)

    @property
    def plot(self) -> Path:
        """The overview figure (``curves.png``, or the first format asked for)."""
        return next(p for p in self.files if p.stem == "curves")


def report(paths: Sequence[Path], opts: ReportOptions, out: Path | None = None, force: bool = False) -> ReportResult:
    """Build the report of the training runs under ``paths`` and write its files.

    Args:
        paths: run directories and/or training run folders.
        opts: what to measure and which figure formats to write (see :class:`ReportOptions`).
        out: output folder; default ``<first run>/report``.
        force: replace an existing output folder.

    Raises:
        UsageError: bad options, runs on different envs, no threshold possible.
        UgesError: a path holds no training runs, or the output exists without ``force``.
    """
    opts.validate()
    formats = parse_formats(opts.formats)
    paths = [Path(p) for p in paths]
    runs, ref_max = load_runs(paths)
    rep = build_report(runs, opts, ref_max)
    out = Path(out) if out is not None else default_out(paths)
    rows = score_rows(rep)
    # Run from the folder that holds the report folder (the run directory for RUN/report): the
    # report names the runs relative to it, never by where they lay (storage.run_paths).
    base = out.absolute().parent
    shown = [Path(run_relative(p, base)) for p in paths]
    command = regenerate_command(shown, opts, Path(run_relative(out, base)))
    figures = report_figures(rep)  # built before the folder is touched: a failure leaves nothing behind
    section = build_section(rep, runs, reps=opts.n_boot)
    profiles, profile_data = profiles_figure(rep, runs, reps=min(opts.n_boot, 500))
    timing = timing_figure(runs)
    figures += [(stem, fig) for stem, fig in (("profiles", profiles), ("timing", timing)) if fig is not None]
    stats_data = finite_json({**section.data, "profiles": profile_data, "verdicts": section.lines})
    names: list[str] = []
    with atomic_dir(out, force=force, what="report folder") as tmp:
        for stem, fig in figures:
            names += [p.name for p in save_figure(fig, tmp / stem, formats)]
        figure_names = list(names)
        (tmp / "scores.csv").write_text(csv_text(rows))
        (tmp / "report.json").write_text(to_json({**rep.to_dict(), "command": command, "command_from": "the folder holding this report folder",
                                               "paths": list(map(str, shown))}))
        (tmp / "stats.json").write_text(to_json(stats_data))
        names += ["scores.csv", "report.json", "stats.json", "summary.md"]
        (tmp / "summary.md").write_text(summary_md(rep, rows, figure_names, command)
                                        + _verdicts_md(section.lines, section.method))
    return ReportResult(out, rep, [out / n for n in names], section.key_lines)


def _verdicts_md(lines: Sequence[str], method: str) -> str:
    """The statistics section of summary.md: how the verdicts were tested, then every verdict line."""
    if not lines:
        return ""
    return ("\n## Statistics (rliable: IQM, stratified bootstrap, probability of improvement)\n\n"
            "An effect is claimed only where its interval excludes 0 (a difference), 0.5 (a probability of "
            "improvement) or 1 (a ratio); \"no difference\" only where an equivalence test shows it; anything else "
            "is \"not shown\" (stats.json has every number). "
            "The speed-up and the multiplier against the baseline are under Sample complexity, each once.\n\n"
            + (f"{method}\n\n" if method else "") + "".join(f"- {line}\n" for line in lines))


__all__ = ["REPORT_DIR", "METRICS", "ReportOptions", "ReportResult", "report", "load_runs", "score_rows", "headline"]
