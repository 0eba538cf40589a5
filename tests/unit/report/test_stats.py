"""uges_cli.report.stats: rliable's definitions on hand-computed cases, intervals that cover, verdicts."""

import math

import numpy as np
import pytest

from uges_cli.report import stats


def test_iqm_is_the_quarter_trimmed_mean():
    assert stats.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert stats.iqm([5.0, 1.0, 100.0]) == pytest.approx(35.333333)  # n=3 cuts nothing
    assert stats.iqm([1, 2, 3, 4, 1000]) == pytest.approx(3.0)  # int(1.25) = 1 cut each end
    np.testing.assert_allclose(stats.iqm(np.array([[1, 10], [2, 20], [3, 30], [4, 40]]), axis=0), [2.5, 25])


def test_probability_of_improvement_counts_ties_as_half():
    est = stats.probability_of_improvement([1.0, 2.0, 3.0], [2.0, 2.0, 2.0], reps=200)
    assert est.point == pytest.approx(0.5)  # (0 + 3 x 0.5 + 3) / 9
    assert stats.probability_of_improvement([3, 4], [1, 2], reps=200).point == 1.0
    two_tasks = stats.probability_of_improvement([[3, 0], [4, 0]], [[1, 1], [2, 1]], reps=200)
    assert two_tasks.point == pytest.approx(0.5)  # task 1 gives 1, task 2 gives 0


def test_performance_profile_is_the_share_above_tau():
    prof, lo, hi = stats.performance_profile([0.1, 0.5, 0.9], [0.0, 0.5, 1.0], reps=300)
    np.testing.assert_allclose(prof, [1.0, 1 / 3, 0.0])  # strictly above tau
    assert (lo <= prof + 1e-12).all() and (hi >= prof - 1e-12).all()


def test_aggregate_interval_is_seeded_and_covers():
    rng = np.random.default_rng(0)
    x = rng.normal(0.6, 0.1, size=12)
    a, b = stats.aggregate(x, seed=1), stats.aggregate(x, seed=1)
    assert a == b and a.lo < a.point < a.hi
    assert stats.aggregate(np.full(5, 0.7)).text() == "0.70 [0.70, 0.70]"
    # coverage of the true IQM (= mean of a symmetric distribution) over repeated experiments
    covered = [stats.aggregate(rng.normal(0.5, 0.1, 20), reps=400, seed=i).excludes(0.5) for i in range(100)]
    assert 0.0 <= np.mean(covered) <= 0.15


def test_stratified_bootstrap_resamples_within_tasks():
    x = np.array([[0.0, 10.0], [1.0, 11.0]])
    boot = stats._stratified_resample(x, 50, np.random.default_rng(0))
    assert set(np.unique(boot[:, :, 0])) <= {0.0, 1.0} and set(np.unique(boot[:, :, 1])) <= {10.0, 11.0}


def test_a_paired_difference_cancels_what_matched_runs_share():
    # Each seed shifts both samplers' scores alike (its data draw); the samplers differ by 0.05 on every seed.
    rng = np.random.default_rng(0)
    seed_effect = rng.normal(0, 0.3, size=20)
    x, y = seed_effect + 0.05, seed_effect.copy()
    paired = stats.aggregate_difference(x, y, how="mean", reps=500, paired=True)
    unpaired = stats.aggregate_difference(x, y, how="mean", reps=500)
    assert paired.point == pytest.approx(0.05) and unpaired.point == pytest.approx(0.05)
    assert paired.lo == pytest.approx(0.05) and paired.hi == pytest.approx(0.05)  # the shift is all there is
    assert unpaired.lo < 0 < unpaired.hi  # independent resampling sees the seeds' spread
    with pytest.raises(ValueError, match="matched one to one"):
        stats.aggregate_difference(x, y[:10], paired=True)


