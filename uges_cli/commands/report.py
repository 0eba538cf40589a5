"""``uges report``: compare training runs across samplers, seeds and amounts of expert data.

Reads every training run under the given run directories (or the training runs
given directly), computes what :mod:`uges_cli.reporting` describes, and writes into
``<first run>/report/`` (or ``--out``), replacing the folder as a whole with
``--force``:

    curves.png             learning curves of the headline amount of data: mean over
                           seeds and 95% bootstrap band, per sampler, against gradient steps
    curves-<data>.png      the same for each amount of data, when there are several
    sweep.png              score (AUC or final) against expert trajectories, per sampler
    scores.csv             one row per sampler and amount of data: final and best scores,
                           steps to the threshold, AUC
    report.json            all of it, with the curves, the options and both measures
    summary.md             a short summary, with the command that regenerates it

The PNGs are drawn with Pillow (already a dependency, through Minari) by the small
plotting helper below, so uges needs no plotting library.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from uges_cli.data.minari_io import base_name, read_raw_metadata
from uges_cli.errors import UgesError, UsageError
from uges_cli.fsutil import atomic_dir, to_json
from uges_cli.reporting import METRICS, GroupSummary, Report, ReportOptions, RunRecord, build_report, data_label
from uges_cli.runs import DATASETS, EVAL, TRAIN

REPORT_DIR = "report"
METRIC_LABELS = {"return": "eval return", "success": "success rate", "normalized": "normalized score"}


@dataclass
class ReportResult:
    """What ``report`` produced."""

    out: Path
    report: Report
    files: list[Path]

    @property
    def plot(self) -> Path:
        return self.out / "curves.png"


# --------------------------------------------------------------------------- reading runs


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by an interruption
    return out


def _train_dirs(path: Path) -> list[Path]:
    """The training runs at ``path``: a run directory's ``train/*``, or ``path`` itself."""
    if (path / "config.json").is_file():
        return [path]
    if (path / TRAIN).is_dir():
        found = sorted(p for p in (path / TRAIN).iterdir() if (p / "config.json").is_file())
        if not found:
            raise UgesError(f"no training runs in {path} ({path / TRAIN} has none with a config.json)")
        return found
    if not path.exists():
        raise UgesError(f"no run directory {path}")
    raise UgesError(f"{path} is neither a run directory (no {TRAIN}/ folder) nor a training run (no config.json)")


def run_root(train_dir: Path) -> Path | None:
    """The run directory holding ``RUN/train/<name>``, or None when laid out otherwise."""
    return train_dir.parent.parent if train_dir.parent.name == TRAIN else None


def _dataset_meta(cfg: dict[str, Any], train_dir: Path) -> dict[str, Any]:
    """metadata.json of the dataset a run trained on (also when the run directory moved)."""
    candidates = []
    if cfg.get("dataset_path"):
        candidates.append(Path(cfg["dataset_path"]))
    root = run_root(train_dir)
    if root is not None and cfg.get("dataset_path"):
        candidates.append(root / DATASETS / Path(cfg["dataset_path"]).name)
    for c in candidates:
        meta = read_raw_metadata(c)
        if meta:
            return meta
    return {}


