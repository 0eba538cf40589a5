"""The report's numbers on synthetic metric logs whose answers are known by construction."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uges_cli.commands.report import report
from uges_cli.errors import UgesError, UsageError
from uges_cli.report import ReportOptions, RunRecord, build_report, parse_formats, stats
from uges_cli.report.groups import matched_rows
from uges_cli.report.runs import load_runs, read_jsonl
from uges_cli.report.stats import align_curves, area_under_curve, bootstrap_band, common_grid
from uges_cli.report.text import headline
from uges_cli.report.verdicts import _timing_adds_line, build_section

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


def test_common_grid_keeps_the_steps_every_run_of_every_group_has():
    a_grid, a = np.array([0.0, 5, 10]), np.array([[0.0, 0.5, 1.0], [1.0, 1.0, np.nan]])  # seed 2 stopped at 5
    b_grid, b = np.array([0.0, 10, 20]), np.array([[0.1, 0.2, 0.3]])
    grid, (a2, b2) = common_grid((a_grid, a), (b_grid, b))
    assert grid.tolist() == [0.0] and a2.tolist() == [[0.0], [1.0]] and b2.tolist() == [[0.1]]
    grid, (a3,) = common_grid((a_grid, a))
    assert grid.tolist() == [0.0, 5.0] and a3.shape == (2, 2)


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
    assert (speed.uges_steps, speed.baseline_steps) == (4000, 8000) and speed.seeds == (3, 3)
    assert speed.speedup.point == 2.0 and speed.speedup.lo <= 2.0 <= speed.speedup.hi
    assert speed.speedup.lo > 1.0  # every resample has UGES ahead
    assert by["uges"].final[0] == pytest.approx(1.0) and by["uges"].best == pytest.approx(1.0)
    assert by["naive"].auc == pytest.approx(area_under_curve(STEPS, ramp(10_000)))
    assert not rep.multipliers  # one amount of data: no sweep


def test_target_is_a_share_of_the_reference_optimum():
    runs = [record("naive", 0, ramp(10_000)), record("uges", 0, ramp(5_000))]
    rep = build_report(runs, ReportOptions(target=0.5), ref_max_score=0.8)
    assert rep.threshold == pytest.approx(0.4)
    assert rep.speed[0].speedup.point == 2.0  # 0.4 at 2000 against 4000, on the grid
    rep = build_report(runs, ReportOptions(metric="normalized", target=0.5), ref_max_score=None)
    assert rep.threshold == pytest.approx(50)
    with pytest.raises(UsageError, match="--threshold"):
        build_report(runs, ReportOptions(), ref_max_score=None)


def test_speed_of_learning_reads_the_iqm_on_the_grid():
    """One seed in four collapses: the IQM curve ignores it, the mean would never reach 0.8.

    Sorted per step, each group is [ramp - 1, ramp, ramp, ramp]; the IQM keeps the middle two
    (both the ramp): UGES reaches 0.8 at 4000 (grid point, ramp 0.8), naive at 8000: 2x.
    The mean is ramp - 0.25, so it reaches 0.8 at neither.
    """
    runs = [record(s, seed, ramp(slope) - (1.0 if seed == 3 else 0.0))
            for s, slope in (("uges", 5_000), ("naive", 10_000)) for seed in range(4)]
    rep = build_report(runs, ReportOptions(n_boot=200), ref_max_score=1.0)
    (speed,) = rep.speed
    assert (speed.uges_steps, speed.baseline_steps, speed.speedup.point) == (4000, 8000, 2.0)
    assert {g.sampler: g.steps_to_target for g in rep.groups} == {"uges": 4000, "naive": 8000}
    assert all(g.mean.max() < 0.8 for g in rep.groups)  # the mean curves (figures, AUC) never reach it


def test_naive_never_reaching_is_an_unbounded_speed_up_without_an_interval_from_one_seed():
    runs = [record("naive", 0, np.full(len(STEPS), 0.3)), record("uges", 0, ramp(5_000))]
    rep = build_report(runs, ReportOptions(), ref_max_score=1.0)
    (s,) = rep.speed
    assert math.isinf(s.speedup.point) and math.isnan(s.speedup.lo) and math.isnan(s.speedup.hi)
    assert s.baseline_steps is None and s.uges_steps == 4000
    assert s.note == "naive does not reach the threshold within 10,000 steps"
    (line,) = [x for x in headline(rep) if x.startswith("speed of learning")]
    assert "uges in 4,000 steps, naive never" in line and "no interval, no verdict" in line
    assert "supported" not in line  # one seed a group: nothing to resample, no claim


def test_human_data_multiplier_from_a_sweep():
    # Flat curves: the AUC is the level. Naive at 5, 10, 25, 50 expert trajectories: 0.2..0.8;
    # UGES at 5: 0.7 -> the smallest swept amount where naive's IQM reaches 0.7 is 50: 50 / 5 = 10x
    # (tolerance 0); read on the sweep, not interpolated between 25 and 50.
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
    assert m[5].baseline_needed == 50 and m[5].multiplier.point == pytest.approx(10.0)
    assert m[5].multiplier.lo == m[5].multiplier.hi == m[5].multiplier.point  # identical seeds: no spread
    assert m[5].uges_score == pytest.approx(0.7) and m[5].min_seeds == 2
    assert [k for k, _ in m[5].sweep] == [5, 10, 25, 50]
    assert [v for _, v in m[5].sweep] == pytest.approx([0.2, 0.4, 0.6, 0.8])
    assert m[5].note == "naive matches at 50 trajectories, not at 25"
    assert m[25].baseline_needed is None and math.isinf(m[25].multiplier.point)  # 0.9: never matched
    # a tolerance of 0.1 of the optimum: 0.6 at 25 counts as matching 0.7 -> 25 / 5 = 5x
    loose = build_report(runs, ReportOptions(tolerance=0.1, n_boot=50), ref_max_score=1.0)
    assert {r.uges_expert: r.multiplier.point for r in loose.multipliers}[5] == pytest.approx(5.0)
    lines = [x for x in headline(rep) if x.startswith("human-data efficiency")]
    assert len(lines) == 2 and "multiplier = 10.0x [10.0x, 10.0x]: supported" in lines[0]
    rep = build_report(runs, ReportOptions(tolerance=0.0, match="final", uges_expert=5, n_boot=50), 1.0)
    assert [r.uges_expert for r in rep.multipliers] == [5]
    assert rep.multipliers[0].multiplier.point == pytest.approx(10.0)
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
    assert data["speed_of_learning"][0]["speedup"]["point"] == pytest.approx(2.0)
    csv_lines = (res.out / "scores.csv").read_text().splitlines()
    assert csv_lines[0].startswith("data,expert_trajectories") and len(csv_lines) == 3
    summary = (res.out / "summary.md").read_text()
    assert "uges report" in summary
    # the speed-up against the baseline is stated once, in the headline, from the one definition
    assert summary.count("speed-up (") == 1 and summary.count("x [") == 1  # one figure with its interval
    assert "speed-up (naive / uges steps) = 2.00x [" in summary and "naive / uges =" not in summary
    assert data["speed_of_learning"][0]["paired"]  # the same seed's runs on the same dataset
    # the tests say what is primary and what is corrected; the seeds' shared offsets cancel in the paired test
    assert "Primary comparison: uges against naive on e10+s50, uncorrected." in summary
    assert "No other final-score comparison is tested, so there is no family to correct." in summary
    assert ("final score (primary), IQM(uges) - IQM(naive) = 0.000 [0.000, 0.000], 90% [0.000, 0.000] (paired): "
            "equivalent within +-0.05 (90% interval inside the margin)") in summary
    assert "no effect" not in summary
    stats_data = json.loads((res.out / "stats.json").read_text())
    (comp,) = stats_data["by_data"][0]["comparisons"]
    assert comp["speedup"] == data["speed_of_learning"][0]["speedup"]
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


def test_sweep_score_is_the_iqm_of_each_runs_auc_with_its_interval():
    """The score the multiplier and the sweep figure read: IQM over seeds of per-run AUCs."""
    levels = (0.1, 0.5, 0.6, 0.7, 5.0)  # 5 seeds: the IQM cuts one at each end -> mean(0.5, 0.6, 0.7)
    runs = [record("uges", s, np.full(len(STEPS), lv)) for s, lv in enumerate(levels)]
    (g,) = build_report(runs, ReportOptions(n_boot=300), ref_max_score=1.0).groups
    assert g.run_scores == pytest.approx(levels)
    assert g.match_score.point == pytest.approx(0.6)
    assert g.match_score.lo <= 0.6 <= g.match_score.hi and g.match_score.lo < g.match_score.hi
    assert g.auc == pytest.approx(np.mean(levels))  # the AUC column stays the mean curve's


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


# --------------------------------------------------------------------------- the timing verdict


def _control(other, outcome, speedup=None, margin=0.05):
    """A comparison as stats.json holds it: the final score's tested outcome and, optionally, the speed-up."""
    c = {"other": other, "final_iqm_difference": {"outcome": outcome, "margin": margin}}
    if speedup is not None:
        c["speedup"] = stats.Estimate(*speedup).to_dict()
    return c