def test_bootstrap_p_values_are_read_where_the_percentile_interval_crosses():
    # Five replicates: np.percentile interpolates between them at position q * 4.
    boot = np.array([-0.03, -0.01, 0.01, 0.03, 0.05])
    # 0 sits at position 1.5 (halfway from -0.01 to 0.01): a tail of 1.5/4 each side, two-sided 0.75
    assert stats.p_no_difference(boot) == pytest.approx(0.75)
    # +0.04 sits at position 3.5: an upper tail of 1 - 3.5/4 = 0.125; nothing is below -0.04
    assert stats.p_equivalence(boot, 0.04) == pytest.approx(0.125)
    # so equivalent at alpha 0.2 (the 60% interval [-0.014, 0.034] is inside +-0.04), not at 0.1 (80%: up to 0.042)
    assert stats._interval(boot, 0.6) == pytest.approx((-0.014, 0.034))
    assert stats._interval(boot, 0.8)[1] == pytest.approx(0.042)
    assert stats.p_no_difference(np.array([0.01, 0.02])) == 0.0  # every replicate above 0
    assert stats.p_equivalence(np.array([0.1, 0.2]), 0.05) == 1.0  # every replicate beyond the margin
    # 0.05 sits at position (0.05 - 0.01) / 0.19 of the one step from 0.01 to 0.2
    assert stats.p_equivalence(np.array([0.01, 0.2]), 0.05) == pytest.approx(1 - 0.04 / 0.19)
    assert math.isnan(stats.p_no_difference(np.array([0.1, math.nan])))


def test_holm_scales_the_sorted_p_values_and_keeps_them_monotone():
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> running max 0.06 for the last
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(stats.holm([0.6, 0.7]), [1.0, 1.0])  # capped at 1
    out = stats.holm([math.nan, 0.02, 0.04])  # NaN: nothing tested, not counted in m = 2
    assert math.isnan(out[0]) and out[1:] == pytest.approx([0.04, 0.04])
    assert stats.holm([]).shape == (0,)


def test_a_paired_difference_test_has_three_outcomes():
    seed_effect = np.array([0.1, 0.5, 0.9, 0.3])
    # better on every seed by 0.02: each paired replicate is +0.02, significant and inside the margin
    up = stats.difference_test(seed_effect + 0.02, seed_effect, 0.05, how="mean", reps=500, paired=True)
    assert (up.estimate.lo, up.estimate.hi) == pytest.approx((0.02, 0.02)) and up.p == 0.0
    assert up.outcome() == "higher" and up.equivalence.level == pytest.approx(0.9)
    line = stats.difference_verdict("IQM(u) - IQM(r)", up, "u")
    assert line == ("IQM(u) - IQM(r) = 0.020 [0.020, 0.020], 90% [0.020, 0.020] (paired): u better (significant: "
                    "95% interval excludes 0; smaller than the +-0.05 margin)")
    # differences of +-0.01 on two seeds: replicate means -0.01, 0 or +0.01 (1/4, 1/2, 1/4), all inside +-0.05
    eq = stats.difference_test([0.51, 0.49], [0.5, 0.5], 0.05, how="mean", reps=2000, paired=True)
    assert (eq.estimate.lo, eq.estimate.hi) == pytest.approx((-0.01, 0.01)) and eq.p_equivalence == 0.0
    assert eq.outcome() == "equivalent" and "equivalent within +-0.05 (90% interval inside the margin)" in (
        stats.difference_verdict("d", eq, "u"))
    # +0.4 and -0.2: replicate means -0.2, +0.1, +0.4: neither excludes 0 nor fits the margin
    wide = stats.difference_test([0.9, 0.3], [0.5, 0.5], 0.05, how="mean", reps=2000, paired=True)
    assert wide.estimate.point == pytest.approx(0.1) and wide.outcome() == "not shown"
    assert wide.p_equivalence > 0.2
    assert stats.difference_verdict("d", wide, "u").endswith(
        "not shown (neither a difference nor equivalence within +-0.05)")
    # Holm-adjusted p-values decide instead, and the line says so
    assert wide.outcome(p=0.01, p_equivalence=1.0) == "higher"
    assert stats.difference_verdict("d", eq, "u", p=1.0, p_equivalence=0.2).endswith(
        "not shown (neither a difference nor equivalence within +-0.05 after Holm's correction)")
    assert stats.difference_verdict("d", eq, "u", p=1.0, p_equivalence=0.01).endswith(
        "equivalent within +-0.05 (adjusted p = 0.01 after Holm's correction)")
    # the bootstrap is aggregate_difference's: the same interval for the same seed
    x, y = np.random.default_rng(1).random((2, 12))
    assert stats.difference_test(x, y, 0.05, reps=300, seed=4).estimate == stats.aggregate_difference(
        x, y, reps=300, seed=4)
    with pytest.raises(ValueError, match="margin must be > 0"):
        stats.difference_test(x, y, 0.0)


