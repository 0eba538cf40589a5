"""``uges report``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Sequence

from uges_cli.config.schema import MAX_BOOT, MAX_EPISODES, MAX_SEED, check_bounds, option
from uges_cli.errors import UsageError

#: Metrics a report can plot: name -> the field of an eval record.
METRICS = {"return": "return_mean", "success": "success_rate", "normalized": "normalized_score"}
#: How each metric is named on axes and in the summary.
METRIC_LABELS = {"return": "eval return", "success": "success rate", "normalized": "normalized score"}
#: Scores that summarise a curve for the human-data multiplier.
MATCH_SCORES = ("auc", "final")
#: File formats the report's figures can be written in.
FIGURE_FORMATS = ("png", "svg", "pdf")
#: ``--primary``: SAMPLER-vs-SAMPLER, optionally @DATA (a data label of the report: ``e10+s50``, or a dataset name).
PRIMARY_FORM = re.compile(r"(?P<a>[^@\s]+?)-vs-(?P<b>[^@\s]+?)(?:@(?P<data>[^@\s]+))?")


def parse_primary(text: str, measured: str) -> tuple[str, str, str | None]:
    """``"uges-vs-naive@e10+s50"`` -> ``("uges", "naive", "e10+s50")`` (no ``@DATA``: None).

    Raises:
        UsageError: not of the form SAMPLER-vs-SAMPLER[@DATA], or the first sampler is not
            ``measured`` (every comparison of the report is the measured sampler against another).
    """
    m = PRIMARY_FORM.fullmatch(text.strip())
    if m is None:
        raise UsageError(f"--primary is SAMPLER-vs-SAMPLER or SAMPLER-vs-SAMPLER@DATA (e.g. "
                         f"{measured}-vs-naive@e10+s50), got {text!r}")
    a, b = m["a"], m["b"]
    if a != measured or b == measured:
        raise UsageError(f"--primary compares the measured sampler (--uges-sampler {measured}) with another: "
                         f"{measured}-vs-SAMPLER, got {text!r}")
    return a, b, m["data"]


def parse_formats(values: Sequence[str]) -> list[str]:
    """``["png", "svg,pdf"]`` -> ``["png", "svg", "pdf"]``: repeated and/or comma-separated, in order, once each.

    Raises:
        UsageError: an unknown format, or none at all.
    """
    out: list[str] = []
    for v in values:
        for part in str(v).split(","):
            fmt = part.strip().lower().removeprefix(".")
            if not fmt:
                continue
            if fmt not in FIGURE_FORMATS:
                raise UsageError(f"unknown --format {part.strip()!r} (known: {', '.join(FIGURE_FORMATS)})")
            if fmt not in out:
                out.append(fmt)
    if not out:
        raise UsageError(f"--format needs at least one of {', '.join(FIGURE_FORMATS)}")
    return out


@dataclass
class ReportOptions:
    """Options of ``uges report`` (each field's help says what it is).

    ``metric``: ``return`` (eval return), ``success`` (success rate) or
    ``normalized`` (0 = random, 100 = reference optimum). ``tolerance``: naive
    "follows" UGES when its score is at least UGES's minus this share of the
    reference optimum. ``equivalence_margin``: two samplers' final scores are
    equivalent when their IQM difference lies within this share of the reference
    optimum (the metric's units where there is none; 0.05 = 0.05 of Monolith's
    return of 1.0, 5 normalised points). ``primary``: the one comparison tested
    without correction; every other final-score comparison is in Holm's family.
    ``ci`` and ``seed``: the confidence level of bands and intervals (and
    ``1 - ci`` the tests' level), and the bootstrap's seed. ``formats`` is not
    part of the measurement, so report.json leaves it out.
    """

    metric: str = option("return", help="return | success | normalized.")
    target: float = option(0.8, help="Share of the reference optimum that counts as learned.")
    threshold: float | None = option(
        None, help="An absolute threshold in the metric's units instead of --target.")
    match: str = option("auc", help="How naive 'follows' UGES in the expert-data sweep: auc (whole curve) | final.")
    tolerance: float = option(0.05, help="Naive matches UGES within this share of the optimum.", minimum=0)
    equivalence_margin: float = option(
        0.05, flag="--margin",
        help="Equivalence margin: final scores are equivalent (TOST) when their IQM difference is within this "
             "share of the optimum.",
        interval=(0, 1, "(]"), domain="a share of the optimum")
    primary: str | None = option(
        None, help="The primary comparison, SAMPLER-vs-SAMPLER\\[@DATA], tested uncorrected; Holm's correction for "
        "the rest \\[default: UGES vs the baseline on the smallest data both ran on].")
    uges: str = option("uges", flag="--uges-sampler", help="The sampler measured.")
    baseline: str = option("naive", help="The sampler it is compared with.")
    uges_expert: int | None = option(
        None, help="Expert trajectories of the UGES runs the multiplier starts from \\[default: each].",
        positive=True, maximum=MAX_EPISODES)
    n_boot: int = option(2000, help="Bootstrap resamples.", positive=True, maximum=MAX_BOOT)
    ci: float = option(0.95, help="Confidence level of the bands and intervals, in (0, 1).", interval=(0, 1, "()"))
    seed: int = option(0, help="Seed of the bootstrap resamples.", minimum=0, maximum=MAX_SEED)
    formats: list[str] = option(
        factory=lambda: ["png"], flag="--format", cli_type=list[str], cli_default=None, parse=parse_formats,
        help="Figure format: png | svg | pdf; repeat or comma-separate for several \\[default: png].")

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        check_bounds(self)  # first: every number in its declared range, whatever the other options
        if self.metric not in METRICS:
            raise UsageError(f"unknown metric {self.metric!r} (known: {', '.join(METRICS)})")
        if self.match not in MATCH_SCORES:
            raise UsageError(f"unknown --match {self.match!r} (known: {', '.join(MATCH_SCORES)})")
        if not 0 < self.target <= 1.5:
            raise UsageError(f"--target is a share of the optimum, in (0, 1.5], got {self.target}")
        if self.primary is not None:
            parse_primary(self.primary, self.uges)
        parse_formats(self.formats)


@dataclass(kw_only=True)
class ReportCommand(ReportOptions):
    """``uges report``'s command line (and ``--config`` file): which runs, where the report goes, and the options.

    The runs and the output folder say where the report reads and writes, not what it
    measures: report.json records them apart from :meth:`options`.
    """

    runs: list[str] = option(argument=True, cli_type=list[Path],
                             help="Run directories and/or training runs (RUN/train/<name>), all on one env.")
    out: str | None = option(None, cli_type=Path, help="Output folder \\[default: <first run>/report].")
    force: bool = option(False, help="Replace an existing output folder.")

    def options(self) -> ReportOptions:
        """What the report measures and how it draws it, without where it reads and writes."""
        return ReportOptions(**{f.name: getattr(self, f.name) for f in fields(ReportOptions)})
