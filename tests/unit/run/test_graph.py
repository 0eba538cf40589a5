"""Recipes with matched controls and per-seed mixes: which cells train on what, and in which order."""

from types import SimpleNamespace

import pytest

from uges_cli.errors import UsageError
from uges_cli.run.graph import TaskGraph, matched_run, waves
from uges_cli.run.recipes import loads_recipe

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


def test_the_schedule_control_waits_for_its_uges_run_and_failures_removed_for_nothing():
    recipe = RECIPE.replace('["ratio", "uges", "shuffled", "naive"]', '["schedule", "failures-removed", "uges"]')
    cfgs = loads_recipe(recipe + 'schedule = "front-loaded"\n', "r.toml").train_configs()
    first, second = waves(cfgs)
    assert {cfgs[i].sampler for i in first} == {"uges", "failures-removed"}
    assert {cfgs[i].sampler for i in second} == {"schedule"}
    for i in second:
        c = cfgs[i]
        assert c.schedule == "front-loaded"
        assert matched_run(c) == c.run_name(c.dataset).replace("-schedule-", "-uges-")
    with pytest.raises(UsageError, match="add 'uges' to train.samplers"):
        loads_recipe(recipe.replace(', "uges"', ""), "r.toml")


def test_a_control_without_its_run_is_refused():
    with pytest.raises(UsageError, match="add 'uges' to train.samplers"):
        loads_recipe(RECIPE.replace('"uges", ', ""), "r.toml")
    loads_recipe(RECIPE.replace('"uges", ', "").replace('"shuffled", ', "").replace('"match:uges"', "0.3"), "r.toml")


def _graph(cfgs, in_order=False):
    tasks = [SimpleNamespace(index=i, config=c, name=c.run_name(c.dataset)) for i, c in enumerate(cfgs)]
    index = {t.name: t.index for t in tasks}
    deps = {t.index: [index[matched_run(t.config)]] for t in tasks if matched_run(t.config)}
    cost = {t.index: float(t.config.steps) for t in tasks}
    graph = TaskGraph(tasks, deps, cost, lambda t, failed: SimpleNamespace(ok=False, why=f"{failed} did not finish"),
                      in_order=in_order)
    return tasks, graph


def test_a_control_of_a_failed_run_is_not_started():
    cfgs = loads_recipe(RECIPE, "r.toml").train_configs()
    tasks, graph = _graph(cfgs)
    started = []
    while (t := graph.next_ready()) is not None:
        started.append(t.index)
        graph.finish(t.index, SimpleNamespace(ok=not (t.config.sampler == "uges" and t.config.seed == 1)))
    assert graph.done
    blocked = [t for t in tasks if hasattr(graph.outcomes[t.index], "why")]
    assert {(t.config.sampler, t.config.seed) for t in blocked} == {("ratio", 1), ("shuffled", 1)}
    assert all(t.index not in started for t in blocked) and len(started) == len(tasks) - len(blocked)
    assert "uges-s1 did not finish" in graph.outcomes[blocked[0].index].why


def test_controls_start_as_soon_as_their_run_is_done_and_runs_with_controls_go_first():
    cfgs = loads_recipe(RECIPE, "r.toml").train_configs()
    tasks, graph = _graph(cfgs)
    first, second = graph.next_ready(), graph.next_ready()
    # The runs that controls wait for are the longest chains: both workers start on one.
    assert first.config.sampler == second.config.sampler == "uges"
    graph.finish(first.index, SimpleNamespace(ok=True))
    third = graph.next_ready()
    assert third.config.sampler == "uges"  # still the longer chain, before any control or naive run
    ready_after = {(t.config.sampler, t.config.seed, t.config.dataset) for t in iter(graph.next_ready, None)}
    me = (first.config.seed, first.config.dataset)
    assert ("ratio",) + me in ready_after and ("shuffled",) + me in ready_after  # no wave barrier
    assert not any(s in ("ratio", "shuffled") and (seed, ds) != me for s, seed, ds in ready_after)


def test_in_order_hands_out_the_lowest_ready_index():
    cfgs = loads_recipe(RECIPE, "r.toml").train_configs()
    _, graph = _graph(cfgs, in_order=True)
    order = []
    while (t := graph.next_ready()) is not None:
        order.append(t.index)
        graph.finish(t.index, SimpleNamespace(ok=True))
    # 0 and 4 (ratio, shuffled of seed 0, e1) read 2 (its uges run): each as soon as that is done.
    assert order == [2, 0, 3, 1, 4, 5, 6, 7, 10, 8, 11, 9, 12, 13, 14, 15]