def test_a_paired_speedup_resamples_matched_runs_together():
    # Two seeds, each 2x slower in the slow group: seed A at 200 vs 400 steps, seed B at 400 vs 800.
    grid = np.array([0, 200, 400, 600, 800])
    fast = np.array([[0, 1, 1, 1, 1], [0, 0, 1, 1, 1]], dtype=float)
    slow = np.array([[0, 0, 1, 1, 1], [0, 0, 0, 0, 1]], dtype=float)
    # Paired, a replicate holds whole seeds of both groups: the ratio is 2 in each.
    paired = stats.speedup(grid, fast, slow, 0.8, reps=2000, paired=True)
    assert (paired.point, paired.lo, paired.hi) == (2.0, 2.0, 2.0)
    # Unpaired, fast {A, A} with slow {B, B} gives 800 / 200 = 4 (3/16 of replicates), the mirror 400 / 400 = 1.
    unpaired = stats.speedup(grid, fast, slow, 0.8, reps=2000)
    assert (unpaired.point, unpaired.lo, unpaired.hi) == (2.0, 1.0, 4.0)
    with pytest.raises(ValueError, match="matched one to one"):
        stats.speedup(grid, fast, slow[:1], 0.8, paired=True)


def test_steps_to_threshold_reads_the_grid_only():
    grid = np.array([0, 250, 500, 750])
    curves = np.array([[0.0, 0.7, 0.9, 0.9], [0.0, 0.75, 0.85, 0.9], [0.1, 0.79, 0.95, 1.0]])
    est = stats.steps_to_threshold(grid, curves, 0.8, how="mean", reps=300)
    assert est.point == 500  # the mean crosses 0.8 between 250 and 500: the grid says 500, not ~300
    assert set([est.lo, est.hi]) <= {250.0, 500.0}
    never = stats.steps_to_threshold(grid, curves * 0.5, 0.8, reps=100)
    assert math.isinf(never.point) and "not reached" in never.text()


def test_speedup_is_the_ratio_of_grid_steps():
    grid = np.arange(0, 1001, 100)
    fast = np.tile(np.clip(grid / 300, 0, 1), (6, 1))  # reaches 0.8 at 300
    slow = np.tile(np.clip(grid / 700, 0, 1), (6, 1))  # at 600
    est = stats.speedup(grid, fast, slow, 0.8, reps=200)
    assert est.point == pytest.approx(600 / 300) and est.lo == est.hi == est.point


def test_speedup_reads_the_iqm_curve_and_says_which_side_never_gets_there():
    grid = np.array([0.0, 100, 200, 300, 400])
    # Four runs each, one collapsed: the IQM (middle two of four) is the healthy curve.
    fast = np.array([[0.0, 0.5, 0.9, 1.0, 1.0]] * 3 + [[0.0, 0.0, 0.0, 0.0, 0.0]])  # IQM reaches 0.8 at 200
    slow = np.array([[0.0, 0.2, 0.4, 0.6, 0.8]] * 3 + [[0.0, 0.0, 0.0, 0.0, 0.0]])  # at 400
    assert stats.first_reach(grid, fast, 0.8) == 200 and stats.first_reach(grid, slow, 0.8) == 400
    assert math.isinf(stats.first_reach(grid, fast, 0.8, how="mean"))  # the mean tops out at 0.75: never
    est = stats.speedup(grid, fast, slow, 0.8, reps=200)
    assert est.point == pytest.approx(400 / 200)
    assert math.isinf(stats.speedup(grid, fast, slow * 0.5, 0.8, reps=50).point)  # the slow group never
    assert stats.speedup(grid, fast * 0.5, slow, 0.8, reps=50).point == 0.0  # the fast group never
    at_start = np.array([[0.9, 0.9, 0.9, 1.0, 1.0]] * 4)  # at the threshold from the first evaluation
    assert math.isnan(stats.speedup(grid, at_start, slow, 0.8, reps=50).point)  # 400 / 0: not resolved
    assert math.isinf(stats.speedup(grid, at_start, slow * 0.5, 0.8, reps=50).point)  # the slow group never
    empty = stats.speedup(np.zeros(0), np.zeros((2, 0)), np.zeros((2, 0)), 0.8, reps=20)
    assert math.isnan(empty.point) and math.isinf(stats.first_reach(np.zeros(0), np.zeros((2, 0)), 0.8))


