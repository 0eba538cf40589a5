"""Recipes with matched controls and per-seed mixes: which cells train on what, and in which order."""

from types import SimpleNamespace

import pytest

from uges_cli.errors import UsageError
from uges_cli.grid_order import run_in_waves, waves
from uges_cli.recipes import loads_recipe

RECIPE = """
[collect.soa]
policy = "random"
successful = 4
[collect.expert]
policy = "human-model"
successful = 4
[mix]
soa = "soa"
expert = "expert"
expert_trajectories = [1, 2]
per_seed = true
seed = 10
[train]
samplers = ["ratio", "uges", "shuffled", "naive"]
seeds = [0, 1]
expert_ratio = "match:uges"
"""


def test_per_seed_mixes_pair_each_seed_with_its_own_draw():
    r = loads_recipe(RECIPE, "r.toml")
    mixes = {m.name: m for m in r.mix_configs()}
    assert sorted(mixes) == ["mix-s0-e1", "mix-s0-e2", "mix-s1-e1", "mix-s1-e2"]
    assert mixes["mix-s1-e2"].seed == 11 and mixes["mix-s1-e2"].expert_trajectories == [2]
    cells = [(c.dataset, c.sampler, c.seed) for c in r.train_configs()]
    assert len(cells) == 2 * 4 * 2
    assert all(ds.startswith(f"mix-s{seed}-") for ds, _, seed in cells)
    assert r.resolved()["mix"]["per_seed"] is True


def test_matched_controls_run_in_a_later_wave():
    cfgs = loads_recipe(RECIPE, "r.toml").train_configs()
    first, second = waves(cfgs)
    assert {cfgs[i].sampler for i in first} == {"uges", "naive"}
    assert {cfgs[i].sampler for i in second} == {"ratio", "shuffled"}


def test_a_control_without_its_run_is_refused():
    with pytest.raises(UsageError, match="add 'uges' to train.samplers"):
        loads_recipe(RECIPE.replace('"uges", ', ""), "r.toml")
    loads_recipe(RECIPE.replace('"uges", ', "").replace('"shuffled", ', "").replace('"match:uges"', "0.3"), "r.toml")


def test_a_control_of_a_failed_run_is_not_started():
    cfgs = loads_recipe(RECIPE, "r.toml").train_configs()
    tasks = [SimpleNamespace(index=i, config=c, name=c.run_name(c.dataset)) for i, c in enumerate(cfgs)]
    started = []

    def run_wave(wave):
        started.extend(t.index for t in wave)
        return [SimpleNamespace(ok=not (t.config.sampler == "uges" and t.config.seed == 1)) for t in wave]

    outcomes = run_in_waves(tasks, run_wave, lambda t, why: SimpleNamespace(ok=False, why=why))
    blocked = [t for t, o in zip(tasks, outcomes) if hasattr(o, "why")]
    assert {(t.config.sampler, t.config.seed) for t in blocked} == {("ratio", 1), ("shuffled", 1)}
    assert all(t.index not in started for t in blocked) and len(started) == len(tasks) - len(blocked)
    assert "did not finish" in outcomes[blocked[0].index].why
