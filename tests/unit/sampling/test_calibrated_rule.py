"""UGES's calibrated rule on synthetic uncertainty streams: its share follows the signal, the default rule's does not.

The three streams are those of issue 26: i.i.d. noise, a steadily falling signal
(a converging ensemble), and one ten times higher for its first 300 steps.
"""

import json

import numpy as np
import pytest

from uges_cli.errors import UsageError
from uges_cli.sampling import Threshold, UgesSampler, Uncertainty

SOA = np.arange(0, 1000)
EXPERT = np.arange(1000, 1200)
STEPS = 4000
K = 200  # the default --calibration-steps


def _noise(seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    return lambda idx: Uncertainty(sigma=scale * float(rng.lognormal(0.0, 0.3)), q_abs=scale * float(rng.uniform(5, 6)))


def _falling(seed=4):
    """Relative spread falling 10x over the run, batch noise on top."""
    rng = np.random.default_rng(seed)
    step = iter(range(STEPS))

    def probe(idx):
        u = 0.34 * 0.1 ** (next(step) / STEPS) * float(rng.lognormal(0.0, 0.15))
        return Uncertainty(sigma=u, q_abs=1.0 - u)

    return probe


def _high_then_low(seed=7, high_steps=300):
    rng = np.random.default_rng(seed)
    step = iter(range(STEPS))

    def probe(idx):
        k = 10.0 if next(step) < high_steps else 1.0
        return Uncertainty(sigma=k * 0.01 * float(rng.lognormal(0.0, 0.3)), q_abs=1.0)

    return probe


def _run(probe, rule="calibrated", steps=STEPS, **kw):
    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse(rule, **kw))
    batches = [s.next_batch(probe=probe) for _ in range(steps)]
    return s, np.array([b[0] >= 1000 for b in batches]), batches


def test_on_noise_both_rules_take_about_one_minus_the_quantile():
    for rule in ("calibrated", "detrended"):
        _, expert, _ = _run(_noise(), rule)
        assert 0.15 <= expert.mean() <= 0.3, rule


def test_a_falling_signal_lowers_the_calibrated_share_but_not_the_detrended_one():
    _, cal, _ = _run(_falling())
    _, det, _ = _run(_falling(), "detrended")
    first, last = slice(0, 1000), slice(2000, STEPS)
    assert cal[first].mean() > 0.03 and cal[last].mean() < 0.01  # falls with the signal
    assert cal.mean() < 0.05
    assert abs(det[first].mean() - det[last].mean()) < 0.04  # flat: a schedule, not a response
    assert 0.17 <= det.mean() <= 0.23


def test_a_signal_that_drops_tenfold_stops_the_calibrated_rule_asking_for_d_h():
    _, cal, _ = _run(_high_then_low())
    _, det, _ = _run(_high_then_low(), "detrended")
    assert 0.1 <= cal[:300].mean() <= 0.35  # calibration and the high part: about 1 - quantile
    assert cal[300:].sum() == 0  # a tenth of eps's level never exceeds it
    assert 0.17 <= det[300:].mean() <= 0.23


def _step_up(after=K):
    """The relative spread quadruples once calibration is over."""
    t = iter(range(10**6))
    return lambda idx: Uncertainty(sigma=0.5 if next(t) < after else 2.0, q_abs=9.0)


def test_the_share_can_also_rise_when_the_ensemble_grows_less_sure():
    _, expert, _ = _run(_step_up(), steps=1000)
    assert expert[K:].all()  # no budget by default: D_H every step while above eps
    _, expert, _ = _run(_step_up(), steps=1000, budget=0.5, window=100)
    assert np.convolve(expert.astype(int), np.ones(100, int), mode="valid").max() <= 50  # a given budget holds
    assert expert[K:].mean() == pytest.approx(0.5, abs=0.02)


def test_calibration_decisions_ignore_the_signal_and_eps_is_then_held():
    _, ea, _ = _run(_noise(seed=1), steps=600)
    _, eb, _ = _run(_falling(seed=2), steps=600)
    np.testing.assert_array_equal(ea[:K], eb[:K])  # drawn at the target share, the same for any signal
    assert 0.1 <= ea[:K].mean() <= 0.3
    # eps: the quantile of exactly the first K signals, unchanged after
    signals = []
    probe = _noise(seed=3)
    s = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("calibrated"))
    eps_seen = []
    for _ in range(500):
        s.next_batch(probe=lambda idx: signals.append(probe(idx)) or signals[-1])
        eps_seen.append(s.last_eps)
    u = [x.sigma / (x.sigma + x.q_abs) for x in signals[:K]]
    assert np.isnan(eps_seen[:K]).all()
    assert np.unique(eps_seen[K:]).size == 1
    assert eps_seen[-1] == pytest.approx(np.quantile(u, 0.8))
    assert s.metrics()["eps"] == pytest.approx(eps_seen[-1])


def test_calibrated_decisions_do_not_depend_on_the_reward_scale():
    _, a, ba = _run(_noise(seed=5, scale=1.0), steps=1000)
    _, b, bb = _run(_noise(seed=5, scale=100.0), steps=1000)
    np.testing.assert_array_equal(a, b)
    for x, y in zip(ba, bb):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("cut", [50, K, 700])  # during calibration, at its end, after it
def test_calibrated_rule_resumes_to_the_same_decisions(cut):
    whole = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("calibrated"))
    first = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("calibrated"))
    pa, pb = _falling(seed=6), _falling(seed=6)
    a = [whole.next_batch(probe=pa) for _ in range(1000)]
    b = [first.next_batch(probe=pb) for _ in range(cut)]
    second = UgesSampler(SOA, EXPERT, 8, seed=9, threshold=Threshold.parse("calibrated"))
    second.load_state_dict(json.loads(json.dumps(first.state_dict())))  # as the checkpoint stores it
    b += [second.next_batch(probe=pb) for _ in range(1000 - cut)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert second.calibrated_eps == whole.calibrated_eps


def test_a_fused_trainer_s_propose_gives_the_same_decisions():
    """Fused training draws the candidate with propose() and probes it itself (commands.train_loop)."""
    alone = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("calibrated"))
    fused = UgesSampler(SOA, EXPERT, 8, seed=0, threshold=Threshold.parse("calibrated"))
    pa, pb = _falling(seed=8), _falling(seed=8)
    for _ in range(600):
        x = alone.next_batch(probe=pa)
        u = pb(fused.propose())
        np.testing.assert_array_equal(x, fused.next_batch(probe=lambda _c, u=u: u))


def test_calibrated_options_are_checked_and_described():
    t = Threshold.parse("calibrated", calibration_steps=50)
    assert t.rule == "calibrated" and t.budget == 1.0 and t.calibration_steps == 50
    assert "first 50 steps" in t.describe() and "budget" not in t.describe()
    assert "budget 0.3" in Threshold.parse("calibrated", budget=0.3).describe()
    for bad in (0, -1, 1.5, True):
        with pytest.raises(UsageError, match="--calibration-steps"):
            Threshold.parse("calibrated", calibration_steps=bad)
    with pytest.raises(UsageError, match="probe"):
        UgesSampler(SOA, EXPERT, 8, seed=0, threshold=t).next_batch()