def test_timing_line_says_when_uges_is_worse_than_its_matched_controls():
    """A difference below no effect is a measured effect (UGES is worse), never "nothing"."""
    worse = _timing_adds_line("e10", "uges", [_control("ratio", "lower", (0.5, 0.4, 0.6)),
                                              _control("shuffled", "not shown")])
    assert worse == ("[e10] uges's timing costs against its expert share: it scores lower than ratio and is slower "
                     "than ratio, each significant (a speed-up by its interval, uncorrected)")
    slower = _timing_adds_line("e10", "uges", [_control("ratio", "equivalent", (0.5, 0.4, 0.9))])
    assert "is slower than ratio" in slower and "scores lower" not in slower and "nothing" not in slower
    mixed = _timing_adds_line("e10", "uges", [_control("ratio", "higher"),
                                              _control("shuffled", "equivalent", (0.5, 0.4, 0.9))])
    assert mixed == ("[e10] uges's timing has mixed effects over its expert share: it scores higher than ratio but "
                     "is slower than shuffled, each significant (a speed-up by its interval, uncorrected)")
    better = _timing_adds_line("e10", "uges", [_control("ratio", "not shown", (2.0, 1.5, 2.5))])
    assert better == ("[e10] uges's timing adds to its expert share: it learns faster than ratio, each significant "
                      "(a speed-up by its interval, uncorrected)")
    assert _timing_adds_line("e10", "uges", [_control("naive", "lower")]) is None  # not a matched control


