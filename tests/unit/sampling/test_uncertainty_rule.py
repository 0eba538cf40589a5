"""UGES's detrended and quantile rules on synthetic uncertainty streams, against the running-mean rule.

"Alternates" and "locks in" are measured on the 0/1 expert sequence
(:func:`~uges_cli.sampling.decisions.timing_stats`): ``switch_ratio`` is the rate of
pool switches over the rate independent decisions at the same share would give
(about 1 = independent, near 2 = strict alternation, near 0 = long blocks), and
the longest run of expert batches.
"""

import numpy as np
import pytest

from uges_cli.sampling import Threshold, UgesSampler, Uncertainty
from uges_cli.sampling.decisions import timing_stats

SOA = np.arange(0, 1000)
EXPERT = np.arange(1000, 1200)
STEPS = 4000


def _stationary_probe(scale=1.0, seed=0):
    """sigma and |Q| drawn independently per call: a stationary signal (times ``scale``)."""
    rng = np.random.default_rng(seed)

    def probe(idx):
        return Uncertainty(sigma=scale * float(rng.lognormal(0.0, 0.3)), q_abs=scale * float(rng.uniform(5, 6)))

    return probe


def _run_quantile(probe, steps=STEPS, rule="quantile", **kw):
    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse(rule, **kw))
    batches = [s.next_batch(probe=probe) for _ in range(steps)]
    return s, np.array([b[0] >= 1000 for b in batches]), batches


@pytest.mark.parametrize("rule", ["detrended", "quantile"])
def test_stationary_signal_neither_alternates_nor_locks_in(rule):
    s, expert, _ = _run_quantile(_stationary_probe(), rule=rule)
    st = timing_stats(expert[500:])  # after the first window
    assert 0.15 <= st.share <= 0.25  # about 1 - quantile (0.8), within the budget
    assert 0.8 <= st.switch_ratio <= 1.2  # like independent decisions
    assert st.longest_expert_run <= 8  # independent draws at p=0.2 rarely give more than 6
    assert st.mean_expert_run == pytest.approx(1 / (1 - st.share), rel=0.15)
    assert np.isfinite(s.metrics()["eps"]) and 0 < s.metrics()["signal"] < 1


def test_running_mean_rule_alternates_where_the_quantile_rule_does_not():
    """The running-mean rule reads sigma of the batch just trained on; when that depends on the
    pool (here expert batches are better known), it flips pools every step."""
    rng = np.random.default_rng(1)
    old = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("running-mean"))
    flags = []
    for _ in range(STEPS):
        idx = old.next_batch()
        flags.append(idx[0] >= 1000)
        old.observe((0.8 if flags[-1] else 1.2) + 0.05 * rng.standard_normal())
    assert timing_stats(np.array(flags)).switch_ratio > 1.8  # near strict alternation

    def pool_dependent_probe(idx):  # the quantile rule probes D_SOA candidates only
        assert (idx < 1000).all()
        return Uncertainty(sigma=1.2 + 0.05 * rng.standard_normal(), q_abs=10.0)

    _, expert, _ = _run_quantile(pool_dependent_probe)
    assert 0.8 <= timing_stats(expert[500:]).switch_ratio <= 1.2


def test_value_growth_does_not_read_as_uncertainty():
    """sigma and |Q| growing together tenfold (values propagating): the running-mean rule on raw
    sigma locks into D_H, the quantile rule on relative sigma keeps its share."""
    rng = np.random.default_rng(2)
    growth = np.linspace(1.0, 10.0, STEPS)
    old = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold(None, halflife=200))
    flags = []
    for t in range(STEPS):
        flags.append(old.next_batch()[0] >= 1000)
        old.observe(growth[t] * rng.lognormal(0.0, 0.05))
    assert np.mean(flags) > 0.9

    step = iter(range(STEPS))

    def growing(idx):
        g = growth[next(step)]
        return Uncertainty(sigma=g * float(rng.lognormal(0.0, 0.3)), q_abs=g * 5.0)

    _, expert, _ = _run_quantile(growing)
    assert 0.15 <= expert[500:].mean() <= 0.25


def _falling_probe(seed=4):
    """A converging ensemble: relative spread falling 10x over the run (as on Monolith), batch noise on top."""
    rng = np.random.default_rng(seed)
    step = iter(range(STEPS))

    def probe(idx):
        level = 0.34 * 0.1 ** (next(step) / STEPS)
        u = level * float(rng.lognormal(0.0, 0.15))
        return Uncertainty(sigma=u, q_abs=1.0 - u)

    return probe