def test_a_speedup_where_neither_group_reaches_the_target_claims_nothing():
    """One UGES run of ten reaches 0.8, no baseline run does: the IQM curves never
    get there, most resamples have no speed-up at all, and the few where UGES's IQM
    gets there are infinite. Conditioning on those would read as "supported"."""
    grid = np.arange(0, 1001, 100)
    fast = np.tile(np.full(grid.shape, 0.4), (10, 1))
    fast[0] = np.clip(grid / 500, 0, 1)  # reaches 0.8 at 400
    slow = np.tile(np.full(grid.shape, 0.3), (10, 1))
    est = stats.speedup(grid, fast, slow, 0.8, reps=500)
    assert math.isnan(est.point) and math.isnan(est.lo) and math.isnan(est.hi)
    assert "not measurable" in stats.verdict("speed-up", est, 1.0)
    # a verdict needs a point estimate, whatever the interval says
    assert "not measurable" in stats.verdict("x", stats.Estimate(math.nan, 2.0, 3.0), 1.0)


def test_data_multiplier_on_the_sweep_with_tolerance():
    ref = np.full(5, 0.80)
    sweep = {2: np.full(5, 0.5), 5: np.full(5, 0.70), 10: np.full(5, 0.78), 25: np.full(5, 0.9)}
    strict = stats.data_multiplier(ref, sweep, 2, tolerance=0.0, reps=100)
    loose = stats.data_multiplier(ref, sweep, 2, tolerance=0.05, reps=100)
    assert strict.point == pytest.approx(25 / 2) and loose.point == pytest.approx(10 / 2)
    assert math.isinf(stats.data_multiplier(np.full(5, 0.99), sweep, 2, 0.0, reps=50).point)
    rng = np.random.default_rng(0)
    noisy = {k: v + rng.normal(0, 0.05, 5) for k, v in sweep.items()}
    est = stats.data_multiplier(ref + rng.normal(0, 0.05, 5), noisy, 2, 0.05, reps=500)
    assert est.lo <= est.point <= est.hi and est.lo < est.hi  # seed noise widens it
    # matched already at the smallest amount: 2 / 5, an upper bound read on the sweep
    assert stats.data_multiplier(np.full(5, 0.4), sweep, 5, 0.0, reps=50).point == pytest.approx(0.4)
    # the IQM, not the mean: one outlier run of five at 10 trajectories does not move it
    outlier = {**sweep, 10: np.array([0.78, 0.78, 0.78, 0.78, -5.0])}
    assert stats.data_multiplier(ref, outlier, 2, 0.05, reps=50).point == pytest.approx(10 / 2)


def test_an_estimate_without_interval_states_the_point_only():
    one = stats.Estimate(2.0, 2.0, 2.0).without_interval()
    assert one.point == 2.0 and math.isnan(one.lo) and math.isnan(one.hi)
    assert one.text(".2f", "x", interval=False) == "2.00x"
    assert stats.Estimate(math.inf, 1.5, math.inf).text(".1f", "x") == "not reached [1.5x, not reached]"


def test_verdicts_claim_only_what_the_interval_supports():
    yes = stats.verdict("P(UGES > naive)", stats.Estimate(0.74, 0.58, 0.88), 0.5)
    no = stats.verdict("P(UGES > naive)", stats.Estimate(0.55, 0.38, 0.71), 0.5)
    worse = stats.verdict("speed-up", stats.Estimate(0.5, 0.3, 0.8), 1.0)
    assert "supported" in yes and "not shown" in no and "includes 0.5" in no and "opposite" in worse
    assert "no effect" not in no  # an interval that includes 0.5 does not show no effect: only equivalence can
    assert "not measurable" in stats.verdict("x", stats.Estimate(math.nan, math.nan, math.nan), 1.0)


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_agrees_with_rliable_where_installed():
    rly = pytest.importorskip("rliable.library")
    metrics = pytest.importorskip("rliable.metrics")
    rng = np.random.default_rng(3)
    x, y = rng.random((10, 2)), rng.random((10, 2)) * 0.8
    assert stats.iqm(x) == pytest.approx(metrics.aggregate_iqm(x))
    assert stats.probability_of_improvement(x, y, reps=10).point == pytest.approx(
        metrics.probability_of_improvement(x, y))
    ours = stats.aggregate(x, reps=2000)
    _, ci = rly.get_interval_estimates({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=2000,
                                       random_state=np.random.RandomState(0))
    assert ours.lo == pytest.approx(ci["x"][0, 0], abs=0.03) and ours.hi == pytest.approx(ci["x"][1, 0], abs=0.03)