def test_timing_adds_nothing_only_where_every_control_is_equivalent():
    """"Adds nothing" rests on the equivalence tests; an interval that is merely wide says "not shown"."""
    both = [_control("ratio", "equivalent", (1.0, 0.8, 1.3)), _control("shuffled", "equivalent")]
    assert _timing_adds_line("e10", "uges", both) == (
        "[e10] uges's timing adds nothing beyond +-0.05 to the final score over its expert share: equivalent to "
        "ratio (ratio at its share) and shuffled (its expert batches at random steps) (two one-sided tests), "
        "and no speed-up interval excludes 1")
    one_open = [_control("ratio", "equivalent"), _control("shuffled", "not shown", (1.0, 0.8, 1.3))]
    assert _timing_adds_line("e10", "uges", one_open) == (
        "[e10] uges's timing: a gain or a loss over its expert share is not shown: equivalent to ratio; against "
        "shuffled neither a difference nor equivalence within +-0.05")
    assert "nothing" not in _timing_adds_line("e10", "uges", [_control("ratio", "not measurable")])
    scheduled = _timing_adds_line("e10", "uges", [_control("schedule", "equivalent"), _control("shuffled", "equivalent")])
    assert "schedule (its expert batches on a fixed schedule) and shuffled (its expert batches at random" in scheduled


def test_timing_line_reads_the_paired_difference_both_ways():
    """UGES 0.1 below ratio on every seed: significantly worse, though P(uges > ratio) alone shows nothing.

    The seeds spread the scores over 0.2..0.9 (each seed's own data draw) far more than the
    samplers differ, so the unpaired probability of improvement, 36/100 (uges beats ratio
    where its seed is two or more steps above ratio's), has an interval that includes 0.5.
    Paired by dataset and seed, every replicate of the IQM difference is -0.1 exactly.
    """
    level = np.linspace(0.2, 0.9, 10)
    runs = [record(s, seed, np.full(len(STEPS), v - (0.1 if s == "uges" else 0.0)))
            for s in ("uges", "ratio") for seed, v in enumerate(level)]
    opts = ReportOptions(n_boot=400)
    sec = build_section(build_report(runs, opts, ref_max_score=1.0), runs, reps=400)
    (timing,) = [line for line in sec.lines if "timing" in line]
    assert timing == "[e10+s50] uges's timing costs against its expert share: it scores lower than ratio, each significant"
    assert "nothing" not in " ".join(sec.lines)
    (comp,) = sec.data["by_data"][0]["comparisons"]
    assert comp["final_poi"]["point"] == pytest.approx(0.36)
    assert comp["final_poi"]["lo"] < 0.5 < comp["final_poi"]["hi"]
    diff = comp["final_iqm_difference"]
    assert diff["paired"] and diff["estimate"]["point"] == pytest.approx(-0.1)
    assert diff["estimate"]["lo"] == pytest.approx(-0.1) and diff["estimate"]["hi"] == pytest.approx(-0.1)
    assert diff["p"] == 0.0 and diff["outcome"] == "lower"


