"""`uges collect --policy human-model`: modelled operators, labelled per episode; the plan-follower of before."""

import json

import h5py
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.config.collect import CollectConfig
from uges_cli.data.minari_read import open_dataset
from uges_cli.envs.monolith_operators import OPERATORS, operator_for_seed
from uges_cli.run.recipes import loads_recipe
from uges_cli.run.run_dir import RunDir
from uges_cli.run.tasks import dataset_status

runner = CliRunner()

#: ``collect --policy human-model --episodes 12 --seed 11`` as the release before the operators
#: collected it (the plan-follower was then the only human model): each episode's actions, and the
#: dataset's content hash.
PLAN_FOLLOWER_SEED_11 = [
    "2012101022222222", "012222022222222222222", "000122221001221", "01100111022222001100011",
    "102222222222222112010022222211201100011111122", "1102222222221", "11010222102102222", "002102222222220212",
    "200112222", "000012222011001111222222212112222000121020000011111211300011", "022",
    "2222222222222222112222222222222222112222222222221222222100222222222222000112222222200022223222222221",
]
PLAN_FOLLOWER_HASH = "sha256:167658baf9faab042fb548341c5b957c6f781e60a28997c773ff6e03b17189ae"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def _actions(ds):
    return ["".join(str(int(a)) for a in ep.actions) for ep in ds.iter_episodes()]


def test_the_default_human_model_is_a_mix_of_operators_labelled_per_episode(tmp_path):
    rd = tmp_path / "run"
    r = run("collect", "--policy", "human-model", "--episodes", "12", "--seed", "3", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    ds = open_dataset(rd / "datasets" / "human-model-v0")
    metas = ds.episode_metadata()
    drivers = [m["operator"] for m in metas]
    assert drivers == [operator_for_seed(list(OPERATORS), int(m["seed"])) for m in metas]
    assert len(set(drivers)) >= 2 and all(m["source"] == "human-model" for m in metas)
    # the label is in every step's infos too, so minari combine keeps it
    with h5py.File(next((ds.path / "data").glob("*.hdf5"))) as f:
        for i, who in enumerate(drivers):
            assert set(f[f"episode_{i}"]["infos"]["uges_operator"][()]) == {who.encode()}
    assert ds.uges["human_model"] == "operators" and set(ds.uges["operators"]) == set(OPERATORS)
    entry = json.loads((rd / "manifest.json").read_text())["entries"][-1]
    assert entry["config"]["human_model"] == "operators" and entry["config"]["operators"] == "mix"
    counts = entry["stats"]["operators"]
    assert sum(c["episodes"] for c in counts.values()) == 12 and set(counts) == set(drivers)
    r = run("info", rd / "datasets" / "human-model-v0")
    assert r.exit_code == 0 and "│ operators " in r.stdout  # a row beside the sources
    r = run("info", rd / "datasets" / "human-model-v0", "--json")
    shown = json.loads(r.stdout)["stats"]["operators"]  # recomputed from the episodes' labels
    assert {who: c["episodes"] for who, c in shown.items()} == {who: drivers.count(who) for who in set(drivers)}


def test_some_operators_can_be_picked(tmp_path):
    rd = tmp_path / "run"
    r = run("collect", "--policy", "human-model", "--operators", "quick", "--episodes", "4", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    assert {m["operator"] for m in open_dataset(rd / "datasets" / "human-model-v0").episode_metadata()} == {"quick"}
    r = run("collect", "--policy", "human-model", "--operators", "careful, hesitant", "--episodes", "10",
            "--name", "two", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    drivers = {m["operator"] for m in open_dataset(rd / "datasets" / "two-v0").episode_metadata()}
    assert drivers == {"careful", "hesitant"}


def test_the_plan_follower_gives_the_episodes_it_gave_before(tmp_path):
    rd = tmp_path / "run"
    r = run("collect", "--policy", "human-model", "--human-model", "plan-follower", "--episodes", "12", "--seed", "11",
            "--run-dir", rd)
    assert r.exit_code == 0, r.output
    ds = open_dataset(rd / "datasets" / "human-model-v0")
    assert _actions(ds) == PLAN_FOLLOWER_SEED_11
    assert ds.content_hash == PLAN_FOLLOWER_HASH
    assert all("operator" not in m for m in ds.episode_metadata())
    assert "the expert's plan with reaction delay" in ds.metadata["description"]


def test_a_dataset_recorded_before_the_option_existed_is_the_plan_followers(tmp_path):
    rd = tmp_path / "run"
    assert run("collect", "--policy", "human-model", "--human-model", "plan-follower", "--episodes", "2",
               "--name", "expert", "--run-dir", rd).exit_code == 0
    manifest = json.loads((rd / "manifest.json").read_text())
    for key in ("human_model", "operators"):  # as an earlier release recorded it
        del manifest["entries"][-1]["config"][key]
    (rd / "manifest.json").write_text(json.dumps(manifest))
    old = CollectConfig(policy="human-model", human_model="plan-follower", episodes=2, name="expert")
    assert dataset_status(RunDir(rd), "collect", "expert", old) == "done"
    with pytest.raises(Exception, match="human_model: 'plan-follower' -> 'operators'"):
        dataset_status(RunDir(rd), "collect", "expert", CollectConfig(policy="human-model", episodes=2, name="expert"))


RECIPE = """
[collect.soa]
policy = "random"
episodes = 2
[collect.expert]
policy = "human-model"
episodes = 2
{extra}
[mix]
soa = "soa"
expert = "expert"
[train]
samplers = ["naive"]
seeds = [0]
steps = 10
"""


def test_a_recipe_chooses_the_human_model_and_its_operators():
    recipe = loads_recipe(RECIPE.format(extra='operators = "careful,quick"'), "r.toml")
    expert = recipe.collect["expert"]
    assert (expert.human_model, expert.operator_names()) == ("operators", ("careful", "quick"))
    expert = loads_recipe(RECIPE.format(extra='human_model = "plan-follower"'), "r.toml").collect["expert"]
    assert (expert.human_model, expert.operators) == ("plan-follower", None)
    with pytest.raises(Exception, match=r"r.toml \[collect.expert\]: --operators must be mix or"):
        loads_recipe(RECIPE.format(extra='operators = "careful,bob"'), "r.toml")


@pytest.mark.parametrize("args, message", [
    (["--operators", "bob"], "--operators must be mix or a comma-separated list of careful, quick, hesitant"),
    (["--operators", "quick,quick"], "--operators names an operator twice"),
    (["--operators", ""], "--operators must be mix or"),
    (["--human-model", "robot"], "--human-model must be one of operators, plan-follower"),
    (["--human-model", "plan-follower", "--operators", "quick"], "--operators is for --human-model operators"),
    (["--policy", "scripted", "--operators", "mix"], "--operators is for --policy human-model"),
    (["--policy", "random", "--human-model", "operators"], "--human-model is for --policy human-model"),
    (["--operator", "quick"], "the modelled ones are --operators"),
])
def test_bad_human_model_input(tmp_path, args, message):
    policy = [] if "--policy" in args else ["--policy", "human-model"]
    r = run("collect", *policy, *args, "--episodes", "1", "--run-dir", tmp_path / "run")
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output and r.output.strip().count("\n") == 0
    assert not (tmp_path / "run" / "datasets").exists()
