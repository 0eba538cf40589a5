"""The per-transition sampler: weights from the spread at the policy's action, the expert floor, resume."""

import json

import numpy as np
import pytest

from uges_cli.errors import UgesError, UsageError
from uges_cli.sampling import Uncertainty, make_sampler, spread_weights
from uges_cli.sampling.per_transition import floor_count

SOA = np.arange(100)
EXPERT = np.arange(100, 120)
HIGH = np.arange(20, 30)  # ten D_SOA transitions on which the fake ensemble disagrees
POOL = 120


class FakeProbe:
    """The learner's probe with sigma 3 on HIGH and 1 elsewhere; counts its per-transition calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, idx):
        return Uncertainty(sigma=1.0, q_abs=1.0)

    def per_transition(self, idx):
        self.calls += 1
        return (np.where(np.isin(idx, HIGH), 3.0, 1.0)).astype(np.float32)


def _make(seed=0, batch=32, **kw):
    kw = {"uw_refresh_every": 10, "expert_floor": 0.1, **kw}
    return make_sampler("uncertainty-weighted", SOA, EXPERT, batch, seed, n_critics=5, **kw)


def _batches(s, n, probe):
    return [s.next_batch(probe=probe) for _ in range(n)]


def test_the_uncertain_subset_is_drawn_far_more_often_after_the_first_refresh():
    s, probe = _make(), FakeProbe()
    bs = _batches(s, 1010, probe)
    before, after = np.concatenate(bs[:10]), np.concatenate(bs[10:])
    assert probe.calls == 100  # at steps 10, 20, ..., 1000: before the draws of steps 11, 21, ..., 1001
    uniform = len(HIGH) / POOL
    assert np.isin(before, HIGH).mean() < 3 * uniform  # uniform before the first refresh
    # z = 3.32 on HIGH, -0.30 elsewhere: with T = 1 HIGH holds 0.77 of the 28 weighted draws of a batch
    assert np.isin(after, HIGH).mean() == pytest.approx(0.77 * 28 / 32, abs=0.02)
    assert s.metrics()["uw_ess"] < 0.2 and s.metrics()["uw_sigma"] == pytest.approx(7 / 6, rel=1e-6)
    assert np.isfinite(s.last_signal) and s.last_signal > 2  # the draws sit well above the pool's mean spread


def test_the_floor_holds_in_every_batch():
    for floor, batch in [(0.1, 32), (0.25, 32), (0.1, 30), (0.0, 16), (1.0, 8)]:
        s = _make(batch=batch, expert_floor=floor)
        n = floor_count(floor, batch)
        assert n == int(np.ceil(floor * batch - 1e-9)) and n / batch >= floor
        for b in _batches(s, 60, FakeProbe()):
            assert len(b) == batch
            assert (b[:n] >= 100).all()  # drawn from D_H first
            assert (b >= 100).mean() >= floor
    assert floor_count(0.1, 30) == 3  # 0.1 x 30 is a whole number up to rounding: not 4


def test_a_large_temperature_is_uniform_and_a_negative_one_down_weights():
    flat = np.concatenate(_batches(_make(uw_temperature=1e4, expert_floor=0.0), 800, FakeProbe())[10:])
    assert np.isin(flat, HIGH).mean() == pytest.approx(len(HIGH) / POOL, abs=0.01)
    assert (flat >= 100).mean() == pytest.approx(20 / POOL, abs=0.01)
    low = np.concatenate(_batches(_make(uw_temperature=-1.0, expert_floor=0.0), 800, FakeProbe())[10:])
    assert np.isin(low, HIGH).mean() < 0.005  # UWAC's direction: the uncertain transitions are avoided


def test_spread_weights_are_scale_and_shift_free():
    sigma = np.array([0.5, 1.0, 1.0, 4.0], dtype=np.float32)
    z, p = spread_weights(sigma, 0.5)
    assert z.mean() == pytest.approx(0.0, abs=1e-12) and z.std() == pytest.approx(1.0)
    assert p.sum() == pytest.approx(1.0) and p[3] / p[1] == pytest.approx(np.exp((z[3] - z[1]) / 0.5))
    for other in (sigma * 1000, sigma + 7):
        np.testing.assert_allclose(spread_weights(other, 0.5)[1], p, rtol=1e-6)
    z0, p0 = spread_weights(np.ones(5, np.float32), 0.5)
    assert (z0 == 0).all() and np.allclose(p0, 0.2)  # no spread to read: uniform


def test_a_state_round_trip_mid_run_gives_the_same_batches():
    whole, first = _make(seed=4), _make(seed=4)
    a = _batches(whole, 45, FakeProbe())
    b = _batches(first, 25, FakeProbe())  # past the refreshes at 10 and 20: the state holds their spread
    state = json.loads(json.dumps(first.state_dict()))
    second = _make(seed=9)
    second.load_state_dict(state)
    later = FakeProbe()  # the same networks as the uninterrupted run's; asked at 30 and 40 only
    b += _batches(second, 20, later)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert later.calls == 2  # the refreshes at 30 and 40, not one on load
    assert second.expert_share == pytest.approx(whole.expert_share)
    with pytest.raises(UgesError, match="spread of 120 transitions"):
        make_sampler("uncertainty-weighted", SOA[:50], EXPERT, 32, 0).load_state_dict(state)


def test_the_state_keeps_the_spread_of_the_last_refresh_not_the_current_networks():
    """After a load, the weights are those of the refresh before the checkpoint, whatever the probe says now."""
    first = _make(seed=1)
    _batches(first, 15, FakeProbe())
    second = _make(seed=1)
    second.load_state_dict(json.loads(json.dumps(first.state_dict())))
    flipped = FakeProbe()
    flipped.per_transition = lambda idx: np.where(np.isin(idx, HIGH), 1.0, 3.0).astype(np.float32)
    drawn = np.concatenate(_batches(second, 5, flipped))  # steps 16-20: no refresh yet
    assert np.isin(drawn, HIGH).mean() > 0.5


def test_bad_options_and_probes_are_one_line_errors():
    for kw, message in [({"uw_temperature": 0.0}, "--uw-temperature"), ({"uw_temperature": float("nan")},
                        "--uw-temperature"), ({"expert_floor": 1.5}, "--expert-floor"),
                        ({"uw_refresh_every": 0}, "--uw-refresh-every")]:
        with pytest.raises(UsageError, match=message) as e:
            _make(**kw)
        assert "\n" not in str(e.value)
    with pytest.raises(UsageError, match="--critics 2"):
        make_sampler("uncertainty-weighted", SOA, EXPERT, 8, 0, n_critics=1)
    with pytest.raises(UsageError, match="needs D_H"):
        make_sampler("uncertainty-weighted", SOA, EXPERT[:0], 8, 0)
    s = _make(uw_refresh_every=1)
    with pytest.raises(UsageError, match="gives it no probe"):
        s.next_batch()
    s.next_batch(probe=lambda idx: Uncertainty(1.0, 1.0))  # step 0: no refresh, no spread needed
    with pytest.raises(UsageError, match="measures batches only"):
        s.next_batch(probe=lambda idx: Uncertainty(1.0, 1.0))
    diverged = FakeProbe()
    diverged.per_transition = lambda idx: np.full(len(idx), np.nan, np.float32)
    with pytest.raises(UgesError, match="not finite on 120 of 120"):
        s.next_batch(probe=diverged)
