"""The report's figures, drawn with matplotlib: learning curves with bootstrap bands, and the expert-data sweep.

Figures are built as :class:`matplotlib.figure.Figure` objects on the Agg canvas,
never through pyplot, so nothing here selects a backend or leaves a figure open in
a user's session. Everything is drawn under one fixed style (matplotlib's defaults,
the bundled DejaVu Sans font, a fixed SVG hash salt) and saved without the software
and date stamps, so the same report gives the same bytes in every format.

- ``curves``: with one amount of data, its learning curves; with several, a grid of
  panels, one per amount of data, on shared axes (the overview of the sweep).
- ``curves-<data>``: one amount of data per figure, when there are several.
- ``sweep``: each sampler's IQM score (AUC or final) against the expert trajectories in
  the mix, with its stratified-bootstrap band, when a sampler was trained at two or more
  amounts: the scores the human-data multiplier reads.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter, MaxNLocator

from uges_cli.config.report import METRIC_LABELS
from uges_cli.report import stats
from uges_cli.report.groups import GroupSummary, Report, data_label

#: Pixels per inch of the PNGs (a 8 x 4.8 in figure is 1000 x 600 pixels).
DPI = 125
#: Band opacity: light enough that overlapping bands and the lines on them stay readable.
BAND_ALPHA = 0.2
#: Marker of each sampler, in report order.
MARKERS = ("o", "s", "^", "D", "v", "P", "X")
#: Curves with at most this many evaluations get a marker at each.
MARKER_MAX_POINTS = 30
#: Metadata that would otherwise stamp the matplotlib version and the date into the file.
METADATA = {
    "png": {"Software": None},
    "svg": {"Creator": None, "Date": None},
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
}
# matplotlib's defaults, not the user's matplotlibrc or style, with what makes the output repeatable.
_NOT_STYLE = ("backend", "backend_fallback", "interactive")
STYLE = {
    **{k: v for k, v in matplotlib.rcParamsDefault.items() if k not in _NOT_STYLE},
    "font.family": "sans-serif",
    "font.sans-serif": ["DejaVu Sans"],  # shipped with matplotlib, so present everywhere
    "svg.hashsalt": "uges-report",  # SVG element ids from a fixed salt instead of a random one
    "svg.fonttype": "path",
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
}


@contextlib.contextmanager
def figure_style() -> Iterator[None]:
    """The fixed style, set for the duration of a build or a save and restored afterwards."""
    with matplotlib.rc_context(rc=STYLE):
        yield


def new_figure(figsize: tuple[float, float] = (8, 4.8)) -> Figure:
    """An empty figure at the report's resolution, drawn by Agg (no GUI backend); make it inside
    :func:`figure_style`."""
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


@dataclass(frozen=True)
class SamplerStyle:
    """How one sampler's line looks, the same in every figure of a report."""

    color: str
    marker: str
    linewidth: float


def sampler_styles(rep: Report) -> dict[str, SamplerStyle]:
    """A colour (matplotlib's tab10), marker and width per sampler, in report order.

    Each later sampler's line is a little thinner and has its own marker, so that
    identical curves (common in short runs) still show both samplers.
    """
    samplers = list(dict.fromkeys(g.sampler for g in rep.groups))
    return {s: SamplerStyle(f"C{i % 10}", MARKERS[i % len(MARKERS)], max(1.2, 2.8 - 0.8 * i))
            for i, s in enumerate(samplers)}


def _steps_text(v: float, _pos: int | None = None) -> str:
    return f"{v / 1000:g}k" if abs(v) >= 1000 else f"{v:g}"


def band_handle(rep: Report) -> Patch:
    """The legend entry that says what the bands are."""
    return Patch(facecolor="0.5", alpha=BAND_ALPHA * 1.5, label=f"{rep.options.ci:.0%} bootstrap band over seeds")


def draw_curves(ax: Axes, rep: Report, groups: Sequence[GroupSummary], styles: dict[str, SamplerStyle]) -> None:
    """Each group's mean curve over seeds with its band, and the threshold, on ``ax``."""
    for g in groups:
        st = styles[g.sampler]
        ax.fill_between(g.grid, g.lo, g.hi, color=st.color, alpha=BAND_ALPHA, linewidth=0)
        ax.plot(g.grid, g.mean, color=st.color, linewidth=st.linewidth, label=f"{g.sampler} (n={len(g.seeds)})",
                marker=st.marker if len(g.grid) <= MARKER_MAX_POINTS else None, markersize=2 + 1.5 * st.linewidth)
    ax.axhline(rep.threshold, color="0.35", linestyle="--", linewidth=1, label=f"threshold {rep.threshold:.3g}")
    ax.xaxis.set_major_formatter(FuncFormatter(_steps_text))


def from_zero(axes: Sequence[Axes]) -> None:
    """Start the y axis at 0 when everything drawn on ``axes`` is non-negative (scores read against 0).

    Takes every panel that shares the y axis at once, so that the limits cover all of them.
    """
    lo = min(ax.dataLim.intervaly[0] for ax in axes)
    hi = max(ax.dataLim.intervaly[1] for ax in axes)
    if math.isfinite(lo) and lo >= 0:
        for ax in axes:
            ax.set_ylim(0, hi * 1.05 if hi > 0 else 1.0)


