"""Samplers: decisions given sigma, determinism, state round trips, bad options."""

import json

import numpy as np
import pytest

from uges_cli.errors import UsageError
from uges_cli.sampling import SAMPLERS, Threshold, UgesSampler, Uncertainty, make_sampler, return_weights

SOA = np.arange(0, 100)
EXPERT = np.arange(100, 120)
# Extra arguments the samplers that need them get in the shared tests below.
EXTRA = {
    "shuffled": {"total_steps": 40, "n_expert_batches": 9},
    "schedule": {"total_steps": 40, "n_expert_batches": 9, "schedule": "decaying"},
    "failures-removed": {"episode_of": np.arange(120) // 10, "episode_success": [True, False] * 6},
    "return-weighted": {"probabilities": np.linspace(1.0, 2.0, 120) / np.linspace(1.0, 2.0, 120).sum()},
    "uncertainty-weighted": {"uw_refresh_every": 7},  # refreshed before and after the state round trip
}


def _probe(idx):
    """A stand-in for the learner: uncertainty as a fixed function of the indices."""
    return Uncertainty(sigma=float(np.sin(idx).mean() + 1.5), q_abs=1.0)


# and per transition (the per-transition sampler's refreshes), as the learner's probe has it
_probe.per_transition = lambda idx: (np.cos(np.asarray(idx)) + 1.5).astype(np.float32)


def _make(name, seed, batch=16):
    return make_sampler(name, SOA, EXPERT, batch, seed, **EXTRA.get(name, {}))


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
            out.append(s.next_batch(probe=_probe))
            s.observe(float(np.sin(i) + 1.5))
        return out

    a = _make(name, seed=3)
    b = _make(name, seed=3)
    full = drive(a, 40)
    first = drive(b, 20)
    state = json.loads(json.dumps(b.state_dict()))  # as the checkpoint stores it
    c = _make(name, seed=99)  # a different seed is overwritten by the state
    c.load_state_dict(state)
    rest = drive(c, 20, start=20)
    for x, y in zip(full, first + rest):
        np.testing.assert_array_equal(x, y)
    assert a.expert_share == pytest.approx(c.expert_share)
    other = _make(name, seed=4)
    assert not all(np.array_equal(x, y) for x, y in zip(full, drive(other, 40)))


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
    with pytest.raises(UsageError, match="needs D_SOA"):
        make_sampler("shuffled", SOA[:0], EXPERT, 8, seed=0, total_steps=10, n_expert_batches=2)
    with pytest.raises(UsageError, match="UGES run to match"):
        make_sampler("shuffled", SOA, EXPERT, 8, seed=0)
    with pytest.raises(UsageError, match="0..10 expert batches"):
        make_sampler("shuffled", SOA, EXPERT, 8, seed=0, total_steps=10, n_expert_batches=11)
    assert make_sampler("naive", SOA[:0], EXPERT, 8, seed=0).next_batch().min() >= 100


def test_uges_refuses_a_single_critic():
    with pytest.raises(UsageError, match="--critics 2 or more"):
        make_sampler("uges", SOA, EXPERT, 8, seed=0, n_critics=1)
    make_sampler("uges", SOA, EXPERT, 8, seed=0, n_critics=2)
    make_sampler("naive", SOA, EXPERT, 8, seed=0, n_critics=1)  # only UGES needs an ensemble


def test_ratio_with_a_fractional_share_matches_it_in_the_long_run():
    r = make_sampler("ratio", SOA, EXPERT, 32, seed=0, expert_ratio=0.23)
    counts = [_is_expert(r.next_batch()).sum() for _ in range(4000)]
    assert set(counts) == {7, 8}  # 0.23 x 32 = 7.36: 7 or 8, never far off
    assert r.expert_share == pytest.approx(0.23, abs=0.005)


def test_shuffled_timing_has_exactly_the_matched_count_at_seeded_random_steps():
    a = make_sampler("shuffled", SOA, EXPERT, 8, seed=1, total_steps=500, n_expert_batches=120)
    pools = [_is_expert(a.next_batch()) for _ in range(500)]
    flags = np.array([p.all() for p in pools])
    assert all(p.all() or not p.any() for p in pools)  # whole batches
    assert flags.sum() == 120
    b = make_sampler("shuffled", SOA, EXPERT, 8, seed=2, total_steps=500, n_expert_batches=120)
    assert not np.array_equal(a.schedule, b.schedule)
    # spread over the whole run, not bunched: each half holds a fair part
    assert 40 <= flags[:250].sum() <= 80


def test_return_weights_follow_hong_et_al():
    # three trajectories with returns 0, 1, 2 (lengths 2, 1, 1)
    episode_of = np.array([0, 0, 1, 2])
    rewards = np.array([0.0, 0.0, 1.0, 2.0])
    w = return_weights(episode_of, rewards, temperature=0.5)
    g_hat = np.array([0.0, 0.0, 0.5, 1.0])  # min-max normalised returns, per transition
    expected = np.exp((g_hat - 1) / 0.5)
    np.testing.assert_allclose(w, expected / expected.sum())
    # the reward scale does not matter, and a high temperature tends to uniform
    np.testing.assert_allclose(return_weights(episode_of, 100 * rewards, 0.5), w)
    np.testing.assert_allclose(return_weights(episode_of, rewards, 1e6), 0.25, rtol=1e-5)
    with pytest.raises(UsageError):
        return_weights(episode_of, rewards, 0.0)


def test_return_weighted_sampler_draws_by_weight_over_both_pools():
    p = np.zeros(120)
    p[100:110] = 1.0  # only half of D_H has weight
    p[:10] = 1.0  # and a tenth of D_SOA
    s = make_sampler("return-weighted", SOA, EXPERT, 256, seed=0, probabilities=p / p.sum())
    idx = np.concatenate([s.next_batch() for _ in range(20)])
    assert set(np.unique(idx)) <= set(range(10)) | set(range(100, 110))
    assert _is_expert(idx).mean() == pytest.approx(0.5, abs=0.05)
    assert s.expert_share == pytest.approx(_is_expert(idx).mean())


def test_build_sampler_matches_the_uges_run(tmp_path):
    from types import SimpleNamespace

    from uges_cli.errors import UgesError
    from uges_cli.sampling.decisions import DecisionLog
    from uges_cli.sampling.setup import build_sampler

    uges_dir = tmp_path / "mix-uges-s0"
    log = DecisionLog(uges_dir / "decisions.npz", "uges")
    uges_dir.mkdir()
    for t in range(1, 101):
        log.append(t, float(t % 5 == 0), 0.1, 0.2)  # 20 expert batches of 100
    log.save()
    cfg = SimpleNamespace(sampler="shuffled", seed=0, batch_size=8, steps=100, n_critics=5, threshold="quantile",
                          threshold_scale=1.0, expert_ratio="match:uges")
    dirs = {"uges": uges_dir}
    s = build_sampler(cfg, SOA, EXPERT, run_dir_of=dirs.get)
    assert s.schedule.sum() == 20
    cfg.sampler = "ratio"
    assert build_sampler(cfg, SOA, EXPERT, run_dir_of=dirs.get).expert_ratio == pytest.approx(0.2)
    with pytest.raises(UgesError, match="train that run first"):
        build_sampler(cfg, SOA, EXPERT, run_dir_of=lambda s: tmp_path / "none")
    cfg.sampler, cfg.n_critics = "uges", 1
    with pytest.raises(UsageError, match="--critics 2"):
        build_sampler(cfg, SOA, EXPERT)
    cfg.sampler, cfg.n_critics = "return-weighted", 5
    rw = build_sampler(cfg, SOA, EXPERT, episode_of=np.arange(120) // 10, rewards=(np.arange(120) >= 110) * 1.0)
    assert (rw.next_batch() >= 110).mean() > 0.9  # the one rewarded trajectory dominates