def test_a_falling_signal_starves_the_quantile_rule_but_not_the_detrended_one():
    _, expert, _ = _run_quantile(_falling_probe(), rule="quantile")
    assert expert[500:].mean() < 0.06  # a falling value rarely beats its own recent quantile
    s, expert, _ = _run_quantile(_falling_probe(), rule="detrended")
    st = timing_stats(expert[500:])
    assert 0.15 <= st.share <= 0.25  # about 1 - quantile, as on a stationary signal
    assert 0.8 <= st.switch_ratio <= 1.2 and st.longest_expert_run <= 8
    assert s.metrics()["signal"] < 1  # the logged signal is the detrended log spread


def test_detrended_rule_does_not_depend_on_the_spread_scale():
    """Any common factor of the relative spread cancels in log u minus its level."""
    def scaled(k, seed=5):
        rng = np.random.default_rng(seed)
        return lambda idx: Uncertainty(sigma=k * float(rng.lognormal(0.0, 0.3)), q_abs=1.0)

    _, a, _ = _run_quantile(scaled(0.01), steps=1500, rule="detrended")
    _, b, _ = _run_quantile(scaled(0.0001), steps=1500, rule="detrended")
    # u = sigma / (sigma + 1) is almost exactly proportional to sigma for such small sigma
    assert (a == b).mean() > 0.99


def test_detrended_rule_resumes_to_the_same_decisions():
    import json

    probe_a, probe_b = _falling_probe(seed=6), _falling_probe(seed=6)
    whole = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("detrended"))
    first = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("detrended"))
    a = [whole.next_batch(probe=probe_a) for _ in range(900)]
    b = [first.next_batch(probe=probe_b) for _ in range(400)]
    second = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("detrended"))
    second.load_state_dict(json.loads(json.dumps(first.state_dict())))  # as the checkpoint stores it
    b += [second.next_batch(probe=probe_b) for _ in range(500)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_rising_relative_uncertainty_is_capped_by_the_budget():
    t = iter(range(STEPS))
    rising = lambda idx: Uncertainty(sigma=1.0 + next(t) / 100, q_abs=10.0)  # noqa: E731
    s, expert, _ = _run_quantile(rising, budget=0.3, window=200)
    # every window of 200 decisions, the current one included, stays within the budget
    windows = np.convolve(expert.astype(int), np.ones(200, int), mode="valid")
    assert windows.max() <= 0.3 * 200
    assert expert.mean() == pytest.approx(0.3, abs=0.01)  # it wants D_H every step: capped
    assert s.budget_refusals > 0 and s.metrics()["budget_refusals"] == s.budget_refusals


@pytest.mark.parametrize("rule", ["detrended", "quantile"])
def test_decisions_do_not_depend_on_the_reward_scale(rule):
    """Rewards x 100 scale Q and sigma x 100: the same decisions and the same batches."""
    _, a, batches_a = _run_quantile(_stationary_probe(1.0, seed=3), steps=1500, rule=rule)
    _, b, batches_b = _run_quantile(_stationary_probe(100.0, seed=3), steps=1500, rule=rule)
    np.testing.assert_array_equal(a, b)
    for x, y in zip(batches_a, batches_b):
        np.testing.assert_array_equal(x, y)
    # the literal rule is not scale-free: eps = 16 in units of Q
    lit = [UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold(16.0)) for _ in range(2)]
    for k, s in zip((1.0, 100.0), lit):
        s.observe(k * 1.0)
    assert lit[0].wants_expert() != lit[1].wants_expert()


@pytest.mark.parametrize("rule", ["detrended", "quantile"])
def test_soa_decisions_train_on_the_probed_batch(rule):
    seen = []

    def probe(idx):
        seen.append(idx.copy())
        return Uncertainty(sigma=float(len(seen) % 7), q_abs=3.0)

    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse(rule))
    for _ in range(300):
        idx = s.next_batch(probe=probe)
        if s.last_expert_share == 0.0:
            np.testing.assert_array_equal(idx, seen[-1])
        else:
            assert (idx >= 1000).all()
    assert len(seen) == 300  # one probe per step, on a D_SOA candidate


@pytest.mark.parametrize("rule", ["detrended", "quantile"])
def test_probing_rules_need_a_probe_and_check_their_options(rule):
    from uges_cli.errors import UsageError

    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse(rule))
    with pytest.raises(UsageError, match="probe"):
        s.next_batch()

    for kw in ({"quantile": 1.0}, {"quantile": 0.0}, {"window": 1}, {"budget": 0.0}, {"budget": 1.5}):
        with pytest.raises(UsageError):
            Threshold.parse(rule, **kw)
    assert Threshold.parse("auto").rule == "running-mean"
    assert Threshold.parse("16").rule == "fixed" and Threshold.parse("16").budget == 1.0
    assert "budget 0.25" in Threshold.parse(rule).describe()
    assert "half-life 50 steps" in Threshold.parse("detrended").describe()
