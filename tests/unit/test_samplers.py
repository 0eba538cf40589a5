"""Samplers: decisions given sigma, determinism, state round trips, bad options."""

import numpy as np
import pytest

from uges_cli.errors import UsageError
from uges_cli.sampling import SAMPLERS, Threshold, UgesSampler, make_sampler

SOA = np.arange(0, 100)
EXPERT = np.arange(100, 120)


def _is_expert(idx):
    return idx >= 100


def test_uges_fixed_threshold_decisions():
    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold(16.0))
    assert _is_expert(s.next_batch()).all()  # no sigma yet: expert
    for sigma, expert in [(3.0, False), (15.99, False), (16.0, True), (40.0, True), (0.0, False)]:
        s.observe(sigma)
        idx = s.next_batch()
        assert _is_expert(idx).all() == expert and _is_expert(idx).any() == expert
    assert s.expert_share == pytest.approx(3 / 6)


def test_uges_auto_threshold_follows_running_mean():
    s = UgesSampler(SOA, EXPERT, 4, seed=0, threshold=Threshold(None, scale=1.0, halflife=10))
    s.observe(1.0)
    assert s.eps == pytest.approx(1.0)  # bias-corrected: the first value itself
    for _ in range(50):
        s.observe(1.0)
    assert s.eps == pytest.approx(1.0)
    s.observe(5.0)  # a spike above the running mean -> expert
    assert s.wants_expert()
    for _ in range(200):
        s.observe(5.0)
    s.observe(2.0)  # below the (now ~5) mean -> SOA
    assert not s.wants_expert()
    # the threshold is scale-free: multiplying every sigma by 1000 gives the same decisions
    a = UgesSampler(SOA, EXPERT, 4, seed=0, threshold=Threshold.parse("auto"))
    b = UgesSampler(SOA, EXPERT, 4, seed=0, threshold=Threshold.parse("auto"))
    sig = np.random.default_rng(1).lognormal(size=300)
    da, db = [], []
    for x in sig:
        a.observe(x)
        b.observe(1000 * x)
        da.append(a.wants_expert())
        db.append(b.wants_expert())
    assert da == db and 0 < sum(da) < len(da)


def test_naive_is_uniform_over_both_pools():
    s = make_sampler("naive", SOA, EXPERT, 256, seed=0)
    share = np.mean([_is_expert(s.next_batch()).mean() for _ in range(200)])
    assert share == pytest.approx(20 / 120, abs=0.01)
    assert s.expert_share == pytest.approx(share)


def test_ratio_and_single_pool_samplers():
    r = make_sampler("ratio", SOA, EXPERT, 32, seed=0, expert_ratio=0.25)
    assert _is_expert(r.next_batch()).sum() == 8
    assert not _is_expert(make_sampler("soa-only", SOA, EXPERT, 32, seed=0).next_batch()).any()
    assert _is_expert(make_sampler("expert-only", SOA, EXPERT, 32, seed=0).next_batch()).all()


@pytest.mark.parametrize("name", SAMPLERS)
def test_determinism_and_state_round_trip(name):
    def drive(s, n, start=0):
        out = []
        for i in range(start, start + n):
            out.append(s.next_batch())
            s.observe(float(np.sin(i) + 1.5))
        return out

    a = make_sampler(name, SOA, EXPERT, 16, seed=3)
    b = make_sampler(name, SOA, EXPERT, 16, seed=3)
    full = drive(a, 20)
    first = drive(b, 10)
    state = b.state_dict()
    c = make_sampler(name, SOA, EXPERT, 16, seed=99)  # a different seed is overwritten by the state
    c.load_state_dict(state)
    rest = drive(c, 10, start=10)
    for x, y in zip(full, first + rest):
        np.testing.assert_array_equal(x, y)
    assert a.expert_share == pytest.approx(c.expert_share)
    other = make_sampler(name, SOA, EXPERT, 16, seed=4)
    assert not all(np.array_equal(x, y) for x, y in zip(full, drive(other, 20)))


@pytest.mark.parametrize("text", ["0", "-1", "nan", "inf", "abc", ""])
def test_bad_thresholds(text):
    with pytest.raises(UsageError):
        Threshold.parse(text)


def test_missing_pools_are_explained():
    with pytest.raises(UsageError, match="needs D_H"):
        make_sampler("uges", SOA, EXPERT[:0], 8, seed=0)
    with pytest.raises(UsageError, match="needs D_SOA"):
        make_sampler("ratio", SOA[:0], EXPERT, 8, seed=0)
    with pytest.raises(UsageError, match="unknown sampler"):
        make_sampler("greedy", SOA, EXPERT, 8, seed=0)
    assert make_sampler("naive", SOA[:0], EXPERT, 8, seed=0).next_batch().min() >= 100
