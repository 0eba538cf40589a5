"""What ``uges report`` computes and writes, apart from the command (:mod:`uges_cli.commands.report`).

- :mod:`~uges_cli.report.runs` reads the training runs (``RunRecord``);
- :mod:`~uges_cli.report.groups` groups them by sampler and data and computes each
  group's curve, scores and the comparisons (``build_report`` -> ``Report``), with
  the statistics of :mod:`~uges_cli.report.stats` (one definition of each estimate);
- :mod:`~uges_cli.report.verdicts` adds the statistics section (rliable aggregates,
  matched controls, verdict lines);
- :mod:`~uges_cli.report.text` (scores.csv, summary.md, the headline) and
  :mod:`~uges_cli.report.figures` (matplotlib) present the result.

Nothing here imports typer or the commands; only ``figures`` and ``verdicts`` need matplotlib.
"""

from uges_cli.config.report import METRICS, ReportOptions, parse_formats
from uges_cli.report.groups import Report, RunRecord, build_report

__all__ = ["METRICS", "Report", "ReportOptions", "RunRecord", "build_report", "parse_formats"]
