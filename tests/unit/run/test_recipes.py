"""Recipe validation: every section against its command's config, overrides, the train matrix."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from uges_cli.errors import UsageError
from uges_cli.run.recipes import apply_overrides, demo_recipe, load_recipe, loads_recipe, parse_value

RECIPES = Path(__file__).resolve().parents[3] / "recipes"

BASE = """
[recipe]
name = "t"
reproduces = "nothing"

[env]
id = "uges/Monolith-v0"
options = { obs = "state" }

[collect.soa]
policy = "random"
episodes = 10

[collect.expert]
policy = "scripted"
successful = 3
seed = 2

[mix]
soa = "soa"
expert = "expert"
ratio = "2:1"
expert_trajectories = [1, 2, 3]

[train]
samplers = ["naive", "uges"]
seeds = [0, 1]
steps = 100
n_critics = 2
lr = 1
hidden = [16, 16]

[eval]
episodes = 2

[report]
target = 0.7
"""


def load(text=BASE, overrides=None):
    return loads_recipe(text, "t.toml", "t", overrides)


def test_a_valid_recipe_expands_the_matrix():
    r = load()
    assert r.name == "t"
    assert r.collect["soa"].env == "uges/Monolith-v0" and r.collect["soa"].env_options == {"obs": "state"}
    assert r.collect["expert"].name == "expert"
    assert [m.name for m in r.mix_configs()] == ["mix-e1", "mix-e2", "mix-e3"]
    assert [m.expert_trajectories for m in r.mix_configs()] == [[1], [2], [3]]
    cfgs = r.train_configs()
    assert len(cfgs) == 3 * 2 * 2
    assert {(c.dataset, c.sampler, c.seed) for c in cfgs} == {
        (f"mix-e{k}", s, seed) for k in (1, 2, 3) for s in ("naive", "uges") for seed in (0, 1)}
    assert all(c.steps == 100 and c.n_critics == 2 and c.hidden == [16, 16] for c in cfgs)
    assert isinstance(cfgs[0].lr, float)  # an integer where a number is asked is fine
    assert r.eval.episodes == 2 and r.report.target == 0.7
    resolved = r.resolved()
    assert resolved["train"]["samplers"] == ["naive", "uges"] and resolved["train"]["steps"] == 100


def test_a_mix_without_a_sweep_is_one_dataset():
    r = load(overrides=["mix.expert_trajectories=[2]"])
    assert [m.name for m in r.mix_configs()] == ["mix"]
    assert r.dataset_names() == ["mix"]


@pytest.mark.parametrize("override, message", [
    ("train.stpes=10", "unknown key train.stpes"),
    ("collect.soa.episods=3", "unknown key collect.soa.episods"),
    ("mix.ratios=1:1", "unknown key mix.ratios"),
    ("eval.videos=true", "unknown key eval.videos"),
    ("report.targt=0.5", "unknown key report.targt"),
    ("recipe.nmae=x", "unknown key recipe.nmae"),
    ("env.option={}", "unknown key env.option"),
    ("bogus.x=1", r"unknown section \[bogus\]"),
    ("train.dataset=mix", r"unknown key train.dataset \(set by uges run\)"),
    ("collect.soa.name=x", r"unknown key collect.soa.name \(set by uges run\)"),
])
def test_unknown_keys_are_one_line_errors_naming_the_key(override, message):
    with pytest.raises(UsageError, match=message) as e:
        load(overrides=[override])
    assert "\n" not in str(e.value) and str(e.value).startswith("t.toml")


@pytest.mark.parametrize("override, message", [
    ('train.steps="many"', r"train.steps must be an integer, got 'many' \(string\)"),
    ("train.steps=1.5", r"train.steps must be an integer, got 1.5 \(number\)"),
    ("train.steps=true", r"train.steps must be an integer, got True \(boolean\)"),
    ("train.lr=fast", r"train.lr must be a number, got 'fast'"),
    ('train.hidden=["a"]', r"train.hidden must be a list of integers"),
    ("train.seeds=3", r"train.seeds must be a list of integers"),
    ("collect.soa.policy=3", r"collect.soa.policy must be a string"),
    ("mix.include_unsuccessful=1", r"mix.include_unsuccessful must be true or false"),
    ("eval.episodes=two", r"eval.episodes must be an integer"),
    ("env.options=3", r"env.options must be a table"),
    ("collect.soa=3", r"collect.soa must be a table"),
])
def test_wrong_types_are_one_line_errors_naming_the_key(override, message):
    with pytest.raises(UsageError, match=message) as e:
        load(overrides=[override])
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("override, message", [
    ("train.samplers=[]", "train.samplers is missing or empty"),
    ('train.samplers=["naive", "best"]', r"\[train\]: unknown sampler 'best'"),
    ("train.seeds=[0, 0]", "repeated values"),
    ("train.steps=0", r"\[train\]: --steps must be a positive number"),
    ("collect.soa.successful=3", r"\[collect.soa\]: give exactly one of --episodes and --successful"),
    ("mix.soa=nope", "mix.soa = 'nope' is not a \\[collect\\] dataset"),
    ("mix.ratio=abc", r"\[mix\]"),
    ('train.datasets=["other"]', "train.datasets: 'other' is not made by the recipe"),
    ("report.metric=speed", r"\[report\]: unknown metric 'speed'"),
    ('report.primary="naive-vs-uges"', r"\[report\]: --primary compares the measured sampler \(--uges-sampler uges\)"),
    ("report.primary=uges", r"\[report\]: --primary is SAMPLER-vs-SAMPLER or SAMPLER-vs-SAMPLER@DATA"),
    ("report.equivalence_margin=0", r"\[report\]: --margin"),
    ("eval.episodes=0", "eval.episodes must be a positive number"),
])
def test_inconsistent_values_are_refused(override, message):
    with pytest.raises(UsageError, match=message):
        load(overrides=[override])


def test_overrides_parse_toml_values_and_fall_back_to_strings():
    assert parse_value("3") == 3 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("[0, 1, 2]") == [0, 1, 2] and parse_value('"x"') == "x"
    assert parse_value("5:1") == "5:1" and parse_value("auto") == "auto"
    data = apply_overrides({"train": {"steps": 1}}, ["train.steps=5", "train.new.deep=x"], "s")
    assert data == {"train": {"steps": 5, "new": {"deep": "x"}}}
    with pytest.raises(UsageError, match="key.path=value"):
        apply_overrides({}, ["train.steps"], "s")
    with pytest.raises(UsageError, match="train.steps is 5 .*not a table"):
        apply_overrides({"train": {"steps": 5}}, ["train.steps.x=1"], "s")


def test_overrides_change_the_recipe():
    r = load(overrides=["train.steps=2000", "train.seeds=[0,1,2,3,4]", "mix.ratio=5:1", "train.threshold=16",
                        "collect.soa.episodes=30"])
    cfgs = r.train_configs()
    assert cfgs[0].steps == 2000 and len(cfgs) == 3 * 2 * 5
    assert r.mix.ratio == "5:1"
    assert cfgs[0].threshold == "16"  # a number is accepted for the threshold
    assert r.collect["soa"].episodes == 30


def test_bad_toml_and_missing_files(tmp_path):
    with pytest.raises(UsageError, match="not valid TOML"):
        loads_recipe("[train\nsteps = 1", "bad.toml")
    with pytest.raises(UsageError, match="no recipe at"):
        load_recipe(tmp_path / "missing.toml")


@pytest.mark.parametrize("name", ["smoke", "monolith-state", "monolith-depth", "halfcheetah-cpu", "ant-cpu"])
def test_shipped_recipes_validate(name):
    r = load_recipe(RECIPES / f"{name}.toml")
    assert r.name == name and r.info.reproduces
    assert {"naive", "uges"} <= set(r.matrix.samplers)
    assert r.train_configs()


@pytest.mark.parametrize("task", ["monolith", "halfcheetah", "ant"])
def test_regime_recipes_train_no_sampler_and_draw_the_headlines_pools(task):
    """The regime is chosen on soa-only and BC alone, from the very pools its headline draws from."""
    headline = "monolith-headline" if task == "monolith" else f"{task}-cpu"
    regime, main = load_recipe(RECIPES / f"{task}-regime.toml"), load_recipe(RECIPES / f"{headline}.toml")
    assert set(regime.matrix.samplers) == {"soa-only", "bc-soa-only"}
    assert regime.collect == main.collect and regime.mix_per_seed and main.mix_per_seed
    assert regime.mix.soa_trajectories == main.mix.soa_trajectories
    assert set(regime.mix.expert_trajectories) <= set(main.mix.expert_trajectories)
    swept = regime.train_configs()
    assert len({c.alpha for c in swept}) >= 4
    # the headline trains as long as the regime's runs, or as one of their evaluated checkpoints
    (steps,) = {c.steps for c in swept}
    assert main.train_configs()[0].steps in {steps, *range(1000, steps, 1000)}
    assert {c.alpha for c in main.train_configs() if c.algo != "bc"} <= {c.alpha for c in swept}


@pytest.mark.parametrize("name", ["ant-regime-warmstart", "ant-regime-long"])
def test_ant_regime_extensions_vary_the_warm_start_on_the_headlines_pools(name):
    ext, main = load_recipe(RECIPES / f"{name}.toml"), load_recipe(RECIPES / "ant-cpu.toml")
    assert set(ext.matrix.samplers) <= {"soa-only", "bc-soa-only"} and "soa-only" in ext.matrix.samplers
    assert ext.collect == main.collect and ext.mix_per_seed
    assert ext.mix.soa_trajectories == main.mix.soa_trajectories
    assert set(ext.mix.expert_trajectories) <= set(main.mix.expert_trajectories)
    cql = [c for c in ext.train_configs() if c.algo == "cql-sac"]
    assert len({c.actor_bc_steps for c in cql}) == 2 and all(c.actor_bc_steps < c.steps for c in cql)


@pytest.mark.parametrize("name", ["halfcheetah", "ant"])
def test_full_scale_mujoco_recipes_validate_and_ask_for_a_gpu(name):
    if not torch.cuda.is_available():
        with pytest.raises(UsageError, match="no CUDA device here"):
            load_recipe(RECIPES / f"{name}.toml")
    on_cpu = ["train.device=cpu", "collect.expert.device=cpu", "collect.soa.device=cpu"]
    r = load_recipe(RECIPES / f"{name}.toml", on_cpu)
    cfgs = r.train_configs()
    assert r.name == name and {"naive", "uges"} <= set(r.matrix.samplers)
    # the paper's MuJoCo parameters
    assert all(c.n_critics == 10 and c.batch_size == 256 and c.hidden == [256, 256] for c in cfgs)


def test_embedded_demo_recipe_validates():
    r = demo_recipe()
    assert r.name == "demo" and r.info.reproduces
    assert {"naive", "uges"} <= set(r.matrix.samplers)


SWEEP = BASE.replace('samplers = ["naive", "uges"]',
                     'samplers = ["uges", "soa-only", "bc-soa-only", "ratio:0.25", "ratio"]\nexpert_ratio = "match:uges"')


def test_a_sweep_repeats_the_grid_for_each_combination_and_tags_every_cell():
    r = loads_recipe(SWEEP + "\n[train.sweep]\nalpha = [0.1, 4]\ntarget_update_interval = [100, 250]\n", "s.toml")
    cfgs = [c for c in r.train_configs() if c.dataset == r.dataset_names()[0] and c.seed == r.matrix.seeds[0]]
    names = [c.run_name(c.dataset) for c in cfgs]
    assert len(names) == len(set(names))
    by_name = {c.run_name(c.dataset): c for c in cfgs}
    uges = by_name[f"{cfgs[0].dataset}-uges-alpha0.1-target-update100-s{cfgs[0].seed}"]
    assert (uges.alpha, uges.target_update_interval, uges.sampler) == (0.1, 100, "uges")
    share = by_name[f"{cfgs[0].dataset}-ratio-alpha4-target-update250-x0.25-s{cfgs[0].seed}"]
    assert (share.sampler, share.expert_ratio, share.alpha) == ("ratio", 0.25, 4.0)
    # Behaviour cloning reads neither option: one run, not four identical ones.
    bc = [c for c in cfgs if c.algo == "bc"]
    assert len(bc) == 1 and bc[0].variant is None and bc[0].sampler == "soa-only"
    # 4 combinations x (uges, soa-only, ratio:0.25, ratio) + 1 bc
    assert len(cfgs) == 4 * 4 + 1
    # A matched control reads the run of its own combination.
    from uges_cli.run.graph import matched_run

    matched = by_name[f"{cfgs[0].dataset}-ratio-alpha4-target-update250-s{cfgs[0].seed}"]
    assert matched_run(matched) == f"{cfgs[0].dataset}-uges-alpha4-target-update250-s{cfgs[0].seed}"


@pytest.mark.parametrize("sweep, message", [
    ("alpha = 0.1", "train.sweep.alpha must be a non-empty list"),
    ("alpha = []", "train.sweep.alpha must be a non-empty list"),
    ("alpha = [0.1, 0.1]", "repeated values"),
    ("alpha = [-1.0]", "alpha"),
    ("sampler = [\"naive\"]", "unknown key train.sweep.sampler"),
    ("colour = [1]", "unknown key train.sweep.colour"),
])
def test_a_bad_sweep_is_one_line(sweep, message):
    with pytest.raises(UsageError, match=message.replace("[", r"\[")):
        loads_recipe(SWEEP + "\n[train.sweep]\n" + sweep + "\n", "s.toml")


def test_train_bc_gives_the_behaviour_cloning_cells_their_own_options_and_no_other_cell():
    r = loads_recipe(SWEEP + "\n[train.bc]\nsteps = 700\nlr = 0.001\n", "s.toml")
    cfgs = r.train_configs()
    bc = [c for c in cfgs if c.algo == "bc"]
    assert bc and all(c.steps == 700 and c.lr == 0.001 for c in bc)
    others = [c for c in cfgs if c.algo != "bc"]
    assert others and all(c.steps == 100 and c.lr == 1.0 for c in others)
    assert r.resolved()["train"]["bc"] == {"steps": 700, "lr": 0.001}
    # --set reaches it too, and the names of the runs do not change (steps may grow on a resume)
    r2 = loads_recipe(SWEEP, "s.toml", "s", ["train.bc.steps=900"])
    assert {c.run_name(c.dataset) for c in r2.train_configs()} == {c.run_name(c.dataset) for c in cfgs}
    assert all(c.steps == 900 for c in r2.train_configs() if c.algo == "bc")


@pytest.mark.parametrize("table, message", [
    ("alpha = 2.0", "train.bc.alpha: bc cells do not read alpha"),
    ("n_critics = 3", "train.bc.n_critics: bc cells do not read n_critics"),
    ("sampler = \"naive\"", r"unknown key train.bc.sampler \(set by uges run\)"),
    ("stpes = 10", "unknown key train.bc.stpes"),
    ("steps = \"long\"", "train.bc.steps must be an integer"),
    ("lr = 0.01\n[train.sweep]\nlr = [0.1, 0.2]", "train.bc.lr is also swept"),
])
def test_a_bad_train_bc_table_is_one_line(table, message):
    with pytest.raises(UsageError, match=message) as e:
        loads_recipe(SWEEP + "\n[train.bc]\n" + table + "\n", "s.toml")
    assert "\n" not in str(e.value)


def test_a_ratio_entry_needs_a_share_in_0_1():
    with pytest.raises(UsageError, match=r"ratio:<share> takes an expert share in \[0, 1\]"):
        loads_recipe(SWEEP.replace('"ratio:0.25"', '"ratio:1.5"'), "s.toml")


def test_a_uges_rule_entry_trains_uges_with_that_rule_beside_the_recipes_own():
    r = loads_recipe(SWEEP.replace('"ratio:0.25", ', '"ratio:0.25", "uges:calibrated", ').replace("steps = 100", "steps = 300"), "s.toml")
    cfgs = [c for c in r.train_configs() if c.seed == r.matrix.seeds[0] and c.dataset == r.dataset_names()[0]]
    labels = {c.label: c for c in cfgs}
    assert labels["uges-calibrated"].threshold == "calibrated" and labels["uges-calibrated"].sampler == "uges"
    assert labels["uges"].threshold == "detrended"  # the recipe's rule: what the matched controls copy
    with pytest.raises(UsageError, match="uges:<rule> takes one of"):
        loads_recipe(SWEEP.replace('"ratio:0.25"', '"uges:bogus"'), "s.toml")


def test_a_behaviour_cloning_control_waits_for_the_cql_run_it_reads():
    from uges_cli.run.graph import matched_run

    r = loads_recipe(SWEEP.replace('"bc-soa-only"', '"bc-ratio"'), "s.toml")
    (bc,) = [c for c in r.train_configs() if c.algo == "bc" and c.seed == 0 and c.dataset == r.dataset_names()[0]]
    assert matched_run(bc) == bc.sibling_run_name("uges", bc.dataset) == f"{bc.dataset}-uges-s0"