# --------------------------------------------------------------------------- pairs and the family of tests


def test_runs_are_matched_by_dataset_and_seed():
    """A per-seed mix (mix-s<seed>) is one data draw: the samplers' runs on it with that seed are a pair."""
    runs = [record(s, seed, ramp(4000), dataset=f"mix-s{seed}") for s in ("uges", "naive") for seed in (2, 0, 1)]
    rep = build_report(runs, ReportOptions(n_boot=50), ref_max_score=1.0)
    u, n = rep.groups
    iu, io = matched_rows(u, n)
    assert [u.pair_keys[i] for i in iu] == [n.pair_keys[i] for i in io] == [("mix-s0", 0), ("mix-s1", 1),
                                                                             ("mix-s2", 2)]
    short = build_report(runs[:-1], ReportOptions(n_boot=50), ref_max_score=1.0)  # naive seed 1 missing
    assert matched_rows(*short.groups) is None
    other_data = [record("uges", 0, ramp(4000), dataset="a"), record("naive", 0, ramp(4000), dataset="b")]
    assert matched_rows(*build_report(other_data, ReportOptions(n_boot=50), ref_max_score=1.0).groups) is None


def _family_runs():
    """Four samplers x 4 seeds at two amounts of data; ratio is UGES on every seed, naive 0.2 lower, shuffled +-0.2."""
    level = np.array([0.3, 0.5, 0.7, 0.4])
    shift = {"uges": 0.0, "naive": -0.2, "ratio": 0.0, "shuffled": 0.0}
    runs = []
    for expert in (2, 10):
        for s, d in shift.items():
            for seed, v in enumerate(level):
                wobble = 0.2 * (-1) ** seed if s == "shuffled" else 0.0
                runs.append(record(s, seed, np.full(len(STEPS), v + d + wobble), expert=expert,
                                   dataset=f"mix-s{seed}-e{expert}"))
    return runs


def test_the_primary_comparison_is_uncorrected_and_holm_corrects_the_rest():
    runs = _family_runs()
    rep = build_report(runs, ReportOptions(n_boot=500), ref_max_score=1.0)
    sec = build_section(rep, runs, reps=500)
    comps = {(b["data"], c["other"]): c["final_iqm_difference"] for b in sec.data["by_data"] for c in b["comparisons"]}
    tests = sec.data["tests"]
    assert tests["primary"] == "uges-vs-naive@e2+s50" and tests["family_size"] == 5  # 6 comparisons, one primary
    assert comps[("e2+s50", "naive")]["role"] == "primary" and comps[("e2+s50", "naive")]["p_adjusted"] is None
    family = [c for c in comps.values() if c["role"] == "secondary"]
    np.testing.assert_allclose([c["p_adjusted"] for c in family], stats.holm([c["p"] for c in family]))
    np.testing.assert_allclose([c["p_equivalence_adjusted"] for c in family],
                               stats.holm([c["p_equivalence"] for c in family]))
    # paired, naive is 0.2 below on every seed; ratio is UGES itself; shuffled differs by +-0.2 a seed
    assert comps[("e2+s50", "naive")]["outcome"] == comps[("e10+s50", "naive")]["outcome"] == "higher"
    assert comps[("e10+s50", "ratio")]["outcome"] == "equivalent"
    assert comps[("e10+s50", "shuffled")]["outcome"] == "not shown"
    assert "Primary comparison: uges against naive on e2+s50, uncorrected." in sec.method
    assert "Holm's correction over the family of the 5 other final-score comparisons" in sec.method
    timing = [line for line in sec.lines if "timing" in line]
    assert timing[0] == ("[e2+s50] uges's timing: a gain or a loss over its expert share is not shown: equivalent "
                         "to ratio; against shuffled neither a difference nor equivalence within +-0.05")
    primary_line = next(line for line in sec.lines if "(primary)" in line)
    assert primary_line.startswith("[e2+s50] final score (primary), IQM(uges) - IQM(naive) = 0.200 [0.200, 0.200]")
    assert primary_line.endswith("uges better (significant: 95% interval excludes 0)")
    assert any("(secondary)" in line and "after Holm's correction" in line for line in sec.lines)
    # a recipe names another primary, on a given amount of data
    rep = build_report(runs, ReportOptions(n_boot=500, primary="uges-vs-ratio@e10+s50"), ref_max_score=1.0)
    tests = build_section(rep, runs, reps=500).data["tests"]
    assert tests["primary"] == "uges-vs-ratio@e10+s50" and tests["family_size"] == 5
    rep = build_report(runs, ReportOptions(n_boot=500, primary="uges-vs-expert-only"), ref_max_score=1.0)
    sec = build_section(rep, runs, reps=500)
    assert sec.data["tests"]["primary"] is None and sec.data["tests"]["family_size"] == 6
    assert "Primary comparison uges-vs-expert-only: no such pair" in sec.method


