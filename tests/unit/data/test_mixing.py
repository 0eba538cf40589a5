"""Mixing by successful trajectories: the arithmetic, the seeded choice, and ``commands.mix``.

Source datasets are synthetic and tiny, written with ``write_dataset`` for the
Monolith env spec and spaces. Every observation row encodes where it came from
(``[tag, episode, step, 0...]``), so a mixed episode can be traced back to its source.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

import uges_cli.envs  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_read import open_dataset
from uges_cli.data.minari_write import write_dataset
from uges_cli.data.mixing import (
    MixSize,
    Ratio,
    mix_size,
    parse_ratio,
    select_episodes,
    shuffled_order,
    sweep_name,
)
from uges_cli.data.transitions import flatten
from uges_cli.errors import UgesError, UsageError
from uges_cli.run.run_dir import RunDir

SOA_TAG, EXPERT_TAG = 1.0, 2.0


# --------------------------------------------------------------------------- helpers


def make_episode(tag: float, i: int, length: int, success: bool, source: str) -> Episode:
    """An episode whose rows say where they come from: obs[t] = [tag, i, t, 0, 0, 0, 0]."""
    obs = np.zeros((length + 1, 7), dtype=np.float32)
    obs[:, 0], obs[:, 1], obs[:, 2] = tag, i, np.arange(length + 1)
    rewards = np.zeros(length)
    rewards[-1] = float(success)
    term = np.zeros(length, dtype=bool)
    term[-1] = success
    return Episode(obs, (np.arange(length) + i) % 4, rewards + 0.01 * i, term, ~term & (np.arange(length) == length - 1),
                   source=source, success=success, seed=int(1000 * tag) + i)


def write_source(dest: Path, tag: float, success: list[bool], source: str, spaces, env_spec=None,
                 ref: tuple[float, float] | None = None, lengths=None) -> Path:
    obs_space, act_space = spaces
    lengths = lengths or [2 + i % 4 for i in range(len(success))]
    eps = [make_episode(tag, i, n, ok, source) for i, (n, ok) in enumerate(zip(lengths, success))]
    write_dataset(dest, iter(eps), observation_space=obs_space, action_space=act_space,
                  env_spec=env_spec if env_spec is not None else gym.spec("uges/Monolith-v0"),
                  algorithm_name=source, description="synthetic test data",
                  ref_min_score=ref[0] if ref else None, ref_max_score=ref[1] if ref else None)
    return dest


#: 40 SOA episodes, every 4th unsuccessful: 30 successful.
SOA_SUCCESS = [i % 4 != 3 for i in range(40)]
#: 12 expert episodes, 9 successful.
EXPERT_SUCCESS = [True, False, True, True, False, True, True, True, False, True, True, True]


@pytest.fixture(scope="session")
def sources(tmp_path_factory, spaces):
    root = tmp_path_factory.mktemp("sources")
    soa = write_source(root / "soa-v0", SOA_TAG, SOA_SUCCESS, "scripted", spaces)
    expert = write_source(root / "human-v0", EXPERT_TAG, EXPERT_SUCCESS, "human", spaces, ref=(0.18, 1.0))
    return soa, expert


def run_mix(tmp_path, soa, expert, **kw):
    run = RunDir(tmp_path / "run")
    return run, mix(MixConfig(soa=str(soa), expert=str(expert), **kw), run)


def snapshot(run: RunDir):
    """What a run directory holds: its files (so a refusal can be checked to have written nothing)."""
    return sorted(str(p.relative_to(run.path)) for p in run.path.rglob("*")) if run.path.exists() else []


# --------------------------------------------------------------------------- ratios and sizes


@pytest.mark.parametrize("text,soa,expert", [("5:1", 5, 1), ("10:2", 5, 1), (" 3 : 2 ", 3, 2), ("4:6", 2, 3), ("1:1", 1, 1)])
def test_parse_ratio_reduces(text, soa, expert):
    r = parse_ratio(text)
    assert (r.soa, r.expert) == (soa, expert)
    assert r.text == text.replace(" ", "")


@pytest.mark.parametrize("text", ["5:0", "0:1", "-1:5", "5", "a:b", "1.5:1", "", "1:2:3", "5:-1", ":1"])
def test_parse_ratio_rejects(text):
    with pytest.raises(UsageError) as exc:
        parse_ratio(text)
    assert exc.value.exit_code == 2
    assert "\n" not in str(exc.value) and repr(text) in str(exc.value)


@pytest.mark.parametrize(
    "ratio,soa,expert,want",
    [("5:1", 30, 9, (30, 6)), ("5:1", 12, 9, (10, 2)), ("2:1", 30, 9, (18, 9)), ("1:1", 30, 9, (9, 9)),
     ("3:2", 30, 9, (12, 8)), ("3:2", 7, 100, (6, 4)), ("10:2", 30, 9, (30, 6))],
)
def test_largest_mix(ratio, soa, expert, want):
    size = mix_size(parse_ratio(ratio), soa, expert)
    assert (size.soa, size.expert) == want


@pytest.mark.parametrize(
    "ratio,kw,want",
    [("5:1", {"expert_trajectories": 2}, (10, 2)), ("5:1", {"soa_trajectories": 25}, (25, 5)),
     ("2:1", {"expert_trajectories": 4}, (8, 4)), ("1:1", {"soa_trajectories": 7}, (7, 7)),
     ("3:2", {"expert_trajectories": 6}, (9, 6)), ("3:2", {"soa_trajectories": 6}, (6, 4))],
)
def test_fixed_size(ratio, kw, want):
    size = mix_size(parse_ratio(ratio), 30, 9, **kw)
    assert (size.soa, size.expert) == want


@pytest.mark.parametrize("ratio,kw", [("3:2", {"expert_trajectories": 3}), ("2:1", {"soa_trajectories": 5}),
                                      ("5:2", {"expert_trajectories": 1})])
def test_fixed_size_not_whole(ratio, kw):
    with pytest.raises(UsageError, match="use a multiple of"):
        mix_size(parse_ratio(ratio), 100, 100, **kw)


def test_too_few_successful_says_how_many():
    with pytest.raises(UgesError, match="has 30 successful trajectories, the mix needs 35"):
        mix_size(parse_ratio("5:1"), 30, 9, expert_trajectories=7, soa_name="soa-v0", expert_name="h")
    with pytest.raises(UgesError, match="has 9 successful trajectories, the mix needs 10"):
        mix_size(parse_ratio("1:1"), 30, 9, soa_trajectories=10)
    with pytest.raises(UgesError, match=r"need at least 5 in soa \(has 4\)"):
        mix_size(parse_ratio("5:1"), 4, 9)


def test_ratio_value_and_text():
    assert Ratio(5, 1, "10:2").value == 5.0
    assert MixSize(10, 4).ratio_value == 2.5 and MixSize(10, 4).ratio_text == "10:4"


# --------------------------------------------------------------------------- selection


def test_select_counts_and_only_successful():
    flags = np.array(SOA_SUCCESS)
    for n in (1, 5, 17, 30):
        sel = select_episodes(flags, n, seed=0, role="soa")
        assert len(sel) == sel.successful == n and sel.unsuccessful == 0
        assert flags[sel.indices].all()
        assert np.all(np.diff(sel.indices) > 0)  # increasing: the write order


def test_select_is_seeded():
    flags = np.array(SOA_SUCCESS)
    a = select_episodes(flags, 10, seed=3, role="soa").indices
    assert np.array_equal(a, select_episodes(flags, 10, seed=3, role="soa").indices)
    assert not np.array_equal(a, select_episodes(flags, 10, seed=4, role="soa").indices)
    assert not np.array_equal(a, select_episodes(flags, 10, seed=3, role="expert").indices)


def test_select_nested_across_sizes():
    flags = np.array(SOA_SUCCESS)
    small = set(select_episodes(flags, 5, seed=1, role="soa").indices)
    large = set(select_episodes(flags, 20, seed=1, role="soa").indices)
    assert small < large


def test_include_unsuccessful_keeps_the_failures_met_on_the_way():
    flags = np.array(EXPERT_SUCCESS)
    for n in range(1, 10):
        plain = select_episodes(flags, n, seed=0, role="expert")
        wide = select_episodes(flags, n, seed=0, role="expert", include_unsuccessful=True)
        # the same successful episodes either way
        assert np.array_equal(wide.indices[flags[wide.indices]], plain.indices)
        # the unsuccessful ones are exactly those before the n-th success along the seeded order
        order = shuffled_order(len(flags), 0, "expert")
        stop = np.flatnonzero(flags[order])[n - 1] + 1
        expected_fail = sorted(int(i) for i in order[:stop] if not flags[i])
        assert sorted(wide.indices[~flags[wide.indices]].tolist()) == expected_fail
        assert wide.unsuccessful == len(expected_fail) and wide.successful == n


def test_select_more_than_available():
    with pytest.raises(UgesError, match="has 9 successful"):
        select_episodes(np.array(EXPERT_SUCCESS), 10, seed=0, role="expert")


def test_sweep_name():
    assert sweep_name("mix", 10) == "mix-e10"
    assert sweep_name("mix-v2", 10) == "mix-e10-v2"


# --------------------------------------------------------------------------- the command


def test_mix_largest_counts_and_composition(tmp_path, sources):
    soa, expert = sources
    run, (res,) = run_mix(tmp_path, soa, expert, ratio="5:1")
    assert res.path == run.dataset_path("mix")
    c = res.composition
    assert (c["sources"]["soa"]["successful"], c["sources"]["expert"]["successful"]) == (30, 6)
    assert c["ratio_requested"] == "5:1" and c["ratio_achieved"] == 5.0 and c["ratio_achieved_counts"] == "30:6"
    assert c["seed"] == 0 and c["include_unsuccessful"] is False
    assert res.stats.episodes == 36 and res.stats.successful == 36
    ds = open_dataset(res.path)
    meta = ds.metadata
    assert meta["algorithm_name"] == "mix"
    assert ds.env_id == "uges/Monolith-v0"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (0.18, 1.0)  # the expert source's
    stored = ds.uges["composition"]
    for role, src in (("soa", soa), ("expert", expert)):
        assert stored["sources"][role]["content_hash"] == open_dataset(src).content_hash
        assert stored["sources"][role]["dataset_id"] == src.name
        assert stored["sources"][role]["role"] == role
    assert stored["sources"]["soa"]["steps"] + stored["sources"]["expert"]["steps"] == ds.total_steps
    entry = run.manifest()["entries"][-1]
    assert entry["command"] == "mix" and entry["outputs"]["content_hash"] == res.content_hash
    assert entry["inputs"]["expert"]["content_hash"] == open_dataset(expert).content_hash
    assert len(entry["selected"]["soa"]) == 30 and len(entry["selected"]["expert"]) == 6


@pytest.mark.parametrize(
    "kw,want",
    [({"ratio": "2:1"}, (18, 9)), ({"ratio": "1:1"}, (9, 9)), ({"ratio": "3:2"}, (12, 8)),
     ({"ratio": "5:1", "expert_trajectories": [2]}, (10, 2)), ({"ratio": "3:2", "soa_trajectories": 6}, (6, 4)),
     ({"soa_trajectories": 10, "expert_trajectories": [4]}, (10, 4))],
)
def test_mix_counts(tmp_path, sources, kw, want):
    _, (res,) = run_mix(tmp_path, *sources, **kw)
    roles = [ep.extra["role"] for ep in open_dataset(res.path).iter_episodes()]
    assert (roles.count("soa"), roles.count("expert")) == want
    assert roles == sorted(roles, key=["soa", "expert"].index)  # SOA first, then expert


def test_labels_roles_and_content_survive_the_round_trip(tmp_path, sources):
    import minari

    soa, expert = sources
    _, (res,) = run_mix(tmp_path, soa, expert, ratio="2:1", seed=7)
    ds = open_dataset(res.path)
    mixed = list(ds.iter_episodes())
    originals = {"soa": list(open_dataset(soa).iter_episodes()), "expert": list(open_dataset(expert).iter_episodes())}
    origin_ids = {"soa": soa.name, "expert": expert.name}
    last = {"soa": -1, "expert": -1}
    for ep in mixed:
        role, i = ep.extra["role"], ep.extra["origin_episode"]
        assert ep.extra["origin"] == origin_ids[role]
        assert i > last[role]  # increasing original index within each side
        last[role] = i
        src = originals[role][i]
        assert ep.source == ("scripted" if role == "soa" else "human") == src.source
        assert ep.success and ep.seed == src.seed
        for name in ("observations", "actions", "rewards", "terminations", "truncations"):
            assert np.array_equal(getattr(ep, name), getattr(src, name)), name
        assert ep.observations[0, 0] == (SOA_TAG if role == "soa" else EXPERT_TAG) and ep.observations[0, 1] == i
    # Minari's own reader sees the same dataset
    mds = minari.MinariDataset(res.path / "data")
    assert mds.total_episodes == len(mixed) and mds.total_steps == sum(e.length for e in mixed)
    assert mds.spec.env_spec.id == "uges/Monolith-v0"
    for ours, theirs in zip(mixed, mds.iterate_episodes()):
        assert np.array_equal(ours.observations, theirs.observations)
        assert np.array_equal(ours.actions, theirs.actions)
        assert np.array_equal(ours.rewards, theirs.rewards)
        assert np.array_equal(ours.terminations, theirs.terminations)
        assert np.array_equal(ours.truncations, theirs.truncations)


def test_same_seed_same_mix_other_seed_other_mix(tmp_path, sources):
    a = run_mix(tmp_path / "a", *sources, ratio="5:1", expert_trajectories=[3])[1][0]
    b = run_mix(tmp_path / "b", *sources, ratio="5:1", expert_trajectories=[3])[1][0]
    c = run_mix(tmp_path / "c", *sources, ratio="5:1", expert_trajectories=[3], seed=1)[1][0]
    assert a.content_hash == b.content_hash
    assert a.content_hash != c.content_hash


def test_include_unsuccessful(tmp_path, sources):
    soa, expert = sources
    _, (res,) = run_mix(tmp_path, soa, expert, ratio="5:1", expert_trajectories=[3], include_unsuccessful=True)
    want = {role: select_episodes(np.array(flags), n, seed=0, role=role, include_unsuccessful=True)
            for role, flags, n in (("soa", SOA_SUCCESS, 15), ("expert", EXPERT_SUCCESS, 3))}
    eps = list(open_dataset(res.path).iter_episodes())
    for role in ("soa", "expert"):
        mine = [e for e in eps if e.extra["role"] == role]
        c = res.composition["sources"][role]
        assert [e.extra["origin_episode"] for e in mine] == want[role].indices.tolist()
        assert c["successful"] == sum(e.success for e in mine) == want[role].successful
        assert c["unsuccessful"] == sum(not e.success for e in mine) == want[role].unsuccessful
        assert c["trajectories"] == len(mine)
    assert res.composition["ratio_achieved"] == 5.0  # counted in successful trajectories only
    assert res.composition["sources"]["soa"]["unsuccessful"] > 0  # the seed-0 walk does meet failures


def test_sweep_writes_one_dataset_per_expert_size(tmp_path, sources):
    run, results = run_mix(tmp_path, *sources, ratio="2:1", expert_trajectories=[1, 2, 3], name="sw")
    assert [r.path.name for r in results] == ["sw-e1-v0", "sw-e2-v0", "sw-e3-v0"]
    assert [(r.composition["sources"]["soa"]["successful"], r.composition["sources"]["expert"]["successful"])
            for r in results] == [(2, 1), (4, 2), (6, 3)]
    chosen = [set(e["selected"]["expert"]) for e in run.manifest()["entries"]]
    assert chosen[0] < chosen[1] < chosen[2]  # nested: each sweep step adds expert data


def test_fixed_soa_with_expert_sweep(tmp_path, sources):
    _, results = run_mix(tmp_path, *sources, soa_trajectories=10, expert_trajectories=[2, 4])
    assert [r.composition["ratio_achieved_counts"] for r in results] == ["10:2", "10:4"]
    assert [r.composition["ratio_requested"] for r in results] == ["10:2", "10:4"]


def test_mix_flattens_into_exactly_the_source_transitions(tmp_path, spaces):
    """A mix of a 3-episode and a 1-episode dataset, flattened: every row, every boundary."""
    soa = write_source(tmp_path / "s-v0", SOA_TAG, [True, True, True], "soa", spaces, lengths=[3, 1, 4])
    expert = write_source(tmp_path / "h-v0", EXPERT_TAG, [True], "human", spaces, lengths=[2])
    _, (res,) = run_mix(tmp_path, soa, expert, ratio="3:1")
    mixed = list(open_dataset(res.path).iter_episodes())
    tr = flatten(mixed)
    sources_in_order = list(open_dataset(soa).iter_episodes()) + list(open_dataset(expert).iter_episodes())
    assert len(tr) == 3 + 1 + 4 + 2
    row = 0
    for k, ep in enumerate(sources_in_order):
        for t in range(ep.length):
            assert np.array_equal(tr.obs[row], ep.observations[t])
            assert np.array_equal(tr.next_obs[row], ep.observations[t + 1])  # never the next episode's first
            assert tr.actions[row] == ep.actions[t]
            assert tr.rewards[row] == np.float32(ep.rewards[t])
            last = t == ep.length - 1
            assert tr.terminated[row] == float(last)  # all four end in success
            assert tr.truncated[row] == 0.0
            assert tr.episode[row] == k
            assert tr.source_names[tr.source[row]] == ("soa" if k < 3 else "human")
            row += 1
    assert tr.source_mask("human").sum() == 2 and tr.source_mask("soa").sum() == 8
    # and with an unsuccessful (truncated) episode at a boundary
    soa2 = write_source(tmp_path / "s2-v0", SOA_TAG, [True, False, True], "soa", spaces, lengths=[3, 2, 4])
    # a seed whose walk meets the failed episode before the second success
    seed = next(s for s in range(100)
                if select_episodes([True, False, True], 2, seed=s, role="soa", include_unsuccessful=True).unsuccessful)
    _, (res2,) = run_mix(tmp_path / "inc", soa2, expert, ratio="2:1", include_unsuccessful=True, seed=seed)
    assert res2.composition["sources"]["soa"]["unsuccessful"] == 1
    tr2 = flatten(open_dataset(res2.path).iter_episodes())
    assert len(tr2) == 3 + 2 + 4 + 2
    assert tr2.truncated.tolist() == [0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]
    assert tr2.terminated.tolist() == [0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 1]
    assert np.array_equal(tr2.next_obs[4], [SOA_TAG, 1, 2, 0, 0, 0, 0])  # the failed episode's own last obs


# --------------------------------------------------------------------------- refusals write nothing


def _empty_dataset(dest: Path, spaces) -> Path:
    from minari.dataset.minari_storage import MinariStorage

    dest.mkdir()
    storage = MinariStorage.new(dest / "data", observation_space=spaces[0], action_space=spaces[1],
                                env_spec=gym.spec("uges/Monolith-v0"))
    storage.update_metadata({"dataset_id": dest.name, "algorithm_name": "x"})
    with h5py.File(dest / "data" / "main_data.hdf5", "w"):  # Minari writes the file with the first episode
        pass
    return dest


def test_refusals_write_nothing(tmp_path, sources, spaces):
    soa, expert = sources
    box8 = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)
    cases = []
    # different env id, same spaces
    cp = write_source(tmp_path / "cartpole-v0", 3.0, [True] * 3, "human", spaces, env_spec=gym.spec("CartPole-v1"))
    cases.append(({"expert": str(cp)}, UgesError, "different envs"))
    # same env, different observation space
    obs8 = tmp_path / "obs8-v0"
    eps = [Episode(np.zeros((3, 8), np.float32), np.zeros(2, np.int64), np.zeros(2), np.array([0, 1], bool),
                   np.zeros(2, bool), "human", True)]
    write_dataset(obs8, eps, observation_space=box8, action_space=spaces[1], env_spec=gym.spec("uges/Monolith-v0"),
                  algorithm_name="human", description="x")
    cases.append(({"expert": str(obs8)}, UgesError, "different observation spaces"))
    # same env, different action space
    act5 = write_source(tmp_path / "act5-v0", 3.0, [True] * 3, "human", (spaces[0], gym.spaces.Discrete(5)))
    cases.append(({"expert": str(act5)}, UgesError, "different action spaces"))
    # empty source, source without successes
    empty = _empty_dataset(tmp_path / "empty-v0", spaces)
    cases.append(({"soa": str(empty)}, UgesError, "is empty"))
    fails = write_source(tmp_path / "fails-v0", 3.0, [False] * 4, "human", spaces)
    cases.append(({"expert": str(fails)}, UgesError, r"no successful trajectories \(4 episodes\)"))
    # too few
    cases.append(({"expert_trajectories": [10]}, UgesError, "has 9 successful trajectories, the mix needs 10"))
    cases.append(({"soa_trajectories": 35, "ratio": "1:1"}, UgesError, "has 30 successful trajectories"))
    cases.append(({"expert_trajectories": [2, 20]}, UgesError, "has 9 successful"))  # a sweep checks every size
    # options
    cases.append(({"ratio": "5:0"}, UsageError, "both sides must be at least 1"))
    cases.append(({"ratio": "3:2", "expert_trajectories": [3]}, UsageError, "multiple of 2"))
    cases.append(({"expert_trajectories": [2, 2]}, UsageError, "repeated"))
    cases.append(({"seed": -1}, UsageError, "seed"))
    cases.append(({"name": "bad name"}, UsageError, "invalid dataset name"))
    cases.append(({"expert": str(soa)}, UsageError, "same dataset"))
    cases.append(({"soa": str(tmp_path / "nope")}, UgesError, "no dataset"))
    run = RunDir(tmp_path / "run")
    for overrides, exc_type, pattern in cases:
        kw = {"soa": str(soa), "expert": str(expert), **overrides}
        with pytest.raises(exc_type, match=pattern) as exc:
            mix(MixConfig(**kw), run)
        assert "\n" not in str(exc.value)
        assert snapshot(run) == [], overrides


def test_existing_output_refused_unless_force(tmp_path, sources):
    run, (first,) = run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[1])
    before = snapshot(run)
    with pytest.raises(UgesError, match="already exists"):
        run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[2])
    assert snapshot(run) == before and open_dataset(first.path).total_episodes == 6
    # a sweep checks all its outputs first: a different sw-e2 exists, so sw-e1 is not written either
    run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[2], name="sw-e2", seed=7)
    before = snapshot(run)
    with pytest.raises(UgesError, match="sw-e2-v0 already exists"):
        run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[1, 2], name="sw")
    assert snapshot(run) == before
    _, (again,) = run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[2], force=True)
    assert open_dataset(again.path).total_episodes == 12


def test_a_rerun_keeps_outputs_that_are_exactly_this_mix(tmp_path, sources):
    # A sweep killed after its first output: the rerun keeps that one as it is and writes the rest.
    run, (e1,) = run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[1], name="sw-e1")
    before = (e1.path / "data" / "main_data.hdf5").read_bytes()
    _, results = run_mix(tmp_path, *sources, ratio="5:1", expert_trajectories=[1, 2], name="sw")
    assert [r.path.name for r in results] == ["sw-e1-v0", "sw-e2-v0"]
    assert (e1.path / "data" / "main_data.hdf5").read_bytes() == before
    assert results[0].content_hash == e1.content_hash