def load_run(train_dir: Path) -> tuple[RunRecord, float | None]:
    """One training run as a :class:`RunRecord`, and its dataset's ``ref_max_score`` (or None)."""
    try:
        cfg = json.loads((train_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UgesError(f"{train_dir / 'config.json'} is not readable JSON ({exc})") from None
    if not cfg.get("env_id"):
        raise UgesError(f"{train_dir / 'config.json'} records no env_id")
    meta = _dataset_meta(cfg, train_dir)
    comp = (meta.get("uges") or {}).get("composition") or {}
    sources = comp.get("sources") or {}

    def count(role: str) -> int | None:
        src = sources.get(role)
        return int(src["successful"]) if isinstance(src, dict) and "successful" in src else None

    ds_name = base_name(Path(cfg.get("dataset_path") or cfg.get("dataset", "?")).name)
    evals = [r for r in _read_jsonl(train_dir / "metrics.jsonl") if r.get("kind") == "eval"]
    final_eval = None
    root = run_root(train_dir)
    if root is not None:
        p = root / EVAL / f"{train_dir.name}.json"
        if p.is_file():
            try:
                final_eval = json.loads(p.read_text())
            except json.JSONDecodeError:
                final_eval = None
    ref = meta.get("ref_max_score")
    record = RunRecord(
        name=train_dir.name, path=str(train_dir), sampler=str(cfg.get("sampler", "?")),
        seed=int(cfg.get("seed", 0)), dataset=ds_name, env_id=str(cfg["env_id"]),
        expert_trajectories=count("expert") if sources else None,
        soa_trajectories=count("soa") if sources else None,
        evals=sorted(evals, key=lambda r: r.get("step", 0)), planned_steps=int(cfg.get("steps", 0)),
        final_eval=final_eval,
    )
    return record, float(ref) if ref is not None else None


def load_runs(paths: Sequence[Path]) -> tuple[list[RunRecord], float | None]:
    """Every training run under ``paths``, and the reference optimum's return recorded with their data."""
    if not paths:
        raise UsageError("give at least one run directory or training run")
    runs, refs = [], []
    seen = set()
    for p in paths:
        for d in _train_dirs(Path(p)):
            key = d.resolve()
            if key in seen:
                continue
            seen.add(key)
            r, ref = load_run(d)
            runs.append(r)
            if ref is not None:
                refs.append(ref)
    envs = sorted({r.env_id for r in runs})
    ref_max = None
    if refs:
        ref_max = refs[0]
    elif len(envs) == 1:
        from uges_cli.envs.reference import reference_scores

        rs = reference_scores(envs[0])
        ref_max = rs.max_score if rs else None
    return runs, ref_max


def default_out(paths: Sequence[Path]) -> Path:
    """``<first run>/report``: the first path's run directory (or the training run's)."""
    first = Path(paths[0])
    if (first / "config.json").is_file():
        root = run_root(first)
        return (root or first) / REPORT_DIR
    return first / REPORT_DIR


# --------------------------------------------------------------------------- plotting

#: Tableau-10, the colours readers know from matplotlib.
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values (1, 2, 2.5, 5 x 10^k steps) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    span = hi - lo
    if span <= 0:
        span = abs(hi) or 1.0
    raw = span / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw * (1 - 1e-9))
    start = math.ceil(lo / step - 1e-9) * step
    ticks = []
    v = start
    while v <= hi + step * 1e-6:
        ticks.append(round(v, 12))
        v += step
    return ticks


def _tick_text(v: float, step_axis: bool) -> str:
    if step_axis and abs(v) >= 1000:
        return f"{v / 1000:g}k"
    return f"{v:g}"


class LinePlot:
    """A small line chart on Pillow: axes, ticks, grid, lines, confidence bands, a legend.

    Drawn at twice the size and downsampled, which anti-aliases lines and text.
    """

    SCALE = 2

    def __init__(self, title: str, xlabel: str, ylabel: str, size: tuple[int, int] = (1000, 600),
                 step_axis: bool = True):
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.size = size
        self.step_axis = step_axis
        self.series: list[dict[str, Any]] = []
        self.hlines: list[tuple[float, str]] = []

    def add(self, x: Sequence[float], y: Sequence[float], label: str, lo: Sequence[float] | None = None,
            hi: Sequence[float] | None = None, markers: bool = False,
            color: tuple[int, int, int] | None = None) -> None:
        """A line (NaN gaps break it), optionally with a band between ``lo`` and ``hi``."""
        color = color or PALETTE[len(self.series) % len(PALETTE)]
        self.series.append({"color": color, "x": np.asarray(x, float), "y": np.asarray(y, float), "label": label,
                            "lo": None if lo is None else np.asarray(lo, float),
                            "hi": None if hi is None else np.asarray(hi, float), "markers": markers})

    def hline(self, y: float, label: str) -> None:
        """A dashed horizontal reference line (a threshold)."""
        self.hlines.append((float(y), label))

    def _range(self) -> tuple[float, float, float, float]:
        xs, ys = [], []
        for s in self.series:
            xs.append(s["x"])
            for k in ("y", "lo", "hi"):
                if s[k] is not None:
                    ys.append(s[k])
        ys.append(np.array([y for y, _ in self.hlines]))
        x = np.concatenate(xs) if xs else np.zeros(0)
        y = np.concatenate([a.ravel() for a in ys]) if ys else np.zeros(0)
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        x0, x1 = (float(x.min()), float(x.max())) if len(x) else (0.0, 1.0)
        y0, y1 = (float(y.min()), float(y.max())) if len(y) else (0.0, 1.0)
        y0 = min(y0, 0.0) if y0 >= 0 else y0  # scores: show the axis from 0
        if x1 == x0:
            x0, x1 = x0 - 1, x1 + 1
        if y1 == y0:
            y0, y1 = y0 - 0.5, y1 + 0.5
        pad = 0.05 * (y1 - y0)
        return x0, x1, y0 - (pad if y0 < 0 else 0), y1 + pad

    def render(self):
        """The chart as a Pillow RGB image."""
        from PIL import Image, ImageDraw, ImageFont

        k = self.SCALE
        w, h = self.size[0] * k, self.size[1] * k
        img = Image.new("RGBA", (w, h), (255, 255, 255, 255))
        draw = ImageDraw.Draw(img)
        font = ImageFont.load_default(size=13 * k)
        small = ImageFont.load_default(size=12 * k)
        big = ImageFont.load_default(size=16 * k)
        left, right, top, bottom = 80 * k, w - 250 * k, 50 * k, h - 60 * k
        x0, x1, y0, y1 = self._range()

        def px(x):
            return left + (x - x0) / (x1 - x0) * (right - left)

        def py(y):
            return bottom - (y - y0) / (y1 - y0) * (bottom - top)

        # grid and ticks
        for t in nice_ticks(y0, y1, 6):
            yy = py(t)
            draw.line([(left, yy), (right, yy)], fill=(230, 230, 230), width=k)
            txt = _tick_text(t, False)
            tw = draw.textlength(txt, font=small)
            draw.text((left - 8 * k - tw, yy - 7 * k), txt, fill=(60, 60, 60), font=small)
        for t in nice_ticks(x0, x1, 7):
            xx = px(t)
            draw.line([(xx, top), (xx, bottom)], fill=(235, 235, 235), width=k)
            draw.line([(xx, bottom), (xx, bottom + 5 * k)], fill=(60, 60, 60), width=k)
            txt = _tick_text(t, self.step_axis)
            tw = draw.textlength(txt, font=small)
            draw.text((xx - tw / 2, bottom + 8 * k), txt, fill=(60, 60, 60), font=small)
        draw.rectangle([left, top, right, bottom], outline=(60, 60, 60), width=k)

        # bands under lines, on an overlay for transparency
        overlay = Image.new("RGBA", (w, h), (0, 0, 0, 0))
        od = ImageDraw.Draw(overlay)
        for i, s in enumerate(self.series):
            if s["lo"] is None or s["hi"] is None:
                continue
            color = s["color"]
            for seg in _segments(s["x"], s["lo"], s["hi"]):
                xs, lo, hi = seg
                if len(xs) < 2:
                    continue
                poly = [(px(a), py(b)) for a, b in zip(xs, hi)] + [(px(a), py(b)) for a, b in zip(xs[::-1], lo[::-1])]
                od.polygon(poly, fill=(*color, 60))
        img = Image.alpha_composite(img, overlay)
        draw = ImageDraw.Draw(img)
        for yv, label in self.hlines:
            yy = py(yv)
            xx = left
            while xx < right:
                draw.line([(xx, yy), (min(xx + 10 * k, right), yy)], fill=(90, 90, 90), width=k)
                xx += 18 * k
            draw.text((left + 6 * k, yy - 16 * k), label, fill=(90, 90, 90), font=small)
        for i, s in enumerate(self.series):
            color = s["color"]
            for xs, ys, _ in _segments(s["x"], s["y"], s["y"]):
                pts = [(px(a), py(b)) for a, b in zip(xs, ys)]
                if len(pts) >= 2:
                    draw.line(pts, fill=color, width=3 * k, joint="curve")
                if s["markers"] or len(pts) == 1:
                    for p in pts:
                        draw.ellipse([p[0] - 4 * k, p[1] - 4 * k, p[0] + 4 * k, p[1] + 4 * k], fill=color)

        # legend, titles, axis labels
        lx, ly = right + 20 * k, top
        for i, s in enumerate(self.series):
            color = s["color"]
            draw.line([(lx, ly + 8 * k), (lx + 28 * k, ly + 8 * k)], fill=color, width=4 * k)
            for j, part in enumerate(_wrap(s["label"], 26)):
                draw.text((lx + 36 * k, ly + j * 16 * k), part, fill=(30, 30, 30), font=font)
            ly += (16 * len(_wrap(s["label"], 26)) + 10) * k
        if any(s["lo"] is not None for s in self.series):
            draw.text((lx, ly + 6 * k), "bands: 95% bootstrap CI", fill=(110, 110, 110), font=small)
            draw.text((lx, ly + 22 * k), "over seeds", fill=(110, 110, 110), font=small)
        tw = draw.textlength(self.title, font=big)
        draw.text(((left + right) / 2 - tw / 2, 14 * k), self.title, fill=(20, 20, 20), font=big)
        tw = draw.textlength(self.xlabel, font=font)
        draw.text(((left + right) / 2 - tw / 2, bottom + 30 * k), self.xlabel, fill=(20, 20, 20), font=font)
        lab_w = int(draw.textlength(self.ylabel, font=font)) + 4 * k
        lab = Image.new("RGBA", (lab_w, 20 * k), (255, 255, 255, 0))
        ImageDraw.Draw(lab).text((0, 0), self.ylabel, fill=(20, 20, 20), font=font)
        lab = lab.rotate(90, expand=True)
        img.alpha_composite(lab, (12 * k, int((top + bottom) / 2 - lab.size[1] / 2)))
        return img.convert("RGB").resize(self.size, Image.LANCZOS)

    def save(self, path: Path) -> None:
        """Write the chart as a PNG."""
        self.render().save(path, format="PNG", optimize=True)


def _segments(x: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Runs of consecutive points where x, a and b are all finite."""
    ok = np.isfinite(x) & np.isfinite(a) & np.isfinite(b)
    start = None
    for i, good in enumerate(list(ok) + [False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            yield x[start:i], a[start:i], b[start:i]
            start = None


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for wd in words:
        if cur and len(cur) + 1 + len(wd) > width:
            lines.append(cur)
            cur = wd
        else:
            cur = f"{cur} {wd}".strip()
    return lines + ([cur] if cur else [])


def _sampler_colors(rep: Report) -> dict[str, tuple[int, int, int]]:
    """One colour per sampler, the same in every plot of a report."""
    samplers = list(dict.fromkeys(g.sampler for g in rep.groups))
    return {s: PALETTE[i % len(PALETTE)] for i, s in enumerate(samplers)}


def _curves_plot(rep: Report, groups: list[GroupSummary], data: str) -> LinePlot:
    o = rep.options
    colors = _sampler_colors(rep)
    plot = LinePlot(f"{rep.env_id}: {METRIC_LABELS[o.metric]} ({data})", "gradient steps",
                    METRIC_LABELS[o.metric])
    for g in groups:
        plot.add(g.grid, g.mean, f"{g.sampler} (n={len(g.seeds)})", g.lo, g.hi, color=colors[g.sampler])
    plot.hline(rep.threshold, f"threshold {rep.threshold:.3g}")
    return plot


def _sweep_plot(rep: Report) -> LinePlot | None:
    o = rep.options
    by_sampler: dict[str, list[GroupSummary]] = {}
    for g in rep.groups:
        if g.expert_trajectories is not None:
            by_sampler.setdefault(g.sampler, []).append(g)
    if not any(len({g.expert_trajectories for g in gs}) >= 2 for gs in by_sampler.values()):
        return None
    what = "AUC (mean over steps)" if o.match == "auc" else "final"
    plot = LinePlot(f"{rep.env_id}: {what} {METRIC_LABELS[o.metric]} against expert data",
                    "successful expert trajectories in the mix", f"{what} {METRIC_LABELS[o.metric]}",
                    step_axis=False)
    for sampler, gs in by_sampler.items():
        gs = sorted(gs, key=lambda g: g.expert_trajectories)
        x = [g.expert_trajectories for g in gs]
        y = [g.score(o.match) for g in gs]
        lo = [g.final[1] for g in gs] if o.match == "final" else None
        hi = [g.final[2] for g in gs] if o.match == "final" else None
        plot.add(x, y, sampler, lo, hi, markers=True, color=_sampler_colors(rep)[sampler])
    for m in rep.multipliers[:1]:
        plot.hline(m.uges_score, f"{o.uges} at {m.uges_expert} trajectories")
    return plot


# --------------------------------------------------------------------------- tables and summary


def _fmt(v: float | None, digits: int = 3) -> str:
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


def _csv_text(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                        for k, v in r.items()})
    return buf.getvalue()


def headline(rep: Report) -> list[str]:
    """The two sample-complexity measures in sentences (terminal and summary)."""
    o = rep.options
    lines = []
    def reach(sampler: str, steps: float | None) -> str:
        return f"{sampler} in {_fmt(steps)} steps" if steps is not None else f"{sampler} never"

    for s in rep.speed:
        lines.append(
            f"speed of learning ({s.data}, threshold {rep.threshold:.3g}): {reach(o.uges, s.uges_steps)}, "
            f"{reach(o.baseline, s.baseline_steps)}: speed-up {s.speedup.text()} (paper: about 2x)"
            + (f"; {s.speedup.note}" if s.speedup.kind != "exact" and s.speedup.note else "")
        )
    if not rep.speed:
        lines.append(f"speed of learning: needs {o.uges} and {o.baseline} runs on the same data")
    for m in rep.multipliers:
        need = (f"{m.baseline_needed:.3g}" if m.baseline_needed is not None else "more than the sweep's largest")
        lines.append(
            f"human-data efficiency: {o.uges} with {m.uges_expert} expert trajectories scores "
            f"{m.uges_score:.3g} ({o.match}); {o.baseline} needs {need}: {m.multiplier.text()} (paper: about 5x)"
            + (f"; {m.multiplier.note}" if m.multiplier.note else "")
        )
    if not rep.multipliers:
        lines.append("human-data efficiency: needs a sweep over the amount of expert data")
    return lines


def _summary_md(rep: Report, rows: list[dict[str, Any]], files: list[str], command: str) -> str:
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
            f"| {r['data']} | {r['sampler']} | {r['seeds']} | {_fmt(r['last_step'])} | "
            f"{_fmt(r['final_mean'])} [{_fmt(r['final_lo'])}, {_fmt(r['final_hi'])}] | "
            f"{_fmt(r['best'])} ({_fmt(r['best_step'])}) | "
            f"{_fmt(r['steps_to_target']) if r['steps_to_target'] is not None else 'not reached'} | "
            f"{_fmt(r['auc'])} |"
        )
    out += ["", "## Sample complexity", ""] + [f"- {line}" for line in headline(rep)]
    out += ["", "## Plots", ""] + [f"![{f}]({f})" for f in files if f.endswith(".png")]
    if rep.notes:
        out += ["", "## Notes", ""] + [f"- {n}" for n in rep.notes]
    out += ["", "## Regenerate", "", "    " + command, ""]
    return "\n".join(out)


# --------------------------------------------------------------------------- entry point


def report(paths: Sequence[Path], opts: ReportOptions, out: Path | None = None, force: bool = False) -> ReportResult:
    """Build the report of the training runs under ``paths`` and write its files.

    Args:
        paths: run directories and/or training run folders.
        opts: what to measure (see :class:`ReportOptions`).
        out: output folder; default ``<first run>/report``.
        force: replace an existing output folder.

    Raises:
        UsageError: bad options, runs on different envs, no threshold possible.
        UgesError: a path holds no training runs, or the output exists without ``force``.
    """
    opts.validate()
    paths = [Path(p) for p in paths]
    runs, ref_max = load_runs(paths)
    rep = build_report(runs, opts, ref_max)
    out = Path(out) if out is not None else default_out(paths)

    by_data: dict[tuple, list[GroupSummary]] = {}
    for g in rep.groups:
        by_data.setdefault(g.data_key, []).append(g)
    primary = rep.primary_data
    rows = score_rows(rep)
    command = shlex.join(["uges", "report", *map(str, paths), "--metric", opts.metric,
                          "--target", f"{opts.target:g}", "--match", opts.match,
                          "--tolerance", f"{opts.tolerance:g}"]
                         + (["--threshold", f"{opts.threshold:g}"] if opts.threshold is not None else [])
                         + (["--uges-expert", str(opts.uges_expert)] if opts.uges_expert is not None else [])
                         + ["--out", str(out), "--force"])
    names: list[str] = []
    with atomic_dir(out, force=force, what="report folder") as tmp:
        _curves_plot(rep, by_data[primary], by_data[primary][0].data).save(tmp / "curves.png")
        names.append("curves.png")
        if len(by_data) > 1:
            for key, gs in by_data.items():
                name = f"curves-{data_label(key, gs[0].datasets)}.png"
                _curves_plot(rep, gs, gs[0].data).save(tmp / name)
                names.append(name)
        sweep = _sweep_plot(rep)
        if sweep is not None:
            sweep.save(tmp / "sweep.png")
            names.append("sweep.png")
        (tmp / "scores.csv").write_text(_csv_text(rows))
        (tmp / "report.json").write_text(to_json({**rep.to_dict(), "command": command, "paths": list(map(str, paths))}))
        names += ["scores.csv", "report.json", "summary.md"]
        (tmp / "summary.md").write_text(_summary_md(rep, rows, names, command))
    return ReportResult(out, rep, [out / n for n in names])


__all__ = ["ReportOptions", "ReportResult", "report", "load_runs", "score_rows", "headline", "LinePlot",
           "METRICS"]
