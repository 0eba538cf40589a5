"""The report's numbers on synthetic metric logs whose answers are known by construction."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uges_cli.commands.report import report
from uges_cli.errors import UgesError, UsageError
from uges_cli.report import ReportOptions, RunRecord, build_report, parse_formats
from uges_cli.report.runs import load_runs, read_jsonl
from uges_cli.report.report_stats import (
    align_curves,
    area_under_curve,
    bootstrap_auc_ci,
    bootstrap_band,
    data_multiplier,
    steps_to_threshold,
)

STEPS = np.arange(0, 10_001, 1000)


def ramp(slope_steps: float, offset: float = 0.0):
    """A curve rising linearly to 1 at ``slope_steps`` (then flat), shifted by ``offset``."""
    return np.minimum(1.0, STEPS / slope_steps) + offset


def record(sampler, seed, values, steps=STEPS, expert=10, soa=50, env="uges/Monolith-v0", dataset="mix"):
    evals = [{"kind": "eval", "step": int(s), "return_mean": float(v), "success_rate": float(v),
              "normalized_score": 100 * float(v), "episodes": 10} for s, v in zip(steps, values)]
    return RunRecord(name=f"{dataset}-{sampler}-s{seed}", path=f"/x/{dataset}-{sampler}-s{seed}", sampler=sampler,
                     seed=seed, dataset=dataset, env_id=env, expert_trajectories=expert, soa_trajectories=soa,
                     evals=evals, planned_steps=int(steps[-1]))


# --------------------------------------------------------------------------- building blocks


def test_steps_to_threshold_interpolates_the_first_crossing():
    steps = np.array([0, 1000, 2000, 3000])
    assert steps_to_threshold(steps, np.array([0.0, 0.4, 1.0, 0.2]), 0.7) == pytest.approx(1500)
    assert steps_to_threshold(steps, np.array([0.9, 0.4, 1.0, 0.2]), 0.7) == 0  # above from the start
    assert steps_to_threshold(steps, np.array([0.0, 0.8, 0.1, 0.9]), 0.8) == pytest.approx(1000)  # exact hit
    assert steps_to_threshold(steps, np.array([0.0, 0.1, 0.2, 0.3]), 0.8) is None
    assert steps_to_threshold(steps, np.array([0.0, np.nan, 1.0, 1.0]), 0.5) == pytest.approx(1000)  # NaN skipped


def test_area_under_curve_is_the_mean_over_steps():
    assert area_under_curve(np.array([0, 10]), np.array([0.0, 1.0])) == pytest.approx(0.5)
    assert area_under_curve(np.array([0, 1, 3]), np.array([1.0, 1.0, 0.0])) == pytest.approx((1 + 1) / 3)
    assert area_under_curve(np.array([5]), np.array([0.3])) == pytest.approx(0.3)


def test_align_curves_interpolates_without_extrapolating():
    grid, vals = align_curves([(np.array([0, 10]), np.array([0.0, 1.0])),
                               (np.array([0, 5]), np.array([1.0, 1.0]))])
    assert grid.tolist() == [0, 5, 10]
    assert vals[0].tolist() == [0.0, 0.5, 1.0]
    assert vals[1, :2].tolist() == [1.0, 1.0] and math.isnan(vals[1, 2])


def test_bootstrap_band_contains_the_mean_and_shrinks_with_agreement():
    rng = np.random.default_rng(0)
    noisy = 0.5 + rng.normal(0, 0.2, size=(8, 20))
    mean, lo, hi = bootstrap_band(noisy, n_boot=500, seed=1)
    assert np.all(lo <= mean + 1e-12) and np.all(mean <= hi + 1e-12)
    assert np.allclose(mean, noisy.mean(0))
    # roughly +-1.96 standard errors
    se = noisy.std(0, ddof=1) / np.sqrt(8)
    assert 2.5 < np.median((hi - lo) / se) < 5.0
    tight = 0.5 + rng.normal(0, 0.01, size=(8, 20))
    _, lo2, hi2 = bootstrap_band(tight, n_boot=500, seed=1)
    assert np.all(hi2 - lo2 < hi - lo)
    one = bootstrap_band(noisy[:1])
    assert np.array_equal(one[1], one[2])  # one seed: zero-width band
    again = bootstrap_band(noisy, n_boot=500, seed=1)
    assert np.array_equal(again[1], lo)  # seeded


def test_data_multiplier_interpolates_and_says_not_reached():
    est, k, bracket = data_multiplier([5, 10, 25, 50], [0.2, 0.4, 0.6, 0.8], uges_k=5, uges_score=0.7, tolerance=0)
    assert k == pytest.approx(37.5) and est.value == pytest.approx(7.5) and est.kind == "exact"
    assert bracket == (25, 50)
    est, k, _ = data_multiplier([5, 10, 25, 50], [0.2, 0.4, 0.6, 0.8], 5, 0.7, tolerance=0.1)
    assert k == pytest.approx(25) and est.value == pytest.approx(5)
    est, k, _ = data_multiplier([5, 10, 25], [0.2, 0.4, 0.6], 5, 0.9, 0)
    assert k is None and est.kind == "at_least" and est.value == pytest.approx(5)
    assert est.text().startswith("not reached")
    est, k, _ = data_multiplier([5, 10], [0.95, 1.0], 5, 0.9, 0)
    assert est.kind == "at_most" and est.value == pytest.approx(1)


# --------------------------------------------------------------------------- the whole report


def test_speed_of_learning_is_twice_as_fast_by_construction():
    # naive reaches 0.8 at 8000 steps, UGES at 4000: 2x. Seeds are symmetric around the ramp.
    runs = [record("naive", s, ramp(10_000, d)) for s, d in enumerate((-0.05, 0.0, 0.05))]
    runs += [record("uges", s, ramp(5_000, d)) for s, d in enumerate((-0.05, 0.0, 0.05))]
    rep = build_report(runs, ReportOptions(target=0.8, n_boot=300), ref_max_score=1.0)
    assert rep.threshold == pytest.approx(0.8)
    by = {g.sampler: g for g in rep.groups}
    assert by["naive"].steps_to_target == pytest.approx(8000)
    assert by["uges"].steps_to_target == pytest.approx(4000)
    (speed,) = rep.speed
    assert speed.speedup.value == pytest.approx(2.0) and speed.speedup.kind == "exact"
    lo, hi = speed.speedup.ci
    assert lo <= 2.0 <= hi
    assert by["uges"].final[0] == pytest.approx(1.0) and by["uges"].best == pytest.approx(1.0)
    assert by["naive"].auc == pytest.approx(area_under_curve(STEPS, ramp(10_000)))
    assert not rep.multipliers  # one amount of data: no sweep


def test_target_is_a_share_of_the_reference_optimum():
    runs = [record("naive", 0, ramp(10_000)), record("uges", 0, ramp(5_000))]
    rep = build_report(runs, ReportOptions(target=0.5), ref_max_score=0.8)
    assert rep.threshold == pytest.approx(0.4)
    assert rep.speed[0].speedup.value == pytest.approx(2.0)
    rep = build_report(runs, ReportOptions(metric="normalized", target=0.5), ref_max_score=None)
    assert rep.threshold == pytest.approx(50)
    with pytest.raises(UsageError, match="--threshold"):
        build_report(runs, ReportOptions(), ref_max_score=None)


def test_naive_never_reaching_gives_a_lower_bound():
    runs = [record("naive", 0, np.full(len(STEPS), 0.3)), record("uges", 0, ramp(5_000))]
    rep = build_report(runs, ReportOptions(), ref_max_score=1.0)
    s = rep.speed[0].speedup
    assert s.kind == "at_least" and s.value == pytest.approx(10_000 / 4000)
    assert rep.speed[0].baseline_steps is None


def test_human_data_multiplier_from_a_sweep():
    # Flat curves: the AUC is the level. Naive at 5, 10, 25, 50 expert trajectories: 0.2..0.8;
    # UGES at 5: 0.7 -> naive needs 37.5 trajectories = 7.5x (tolerance 0).
    levels = {5: 0.2, 10: 0.4, 25: 0.6, 50: 0.8}
    runs = []
    for k, lv in levels.items():
        for seed in (0, 1):
            runs.append(record("naive", seed, np.full(len(STEPS), lv), expert=k, soa=5 * k, dataset=f"mix-e{k}"))
    for seed in (0, 1):
        runs.append(record("uges", seed, np.full(len(STEPS), 0.7), expert=5, soa=25, dataset="mix-e5"))
        runs.append(record("uges", seed, np.full(len(STEPS), 0.9), expert=25, soa=125, dataset="mix-e25"))
    rep = build_report(runs, ReportOptions(tolerance=0.0, n_boot=50), ref_max_score=1.0)
    m = {r.uges_expert: r for r in rep.multipliers}
    assert m[5].baseline_needed == pytest.approx(37.5)
    assert m[5].multiplier.value == pytest.approx(7.5)
    assert m[5].bracket == (25, 50)
    assert m[25].multiplier.kind == "at_least" and m[25].multiplier.value == pytest.approx(2.0)
    rep = build_report(runs, ReportOptions(tolerance=0.0, match="final", uges_expert=5, n_boot=50), 1.0)
    assert [r.uges_expert for r in rep.multipliers] == [5]
    assert rep.multipliers[0].multiplier.value == pytest.approx(7.5)
    with pytest.raises(UsageError, match="no uges runs with 7"):
        build_report(runs, ReportOptions(uges_expert=7), 1.0)


def test_runs_on_different_envs_are_refused():
    runs = [record("naive", 0, ramp(10_000)), record("uges", 0, ramp(5_000), env="HalfCheetah-v5")]
    with pytest.raises(UsageError, match="different envs"):
        build_report(runs, ReportOptions(), 1.0)


def test_partial_runs_shorten_only_their_own_curve():
    full = record("uges", 0, ramp(5_000))
    part = record("uges", 1, ramp(5_000)[:4], steps=STEPS[:4])
    rep = build_report([full, part], ReportOptions(n_boot=20), 1.0)
    (g,) = rep.groups
    assert len(g.grid) == len(STEPS)
    assert g.mean[-1] == pytest.approx(1.0)  # only seed 0 there


# --------------------------------------------------------------------------- files


def write_train_run(run: Path, name: str, sampler: str, seed: int, values, expert=10, soa=50,
                    env_id="uges/Monolith-v0", dataset="mix"):
    ds = run / "datasets" / f"{dataset}-v0"
    (ds / "data").mkdir(parents=True, exist_ok=True)
    meta = {"dataset_id": f"{dataset}-v0", "ref_min_score": 0.18, "ref_max_score": 1.0,
            "uges": {"composition": {"sources": {"soa": {"successful": soa}, "expert": {"successful": expert}}}}}
    (ds / "data" / "metadata.json").write_text(json.dumps(meta))
    d = run / "train" / name
    d.mkdir(parents=True)
    cfg = {"dataset": dataset, "sampler": sampler, "seed": seed, "steps": int(STEPS[-1]),
           "dataset_path": str(ds), "env_id": env_id, "env_options": {"obs": "state"}}
    (d / "config.json").write_text(json.dumps(cfg))
    lines = [{"kind": "train", "step": 500, "loss": 1.0}]
    lines += [{"kind": "eval", "step": int(s), "return_mean": float(v), "success_rate": float(v),
               "normalized_score": 100 * float(v)} for s, v in zip(STEPS, values)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines) + '{"kind": "ev')  # cut line
    return d


def test_report_files(tmp_path):
    run = tmp_path / "m"
    for s in range(3):
        write_train_run(run, f"mix-naive-s{s}", "naive", s, ramp(10_000, 0.02 * (s - 1)))
        write_train_run(run, f"mix-uges-s{s}", "uges", s, ramp(5_000, 0.02 * (s - 1)))
    res = report([run], ReportOptions(n_boot=100))
    assert res.out == run / "report"
    names = sorted(p.name for p in res.out.iterdir())
    assert names == ["curves.png", "profiles.png", "report.json", "scores.csv", "stats.json", "summary.md"]
    verdicts = json.loads((res.out / "stats.json").read_text())["verdicts"]
    assert any("P(uges > naive)" in line for line in verdicts)
    data = json.loads((res.out / "report.json").read_text())
    assert data["speed_of_learning"][0]["speedup"]["value"] == pytest.approx(2.0)
    csv_lines = (res.out / "scores.csv").read_text().splitlines()
    assert csv_lines[0].startswith("data,expert_trajectories") and len(csv_lines) == 3
    summary = (res.out / "summary.md").read_text()
    assert "2.00x" in summary and "uges report" in summary
    assert "![curves.png](curves.png)" in summary
    assert res.plot == res.out / "curves.png"
    from PIL import Image

    with Image.open(res.out / "curves.png") as im:
        assert im.format == "PNG" and im.size == (1000, 600)
    with pytest.raises(UgesError, match="already exists"):
        report([run], ReportOptions(n_boot=100))
    report([run], ReportOptions(n_boot=100), force=True)


def test_report_refuses_mixed_envs_and_empty_dirs(tmp_path):
    write_train_run(tmp_path / "a", "mix-uges-s0", "uges", 0, ramp(5_000))
    write_train_run(tmp_path / "b", "mix-uges-s0", "uges", 0, ramp(5_000), env_id="HalfCheetah-v5")
    with pytest.raises(UsageError, match="different envs"):
        report([tmp_path / "a", tmp_path / "b"], ReportOptions())
    (tmp_path / "c" / "train").mkdir(parents=True)
    with pytest.raises(UgesError, match="no training runs"):
        load_runs([tmp_path / "c"])
    with pytest.raises(UgesError, match="neither a run directory"):
        load_runs([tmp_path])


def test_bootstrap_auc_interval_covers_the_auc_and_is_zero_width_for_one_seed():
    grid = np.arange(5.0)
    rng = np.random.default_rng(0)
    vals = 0.5 + rng.normal(0, 0.1, size=(6, 5))
    lo, hi = bootstrap_auc_ci(grid, vals, n_boot=300, seed=0)
    auc = area_under_curve(grid, vals.mean(0))
    assert lo < auc < hi and hi - lo < 0.3
    assert bootstrap_auc_ci(grid, vals[:1]) == (area_under_curve(grid, vals[0]),) * 2


def test_formats_are_parsed_from_repeats_and_comma_lists():
    assert parse_formats(["png"]) == ["png"]
    assert parse_formats(["svg,PDF", "png", ".svg"]) == ["svg", "pdf", "png"]
    with pytest.raises(UsageError, match="unknown --format 'gif'"):
        parse_formats(["png,gif"])
    with pytest.raises(UsageError, match="at least one"):
        parse_formats([","])
    with pytest.raises(UsageError, match="unknown --format"):
        ReportOptions(formats=["jpg"]).validate()


def test_a_damaged_log_is_an_error_but_a_cut_last_line_is_not(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_text('{"kind": "eval", "step": 0}\n{"kind": "ev')
    assert read_jsonl(log) == [{"kind": "eval", "step": 0}]
    log.write_text('{"kind": "eval", "step": 0}\nnot json\n{"kind": "eval", "step": 1}\n')
    with pytest.raises(UgesError, match="line 2 is not a JSON record"):
        read_jsonl(log)


def test_the_printed_command_regenerates_the_same_report(tmp_path, monkeypatch):
    """summary.md's Regenerate line states every option that is not at its default: running it gives the same files."""
    import shlex
    from dataclasses import fields

    from typer.testing import CliRunner

    from uges_cli.cli import app
    from uges_cli.config.schema import meta_of

    assert all(meta_of(f).cli for f in fields(ReportOptions))  # each option can be stated on the command line
    run = tmp_path / "m"
    for s in range(3):
        write_train_run(run, f"mix-naive-s{s}", "naive", s, ramp(10_000, 0.03 * (s - 1)))
        write_train_run(run, f"mix-uges-s{s}", "uges", s, ramp(5_000, 0.03 * (s - 1)))
    opts = ReportOptions(n_boot=37, ci=0.8, seed=5, tolerance=0.125, target=0.7, match="final")
    res = report([run], opts, out=tmp_path / "r")
    first = {n: (res.out / n).read_bytes() for n in ("report.json", "stats.json", "scores.csv", "summary.md")}
    command = json.loads(first["report.json"])["command"]
    assert f"    {command}\n" in first["summary.md"].decode()
    argv = shlex.split(command)
    assert argv[:2] == ["uges", "report"]
    for flag in ("--n-boot", "--ci", "--seed", "--tolerance", "--target", "--match"):
        assert flag in argv, flag
    monkeypatch.chdir(res.out.parent)  # run from the folder that holds the report folder (paths relative to it)
    r = CliRunner().invoke(app, argv[1:])
    assert r.exit_code == 0, r.output
    for name, data in first.items():
        assert (res.out / name).read_bytes() == data, name
    # a default stays off the line, except the main ones
    report([run], ReportOptions(n_boot=37), out=tmp_path / "p")
    plain = json.loads((tmp_path / "p" / "report.json").read_text())["command"]
    assert "--ci" not in plain and "--seed" not in plain and "--metric return" in plain and "--n-boot 37" in plain


def test_a_metric_no_run_records_is_refused_in_one_line():
    """--metric success on a dense task (success null everywhere) must not report NaN curves."""
    runs = [record(s, seed, ramp(4000)) for s in ("uges", "naive") for seed in (0, 1)]
    for r in runs:
        for e in r.evals:
            e["success_rate"] = None
    with pytest.raises(UsageError, match="records --metric success .*not defined"):
        build_report(runs, ReportOptions(metric="success", n_boot=50), ref_max_score=1.0)
    assert build_report(runs, ReportOptions(metric="return", n_boot=50), ref_max_score=1.0).groups
