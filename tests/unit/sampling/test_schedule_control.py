"""The schedule control: a UGES run's count of expert batches, placed front-loaded or on a decaying density."""

import json

import numpy as np
import pytest

from uges_cli.errors import UsageError
from uges_cli.sampling import make_sampler
from uges_cli.sampling.schedules import decaying_steps, expert_steps, linear_inclusion

SOA = np.arange(0, 100)
EXPERT = np.arange(100, 120)


def _flags(s, steps):
    batches = [s.next_batch() for _ in range(steps)]
    assert all((b >= 100).all() or (b < 100).all() for b in batches)  # whole batches
    return np.array([(b >= 100).all() for b in batches])


def test_front_loaded_takes_exactly_the_first_n_steps():
    s = make_sampler("schedule", SOA, EXPERT, 8, seed=3, total_steps=500, n_expert_batches=120,
                     schedule="front-loaded")
    flags = _flags(s, 500)
    assert flags[:120].all() and not flags[120:].any()
    assert s.expert_share == pytest.approx(120 / 500)


def test_decaying_places_exactly_n_with_a_linearly_falling_density():
    T, n = 4000, 800
    flags = _flags(make_sampler("schedule", SOA, EXPERT, 8, seed=1, total_steps=T, n_expert_batches=n), T)
    assert flags.sum() == n
    quarters = flags.reshape(4, -1).sum(axis=1) / n
    # the mass of the density (T - t) over each quarter: 7/16, 5/16, 3/16, 1/16
    np.testing.assert_allclose(quarters, [7 / 16, 5 / 16, 3 / 16, 1 / 16], atol=0.005)
    assert not flags[-40:].any()  # density near zero at the end
    # systematic sampling: as even as the density allows, one batch per unit of its mass
    p = linear_inclusion(n, T)
    cum = np.cumsum(p)
    mass = np.diff(cum[np.flatnonzero(flags)])  # density mass between consecutive expert steps
    assert (np.abs(mass - 1.0) <= p.max() + 1e-9).all()


@pytest.mark.parametrize("n, T", [(0, 10), (1, 1), (10, 10), (7, 10), (501, 1000), (999, 1000), (3, 1000), (1, 50)])
def test_every_placement_has_exactly_n_steps(n, T):
    for kind in ("random", "front-loaded", "decaying"):
        for seed in range(5):
            assert expert_steps(kind, seed, n, T).sum() == n, (kind, seed)


def test_linear_inclusion_is_a_capped_decreasing_density_of_mass_n():
    for n, T in [(10, 1000), (600, 1000), (999, 1000)]:
        p = linear_inclusion(n, T)
        assert p.sum() == pytest.approx(n) and p.max() <= 1.0 + 1e-12 and (np.diff(p) <= 1e-12).all()
    assert (linear_inclusion(600, 1000)[:100] == 1.0).all()  # more than T/2: the start saturates


def test_decaying_depends_on_the_seed_only_through_its_offset():
    a, b = decaying_steps(0, 50, 1000), decaying_steps(1, 50, 1000)
    np.testing.assert_array_equal(a, decaying_steps(0, 50, 1000))  # deterministic
    assert not np.array_equal(a, b)
    assert np.abs(np.flatnonzero(a) - np.flatnonzero(b)).max() <= 1000 / 50 * 2  # the same density, shifted


@pytest.mark.parametrize("schedule", ["front-loaded", "decaying"])
def test_schedule_resumes_to_the_same_batches(schedule):
    def make(seed):
        return make_sampler("schedule", SOA, EXPERT, 8, seed, total_steps=60, n_expert_batches=20, schedule=schedule)

    whole, first = make(3), make(3)
    a = [whole.next_batch() for _ in range(60)]
    b = [first.next_batch() for _ in range(25)]
    other = make_sampler("schedule", SOA, EXPERT, 8, 9, total_steps=60, n_expert_batches=5,
                         schedule="front-loaded" if schedule == "decaying" else "decaying")
    other.load_state_dict(json.loads(json.dumps(first.state_dict())))  # seed, count and kind all restored
    b += [other.next_batch() for _ in range(35)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert other.kind == schedule


def test_an_old_shuffled_checkpoint_still_loads():
    s = make_sampler("shuffled", SOA, EXPERT, 8, 0, total_steps=40, n_expert_batches=9)
    state = s.state_dict()
    state.pop("schedule_kind")  # written before the schedule control existed
    t = make_sampler("shuffled", SOA, EXPERT, 8, 0, total_steps=40, n_expert_batches=9)
    t.load_state_dict(state)
    np.testing.assert_array_equal(s.schedule, t.schedule)


def test_bad_schedules_are_refused():
    with pytest.raises(UsageError, match="--schedule must be one of front-loaded, decaying"):
        make_sampler("schedule", SOA, EXPERT, 8, 0, total_steps=10, n_expert_batches=2, schedule="random")
    with pytest.raises(UsageError, match="UGES run to match"):
        make_sampler("schedule", SOA, EXPERT, 8, 0)
    with pytest.raises(UsageError, match="0..10 expert batches"):
        make_sampler("schedule", SOA, EXPERT, 8, 0, total_steps=10, n_expert_batches=11)


def test_build_sampler_reads_the_matched_count(tmp_path):
    from types import SimpleNamespace

    from uges_cli.sampling.decisions import DecisionLog
    from uges_cli.sampling.setup import build_sampler, matched_target, matched_values

    uges_dir = tmp_path / "mix-uges-s0"
    uges_dir.mkdir()
    log = DecisionLog(uges_dir / "decisions.npz", "uges")
    for t in range(1, 101):
        log.append(t, float(t % 4 == 0), 0.1, 0.2)  # 25 expert batches of 100
    log.save()
    cfg = SimpleNamespace(sampler="schedule", schedule="front-loaded", match="uges", seed=0, batch_size=8, steps=100,
                          n_critics=5, threshold="detrended", threshold_scale=1.0, expert_ratio=0.5)
    s = build_sampler(cfg, SOA, EXPERT, run_dir_of={"uges": uges_dir}.get)
    assert s.schedule[:25].all() and s.schedule.sum() == 25
    assert matched_target(cfg) == "uges"
    assert matched_values(cfg, {"uges": uges_dir}.get) == {"matched_expert_batches": 25}
    cfg.steps = 200  # a longer run: the same share of its steps
    assert build_sampler(cfg, SOA, EXPERT, run_dir_of={"uges": uges_dir}.get).schedule.sum() == 50