def test_the_equivalence_margin_is_a_share_of_the_optimum():
    """0.05 of an optimum return of 200 is a margin of 10 return units."""
    runs = [record(s, seed, np.full(len(STEPS), 100.0 + seed + (3.0 if s == "uges" else 0.0)))
            for s in ("uges", "ratio") for seed in range(3)]
    rep = build_report(runs, ReportOptions(n_boot=200, threshold=150.0), ref_max_score=200.0)
    (comp,) = build_section(rep, runs, reps=200).data["by_data"][0]["comparisons"]
    assert comp["final_iqm_difference"]["margin"] == pytest.approx(10.0)
    assert comp["final_iqm_difference"]["estimate"]["point"] == pytest.approx(3.0)


@pytest.mark.parametrize("primary, message", [
    ("uges", "--primary is SAMPLER-vs-SAMPLER or SAMPLER-vs-SAMPLER@DATA"),
    ("uges-vs-naive@", "--primary is SAMPLER-vs-SAMPLER"),
    ("naive-vs-uges", r"--primary compares the measured sampler \(--uges-sampler uges\) with another"),
    ("uges-vs-uges", "--primary compares the measured sampler"),
])
def test_a_bad_primary_is_a_one_line_error(primary, message):
    with pytest.raises(UsageError, match=message):
        ReportOptions(primary=primary).validate()
    ReportOptions(primary="uges-vs-return-weighted@e10+s50").validate()


def test_the_report_shows_each_pools_own_behaviour_once_d_soa_first():
    from uges_cli.report.behaviour import Pool, behaviour_lines
    from uges_cli.report.groups import RunRecord

    def rec(name, pools):
        return RunRecord(name=name, path=name, sampler="naive", seed=0, dataset="mix", env_id="e",
                         expert_trajectories=10, soa_trajectories=50, evals=[], planned_steps=1, pools=pools)

    pools = {"expert": Pool("expert-v0", 60, 63), "soa": Pool("soa-v0", 150, 251)}
    lines = behaviour_lines([rec("a", pools), rec("b", pools), rec("c", {})])
    assert len(lines) == 2
    assert lines[0].startswith("D_SOA soa-v0: success 0.598 (150 of 251 episodes)")
    assert lines[1].startswith("D_H expert-v0: success 0.952 (60 of 63 episodes)")
    # a dense task: no success, the pool's mean return (normalised by its reference scores where it has them)
    dense = {"soa": Pool("soa-v0", 75, 75, mean_return=1602.81, normalized=53.06), "expert": Pool("expert-v0", 12, 12,
                                                                                                   mean_return=2738.7)}
    lines = behaviour_lines([rec("d", dense)])
    assert lines[0].startswith("D_SOA soa-v0: mean return 1602.8, normalised 53.1 over 75 episodes: the behaviour")
    assert lines[1].startswith("D_H expert-v0: mean return 2738.7 over 12 episodes")