def _legend_handles(ax: Axes, rep: Report) -> tuple[list, list[str]]:
    handles, labels = ax.get_legend_handles_labels()
    band = band_handle(rep)
    return handles + [band], labels + [band.get_label()]


def curves_figure(rep: Report, groups: Sequence[GroupSummary]) -> Figure:
    """The learning curves of one amount of data: mean over seeds and band, per sampler, against gradient steps."""
    with figure_style():
        fig = new_figure()
        ax = fig.add_subplot()
        draw_curves(ax, rep, groups, sampler_styles(rep))
        from_zero([ax])
        label = METRIC_LABELS[rep.options.metric]
        fig.suptitle(f"{rep.env_id}: {label} ({groups[0].data})")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel(label)
        ax.legend(*_legend_handles(ax, rep), loc="upper left", bbox_to_anchor=(1.02, 1), borderaxespad=0,
                  frameon=False)
    return fig


def _panel_title(g: GroupSummary) -> str:
    if g.expert_trajectories is None:
        return g.data
    soa = f", {g.soa_trajectories} SOA" if g.soa_trajectories is not None else ""
    return f"{g.data}: {g.expert_trajectories} expert{soa} trajectories"


def overview_figure(rep: Report, by_data: Sequence[Sequence[GroupSummary]]) -> Figure:
    """Every amount of data side by side: one panel of learning curves each, on shared axes."""
    n = len(by_data)
    ncols = 2 if n == 4 else min(n, 3)  # four panels read best as 2 x 2
    nrows = math.ceil(n / ncols)
    with figure_style():
        fig = new_figure(figsize=(4.2 * ncols + 0.6, 3.0 * nrows + 1.2))
        axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)
        styles = sampler_styles(rep)
        for i, groups in enumerate(by_data):
            ax = axes[i // ncols][i % ncols]
            draw_curves(ax, rep, groups, styles)
            ax.set_title(_panel_title(groups[0]), fontsize="medium")
        from_zero(list(axes.flat[:n]))
        for j in range(n, nrows * ncols):
            axes[j // ncols][j % ncols].set_visible(False)
        for col in range(ncols):  # label the steps under the lowest panel of each column
            lowest = axes[(n - 1 - col) // ncols][col]
            lowest.xaxis.set_tick_params(labelbottom=True)
            lowest.set_xlabel("gradient steps")
        label = METRIC_LABELS[rep.options.metric]
        fig.supylabel(label)
        fig.suptitle(f"{rep.env_id}: {label} by amount of data")
        # One legend for all panels: each sampler once (seed counts may differ between panels).
        entries: dict[str, object] = {}
        for ax in axes.flat:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                entries.setdefault(lab.split(" (n=")[0], h)
        band = band_handle(rep)
        entries[band.get_label()] = band
        fig.legend(list(entries.values()), list(entries), loc="outside lower center", ncols=len(entries),
                   frameon=False)
    return fig


def has_sweep(rep: Report) -> bool:
    """Whether some sampler was trained at two or more amounts of expert data."""
    ks: dict[str, set[int]] = {}
    for g in rep.groups:
        if g.expert_trajectories is not None:
            ks.setdefault(g.sampler, set()).add(g.expert_trajectories)
    return any(len(v) >= 2 for v in ks.values())


def sweep_figure(rep: Report) -> Figure:
    """Each sampler's score against the expert trajectories in the mix, with its bootstrap band over seeds.

    The score is the one the human-data multiplier reads: the IQM over seeds of each
    run's ``auc`` or ``final`` score, with its stratified-bootstrap interval.
    A dashed line marks UGES's score at the first multiplier's amount of data and a
    dotted one the amount the baseline needs to reach it, where the sweep brackets it.
    """
    o = rep.options
    by_sampler: dict[str, list[GroupSummary]] = {}
    for g in rep.groups:
        if g.expert_trajectories is not None:
            by_sampler.setdefault(g.sampler, []).append(g)
    what = "AUC (mean over steps)" if o.match == "auc" else "final"
    label = METRIC_LABELS[o.metric]
    styles = sampler_styles(rep)
    with figure_style():
        fig = new_figure()
        ax = fig.add_subplot()
        for sampler, gs in by_sampler.items():
            gs = sorted(gs, key=lambda g: g.expert_trajectories)
            x = [g.expert_trajectories for g in gs]
            lo, hi = zip(*((g.match_score.lo, g.match_score.hi) for g in gs))
            st = styles[sampler]
            ax.fill_between(x, lo, hi, color=st.color, alpha=BAND_ALPHA, linewidth=0)
            seeds = sorted({len(g.seeds) for g in gs})
            n = f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
            ax.plot(x, [g.match_score.point for g in gs], color=st.color, linewidth=st.linewidth, marker=st.marker,
                    markersize=3 + 1.5 * st.linewidth,
                    label=f"{sampler} (n={n})")
        for m in rep.multipliers[:1]:
            ax.axhline(m.uges_score, color="0.35", linestyle="--", linewidth=1,
                       label=f"{o.uges} at {m.uges_expert} trajectories")
            if m.baseline_needed is not None:
                ax.axvline(m.baseline_needed, color="0.35", linestyle=":", linewidth=1,
                           label=f"{o.baseline} needs {m.baseline_needed} ({m.multiplier.text('.1f', 'x')})")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        from_zero([ax])
        fig.suptitle(f"{rep.env_id}: {what} {label} against expert data")
        ax.set_xlabel("successful expert trajectories in the mix")
        ax.set_ylabel(f"{what} {label}")
        ax.legend(*_legend_handles(ax, rep), loc="upper left", bbox_to_anchor=(1.02, 1), borderaxespad=0,
                  frameon=False)
    return fig


def has_share_curve(rep: Report) -> bool:
    """Whether some amount of data has ratio runs at two or more fixed shares (``ratio:<share>`` cells)."""
    by_data: dict[tuple, int] = {}
    for g in rep.groups:
        if g.sampler.startswith("ratio-x") and g.expert_share is not None:
            by_data[g.data_key] = by_data.get(g.data_key, 0) + 1
    return any(n >= 2 for n in by_data.values())


def share_figure(rep: Report) -> Figure:
    """Final score against the expert share of the batches, one panel per amount of data.

    The ``ratio`` runs at fixed shares draw the share curve (what a fixed share alone buys); every
    other sampler is a point at the share it ended up using, UGES among them, so a sampler above the
    curve does better than its share explains. Points: IQM over seeds of each run's final score, with
    its stratified-bootstrap interval.
    """
    o = rep.options
    by_data: dict[tuple, list[GroupSummary]] = {}
    for g in rep.groups:
        if g.expert_share is not None:
            by_data.setdefault(g.data_key, []).append(g)
    panels = [gs for gs in by_data.values() if sum(g.sampler.startswith("ratio-x") for g in gs) >= 2]
    styles = sampler_styles(rep)
    label = METRIC_LABELS[o.metric]
    with figure_style():
        fig = new_figure((4.2 * len(panels) + 2.5, 4.2))
        axes = fig.subplots(1, len(panels), squeeze=False)[0]
        for ax, gs in zip(axes, panels):
            est = {g.sampler: stats.aggregate(g.final_scores[np.isfinite(g.final_scores)], reps=o.n_boot,
                                              level=o.ci, seed=o.seed) for g in gs}
            curve = sorted((g for g in gs if g.sampler.startswith("ratio-x")), key=lambda g: g.expert_share)
            ax.plot([g.expert_share for g in curve], [est[g.sampler].point for g in curve], color="0.45",
                    linewidth=1.2, marker="o", markersize=3, label="ratio at fixed shares", zorder=1)
            ax.fill_between([g.expert_share for g in curve], [est[g.sampler].lo for g in curve],
                            [est[g.sampler].hi for g in curve], color="0.45", alpha=BAND_ALPHA, linewidth=0)
            for g in gs:
                if g.sampler.startswith("ratio-x"):
                    continue
                e, st = est[g.sampler], styles.get(g.sampler)
                color = st.color if st is not None else "0.2"
                ax.errorbar([g.expert_share], [e.point], yerr=[[e.point - e.lo], [e.hi - e.point]], fmt=st.marker
                            if st is not None else "s", color=color, markersize=6 if g.sampler == o.uges else 4,
                            capsize=2, label=g.sampler, zorder=3 if g.sampler == o.uges else 2)
            ax.set_title(_panel_title(gs[0]))
            ax.set_xlabel("expert share of the batches")
            ax.set_xlim(-0.03, 1.03)
        axes[0].set_ylabel(f"final {label} (IQM over seeds)")
        from_zero(list(axes))
        fig.suptitle(f"{rep.env_id}: final {label} against the expert share")
        axes[-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1), borderaxespad=0, frameon=False)
    return fig


def report_figures(rep: Report) -> list[tuple[str, Figure]]:
    """Every figure of a report as ``(file stem, figure)``, in the order the summary shows them."""
    by_data: dict[tuple, list[GroupSummary]] = {}
    for g in rep.groups:
        by_data.setdefault(g.data_key, []).append(g)
    if len(by_data) == 1:
        out = [("curves", curves_figure(rep, next(iter(by_data.values()))))]
    else:
        out = [("curves", overview_figure(rep, list(by_data.values())))]
        out += [(f"curves-{data_label(key, gs[0].datasets)}", curves_figure(rep, gs)) for key, gs in by_data.items()]
    if has_sweep(rep):
        out.append(("sweep", sweep_figure(rep)))
    if has_share_curve(rep):
        out.append(("share", share_figure(rep)))
    return out


def save_figure(fig: Figure, stem: Path, formats: Sequence[str]) -> list[Path]:
    """Write ``fig`` as ``<stem>.<format>`` for each format, without date or version stamps."""
    paths = []
    with figure_style():
        for fmt in formats:
            path = stem.with_name(f"{stem.name}.{fmt}")
            fig.savefig(path, format=fmt, dpi=DPI, metadata=METADATA[fmt])
            paths.append(path)
    return paths
