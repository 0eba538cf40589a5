"""The report's matplotlib figures: what is drawn (lines, bands, labels), the files in each format, determinism."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib
import numpy as np
import pytest

from uges_cli.commands.report import report
from uges_cli.report import ReportOptions, RunRecord, build_report
from uges_cli.report.figures import (
    curves_figure,
    overview_figure,
    report_figures,
    sampler_styles,
    sweep_figure,
)

STEPS = np.arange(0, 5001, 1000)
SEED_OFFSETS = (0.02, 0.05, 0.08)  # three seeds, so every band has a width


def record(sampler: str, seed: int, level: float, expert: int) -> RunRecord:
    values = np.minimum(1.0, STEPS / 5000) * level + SEED_OFFSETS[seed]
    evals = [{"kind": "eval", "step": int(s), "return_mean": float(v), "success_rate": float(v),
              "normalized_score": 100 * float(v)} for s, v in zip(STEPS, values)]
    return RunRecord(name=f"mix-e{expert}-{sampler}-s{seed}", path="/x", sampler=sampler, seed=seed,
                     dataset=f"mix-e{expert}", env_id="uges/Monolith-v0", expert_trajectories=expert,
                     soa_trajectories=5 * expert, evals=evals, planned_steps=int(STEPS[-1]))


def sweep_report(experts=(5, 10, 25)):
    # Scores fall with more data, so the last panel is the lowest: shared limits must cover the first.
    runs = [record(s, seed, level * (1.5 - k / 50), k) for k in experts for seed in range(3)
            for s, level in (("naive", 0.5), ("uges", 0.8))]
    return build_report(runs, ReportOptions(n_boot=100), ref_max_score=1.0)


def line_labels(ax) -> list[str]:
    return [line.get_label() for line in ax.get_lines()]


def band_extent(collection) -> tuple[float, float]:
    """Lowest and highest y of a fill_between band."""
    ys = np.concatenate([p.vertices[:, 1] for p in collection.get_paths()])
    return float(ys.min()), float(ys.max())


def test_curves_figure_draws_each_sampler_with_its_band_and_the_threshold():
    rep = sweep_report()
    groups = [g for g in rep.groups if g.expert_trajectories == 10]
    fig = curves_figure(rep, groups)
    (ax,) = fig.axes
    assert line_labels(ax) == ["uges (n=3)", "naive (n=3)", "threshold 0.8"]
    for g, line in zip(groups, ax.get_lines()):
        assert np.allclose(line.get_xdata(), g.grid) and np.allclose(line.get_ydata(), g.mean)
    bands = ax.collections
    assert len(bands) == 2
    for g, band in zip(groups, bands):
        lo, hi = band_extent(band)
        assert lo == pytest.approx(np.min(g.lo)) and hi == pytest.approx(np.max(g.hi))
        assert np.all(g.hi - g.lo >= 0) and np.max(g.hi - g.lo) > 0  # the band has a width
    assert ax.get_xlabel() == "gradient steps" and ax.get_ylabel() == "eval return"
    assert "uges/Monolith-v0" in fig.get_suptitle() and "e10+s50" in fig.get_suptitle()
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "95% bootstrap band over seeds" in legend


def test_overview_has_one_panel_per_amount_of_data_on_shared_axes():
    rep = sweep_report(experts=(5, 10, 25, 50))
    by_data = {}
    for g in rep.groups:
        by_data.setdefault(g.data_key, []).append(g)
    fig = overview_figure(rep, list(by_data.values()))
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 4  # 2 x 2
    assert [ax.get_title().split(":")[0] for ax in panels] == ["e5+s25", "e10+s50", "e25+s125", "e50+s250"]
    assert all(len(ax.collections) == 2 for ax in panels)
    assert len({ax.get_ylim() for ax in panels}) == 1  # one y scale to compare panels
    assert panels[0].get_ylim()[0] == 0 and panels[0].get_ylim()[1] >= max(np.nanmax(g.hi) for g in rep.groups)
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["uges", "naive", "threshold 0.8",
                                                          "95% bootstrap band over seeds"]
    assert "by amount of data" in fig.get_suptitle()


def test_sweep_figure_has_a_band_per_sampler():
    rep = sweep_report()
    fig = sweep_figure(rep)
    (ax,) = fig.axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert list(lines["naive (n=3)"].get_xdata()) == [5, 10, 25]
    naive = [g for g in rep.groups if g.sampler == "naive"]
    # the IQM over seeds of each run's AUC (three seeds: the IQM keeps all, so the mean curve's AUC)
    assert np.allclose(lines["naive (n=3)"].get_ydata(), [g.match_score.point for g in naive])
    assert np.allclose([g.match_score.point for g in naive], [g.auc for g in naive])
    assert len(ax.collections) == 2
    for band, sampler in zip(ax.collections, ("uges", "naive")):
        gs = [g for g in rep.groups if g.sampler == sampler]
        lo, hi = band_extent(band)
        assert lo == pytest.approx(min(g.match_score.lo for g in gs))
        assert hi == pytest.approx(max(g.match_score.hi for g in gs))
        assert all(g.match_score.lo < g.match_score.point < g.match_score.hi for g in gs)
    assert ax.get_xlabel() == "successful expert trajectories in the mix"
    assert ax.get_ylabel().startswith("AUC")


def test_figures_use_their_own_style_and_leave_the_users_alone():
    rep = sweep_report()
    before = dict(matplotlib.rcParams)
    with matplotlib.rc_context({"lines.linewidth": 9, "font.size": 30}):  # a user's style
        fig = report_figures(rep)[0][1]
        assert matplotlib.rcParams["lines.linewidth"] == 9
    assert fig.axes[0].get_lines()[0].get_linewidth() == sampler_styles(rep)["uges"].linewidth < 9
    assert fig.axes[0].title.get_fontsize() < 30
    assert dict(matplotlib.rcParams) == before


def write_train_run(run: Path, name: str, sampler: str, seed: int, level: float, expert: int) -> None:
    ds = run / "datasets" / f"mix-e{expert}-v0"
    (ds / "data").mkdir(parents=True, exist_ok=True)
    meta = {"ref_max_score": 1.0, "uges": {"composition": {"sources": {"soa": {"successful": 5 * expert},
                                                                       "expert": {"successful": expert}}}}}
    (ds / "data" / "metadata.json").write_text(json.dumps(meta))
    d = run / "train" / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"sampler": sampler, "seed": seed, "steps": int(STEPS[-1]),
                                               "dataset_path": str(ds), "env_id": "uges/Monolith-v0"}))
    rec = record(sampler, seed, level, expert)
    (d / "metrics.jsonl").write_text("".join(json.dumps(e) + "\n" for e in rec.evals))


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("plots") / "run"
    for k in (2, 4):
        for seed in range(3):
            write_train_run(run, f"mix-e{k}-naive-s{seed}", "naive", seed, 0.5 + k / 20, k)
            write_train_run(run, f"mix-e{k}-uges-s{seed}", "uges", seed, 0.8 + k / 20, k)
    return run


ALL_FORMATS = ReportOptions(n_boot=20, formats=["png", "svg,pdf"])


@pytest.fixture(scope="module")
def all_formats(sweep_run, tmp_path_factory):
    """The report of ``sweep_run`` with every figure in PNG, SVG and PDF."""
    return report([sweep_run], ALL_FORMATS, out=tmp_path_factory.mktemp("report") / "r")


def test_report_writes_every_figure_in_every_format_asked_for(all_formats):
    res = all_formats
    stems = ["curves", "curves-e2+s10", "curves-e4+s20", "sweep"]
    for stem in stems:
        png = (res.out / f"{stem}.png").read_bytes()
        assert png.startswith(b"\x89PNG\r\n\x1a\n")
        assert ET.fromstring((res.out / f"{stem}.svg").read_bytes()).tag == "{http://www.w3.org/2000/svg}svg"
        pdf = (res.out / f"{stem}.pdf").read_bytes()
        assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")
    assert [p.name for p in res.files][:3] == ["curves.png", "curves.svg", "curves.pdf"]
    # The overview is its own figure, not a copy of one amount of data.
    assert (res.out / "curves.png").read_bytes() != (res.out / "curves-e2+s10.png").read_bytes()
    assert (res.out / "curves.png").read_bytes() != (res.out / "curves-e4+s20.png").read_bytes()
    summary = (res.out / "summary.md").read_text()
    assert "![sweep.png](sweep.png) (also [sweep.svg](sweep.svg), [sweep.pdf](sweep.pdf))" in summary
    command = json.loads((res.out / "report.json").read_text())["command"]
    assert "--format=png,svg,pdf" in command
    assert "formats" not in json.loads((res.out / "report.json").read_text())["options"]


def test_only_the_formats_asked_for(sweep_run, tmp_path):
    res = report([sweep_run], ReportOptions(n_boot=20, formats=["svg"]), out=tmp_path / "r")
    assert sorted(p.suffix for p in res.out.iterdir() if p.stem.startswith(("curves", "sweep"))) == [".svg"] * 4
    assert res.plot == res.out / "curves.svg"
    assert "![curves.svg](curves.svg)" in (res.out / "summary.md").read_text()


def test_the_same_report_gives_the_same_bytes(sweep_run, all_formats, tmp_path):
    a = all_formats
    b = report([sweep_run], ALL_FORMATS, out=tmp_path / "again")
    figures = [p for p in a.files if p.suffix in (".png", ".svg", ".pdf")]
    # curves, two per-data curves, sweep and the performance profiles, each in the three formats
    assert {p.stem for p in figures} >= {"curves", "sweep", "profiles"}
    assert len(figures) == 3 * len({p.stem for p in figures}) == 15
    for pa in figures:
        data = pa.read_bytes()
        assert data == (b.out / pa.name).read_bytes(), pa.name
        assert matplotlib.__version__.encode() not in data  # no version stamp (nor a date) in the file