def test_a_fatal_failure_stops_handing_out_and_blocks_nothing():
    tasks = [SimpleNamespace(index=i, name=n) for i, n in enumerate(["data", "cell", "other"])]
    graph = TaskGraph(tasks, {1: [0]}, {1: 10.0, 2: 5.0}, lambda t, f: pytest.fail("blocked"), fatal=[0])
    data, other = graph.next_ready(), graph.next_ready()
    assert (data.name, other.name) == ("data", "other")  # the longer chain first
    graph.finish(0, SimpleNamespace(ok=False))
    assert graph.stopped and graph.next_ready() is None and not graph.done  # "other" still runs
    graph.finish(2, SimpleNamespace(ok=True))
    assert graph.done and 1 not in graph.outcomes


def test_a_task_finished_without_a_worker_is_not_handed_out_again():
    tasks = [SimpleNamespace(index=i, name=n) for i, n in enumerate(["data", "cell"])]
    graph = TaskGraph(tasks, {1: [0]}, {}, lambda t, f: None)
    graph.finish(0, SimpleNamespace(ok=True))  # complete on disk: the driver skips it
    graph.finish(1, SimpleNamespace(ok=True))
    assert graph.next_ready() is None and graph.done


def _outcome(index, ok=True):
    from uges_cli.run.tasks import CellOutcome

    return CellOutcome(index, None if ok else "failed")


def _grouped_graph(keys, size, slots, deps=None, limit=None):
    from dataclasses import dataclass

    from uges_cli.run.graph import Grouping

    tasks = [SimpleNamespace(index=i, name=f"t{i}", key=k) for i, k in enumerate(keys)]

    @dataclass
    class Group:
        members: list

        @property
        def index(self):
            return self.members[0].index

    grouping = Grouping(key=lambda t: t.key, make=Group, size=size, slots=slots, limit=limit)
    return TaskGraph(tasks, deps or {}, {i: 10.0 - i for i in range(len(keys))}, lambda t, f: _outcome(t.index, False),
                     grouping=grouping)


def test_ready_tasks_of_one_key_come_out_together_split_over_the_slots():
    g = _grouped_graph(["a"] * 7 + ["b", None], size=3, slots=2)
    first = g.next_ready()
    # 7 of key a, 2 slots, at most 3: two rounds of 2 groups, so groups of 2, highest priority first
    assert [m.index for m in first.members] == [0, 1]
    second = g.next_ready()
    assert [m.index for m in second.members] == [2, 3]
    third = g.next_ready()
    assert [m.index for m in third.members] == [4, 5]  # 3 left over 2 slots: 2 and 1
    assert g.next_ready().index == 6
    assert g.next_ready().index == 7  # the only ready task of key b: handed out alone
    assert g.next_ready().index == 8  # no key: alone
    assert g.next_ready() is None
    g.finish(first.index, [_outcome(0), _outcome(1, ok=False)])
    assert {i: o.ok for i, o in g.outcomes.items()} == {0: True, 1: False}
    g.finish(second.index, _outcome(2, ok=False))  # one outcome for a whole group: its worker died
    assert g.outcomes[3].cell == 3 and not g.outcomes[3].ok and not g.outcomes[2].ok


def test_twenty_cells_over_two_slots_at_most_eight_come_in_four_groups_of_five():
    g = _grouped_graph(["a"] * 20, size=8, slots=2)
    sizes = []
    while (t := g.next_ready()) is not None:
        sizes.append(len(t.members) if hasattr(t, "members") else 1)
    assert sizes == [5, 5, 5, 5]


def test_a_kind_with_a_group_limit_comes_in_groups_of_at_most_that_limit():
    # 20 cells of a kind limited to 4 (CQL-SAC), 2 slots, --fuse 8: five groups of 4; the other kind keeps 8.
    g = _grouped_graph(["sac"] * 20 + ["q"] * 16, size=8, slots=2, limit=lambda t: 4 if t.key == "sac" else 99)
    sizes = {"sac": [], "q": []}
    while (t := g.next_ready()) is not None:
        sizes[t.members[0].key].append(len(t.members))
    assert sizes == {"sac": [4, 4, 4, 4, 4], "q": [8, 8]}


def test_a_task_waits_for_what_it_reads_even_when_grouped():
    g = _grouped_graph(["a", "a", "a"], size=8, slots=1, deps={2: [0]})
    group = g.next_ready()
    assert [m.index for m in group.members] == [0, 1]
    assert g.next_ready() is None
    g.finish(group.index, [_outcome(0), _outcome(1)])
    assert g.next_ready().index == 2
