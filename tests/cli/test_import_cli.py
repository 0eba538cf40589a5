"""`uges collect --import` through CliRunner: D4RL-style datasets by path and by id, labels, success, bad input.

The "D4RL-style" sources are small HalfCheetah-v5 datasets written the way Minari
itself writes them (``MinariStorage`` with ``EpisodeBuffer``s, no uges metadata),
under a temporary ``MINARI_DATASETS_PATH``.
"""

import json

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset

runner = CliRunner()
LENGTHS = (5, 8, 6, 4)
RETURNS = (1.0, 9.0, 4.0, 12.0)


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def write_foreign(main_dir, dataset_id, success_infos=None, cut_last=False):
    """A HalfCheetah-v5 Minari dataset as Minari writes it: episode i has return RETURNS[i].

    ``success_infos``: per-episode final ``infos/success`` values (T+1 infos each).
    ``cut_last``: the last episode ends neither terminated nor truncated.
    """
    env = gym.make("HalfCheetah-v5")
    rng = np.random.default_rng(1)
    main_dir.mkdir(parents=True)
    storage = MinariStorage.new(main_dir / "data", observation_space=env.observation_space,
                                action_space=env.action_space, env_spec=env.spec)
    buffers = []
    for i, (T, ret) in enumerate(zip(LENGTHS, RETURNS)):
        rewards = np.full(T, ret / T)
        truncs = np.zeros(T, dtype=bool)
        truncs[-1] = not (cut_last and i == len(LENGTHS) - 1)
        infos = None
        if success_infos is not None:
            flags = np.zeros(T + 1, dtype=bool)
            flags[-1] = success_infos[i]
            infos = {"success": flags}
        buffers.append(EpisodeBuffer(
            id=i, seed=100 + i,
            observations=rng.normal(size=(T + 1, 17)),
            actions=rng.uniform(-1, 1, size=(T, 6)).astype(np.float32),
            rewards=rewards, terminations=np.zeros(T, dtype=bool), truncations=truncs, infos=infos,
        ))
    storage.update_episodes(buffers)
    storage.update_metadata({"dataset_id": dataset_id, "algorithm_name": "SAC", "author": {"d4rl"},
                             "ref_min_score": -280.0, "ref_max_score": 12135.0,
                             "minari_version": minari.__version__})
    env.close()
    return main_dir


def test_import_by_id_with_return_rule(tmp_path, minari_root):
    write_foreign(minari_root / "mujoco" / "halfcheetah" / "tiny-v0", "mujoco/halfcheetah/tiny-v0")
    assert "mujoco/halfcheetah/tiny-v0" in minari.list_local_datasets()  # a well-formed Minari dataset
    rd = tmp_path / "run"
    r = run("collect", "--import", "mujoco/halfcheetah/tiny-v0", "--label", "soa", "--success-return", "5",
            "--run-dir", rd)
    assert r.exit_code == 0, r.output
    path = r.stdout.strip().splitlines()[-1]
    assert path.endswith("datasets/soa-v0")  # default name = the label
    ds = open_dataset(path)
    metas = ds.episode_metadata()
    assert [m["source"] for m in metas] == ["soa"] * 4
    assert [m["success"] for m in metas] == [r >= 5 for r in RETURNS]
    assert [m["return"] for m in metas] == pytest.approx(RETURNS)
    assert [m["seed"] for m in metas] == [100, 101, 102, 103]
    assert [m["original_source"] for m in metas] == ["SAC"] * 4
    assert ds.metadata["ref_min_score"] == -280.0 and ds.metadata["ref_max_score"] == 12135.0
    assert ds.env_id == "HalfCheetah-v5" and ds.metadata["algorithm_name"] == "SAC"
    assert ds.metadata["author"] == ["d4rl"]
    origin = ds.uges["imported_from"]
    assert origin["ref"] == "mujoco/halfcheetah/tiny-v0" and origin["found_as"] == "minari id"
    assert origin["files_sha256"].startswith("sha256:") and origin["source_env_id"] == "HalfCheetah-v5"
    assert ds.uges["success_rule"] == "return >= 5"
    # the arrays are copied unchanged
    src = minari.load_dataset("mujoco/halfcheetah/tiny-v0")
    for a, b in zip(src.iterate_episodes(), ds.iter_episodes()):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.truncations, b.truncations)
    entry = json.loads((rd / "manifest.json").read_text())["entries"][-1]
    assert entry["command"] == "collect" and entry["config"]["import"]["label"] == "soa"
    assert entry["success_decided_by"] == {"return threshold": 4}
    assert entry["outputs"]["content_hash"] == ds.content_hash


def test_import_by_path_uses_success_infos(tmp_path):
    src = write_foreign(tmp_path / "elsewhere" / "demo-v0", "demo-v0", success_infos=[True, False, True, False])
    for ref, name in ((src, "h1"), (src / "data", "h2")):  # the dataset folder, or its data/ folder
        r = run("collect", "--import", ref, "--label", "human", "--name", name, "--env", "HalfCheetah-v5",
                "--run-dir", tmp_path / "run")
        assert r.exit_code == 0, r.output
        ds = open_dataset(tmp_path / "run" / "datasets" / f"{name}-v0")
        assert [m["success"] for m in ds.episode_metadata()] == [True, False, True, False]
        assert ds.stats().sources["human"].successful == 2
        assert ds.uges["imported_from"]["found_as"] == "path"


def test_import_without_a_success_rule_leaves_success_undefined(tmp_path):
    """No threshold, no success infos, no label: a complete episode is not a success just for ending."""
    src = write_foreign(tmp_path / "cut-v0", "cut-v0", cut_last=True)
    r = run("collect", "--import", src, "--label", "expert", "--run-dir", tmp_path / "run")
    assert r.exit_code == 0, r.output
    ds = open_dataset(tmp_path / "run" / "datasets" / "expert-v0")
    assert all("success" not in m for m in ds.episode_metadata())
    assert ds.stats().success_undefined == 4 and ds.stats().to_dict()["success_rate"] is None
    r = run("info", "expert", "--run-dir", tmp_path / "run")
    assert r.exit_code == 0 and "not defined (dense task; set --success-return)" in " ".join(r.output.split())


def test_relabel_a_uges_dataset(tmp_path):
    rd = tmp_path / "run"
    assert run("collect", "--policy", "random", "--episodes", "5", "--seed", "2", "--run-dir", rd).exit_code == 0
    src = open_dataset(rd / "datasets" / "random-v0")
    r = run("collect", "--import", rd / "datasets" / "random-v0", "--label", "soa", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    ds = open_dataset(rd / "datasets" / "soa-v0")
    # no infos stored: the source's own success labels decide
    assert [m["success"] for m in ds.episode_metadata()] == [m["success"] for m in src.episode_metadata()]
    assert {m["source"] for m in ds.episode_metadata()} == {"soa"}
    assert ds.uges["imported_from"]["content_hash"] == src.content_hash
    assert ds.env_spec.kwargs == src.env_spec.kwargs and ds.env_id == "uges/Monolith-v0"
    assert ds.metadata["ref_max_score"] == src.metadata["ref_max_score"]


@pytest.mark.parametrize(
    "env_args, named",
    [
        (["--env", "uges/Monolith-v0"], "Discrete(4)"),
        (["--env", "Ant-v5"], "Box(-inf, inf, (105,), float64)"),
    ],
)
def test_space_mismatch_is_one_line_and_writes_nothing(tmp_path, env_args, named):
    src = write_foreign(tmp_path / "hc-v0", "hc-v0")
    r = run("collect", "--import", src, "--label", "soa", *env_args, "--run-dir", tmp_path / "run")
    assert r.exit_code == 1, r.output
    assert "does not fit" in r.output and named in r.output and "(17,)" in r.output
    assert r.output.strip().count("\n") == 0 and "Traceback" not in r.output
    datasets = tmp_path / "run" / "datasets"
    assert not datasets.exists() or not list(datasets.iterdir())


def test_obs_mode_mismatch_against_the_recorded_env(tmp_path):
    rd = tmp_path / "run"
    assert run("collect", "--episodes", "1", "--run-dir", rd).exit_code == 0
    r = run("collect", "--import", rd / "datasets" / "scripted-v0", "--label", "human", "--obs", "depth",
            "--image-size", "16", "--run-dir", rd)
    assert r.exit_code == 1 and "does not fit uges/Monolith-v0" in r.output and "(1, 16, 16)" in r.output
    assert sorted(p.name for p in (rd / "datasets").iterdir()) == ["scripted-v0"]


def test_unknown_source(tmp_path, minari_root):
    r = run("collect", "--import", "mujoco/nothing/here-v0", "--label", "soa", "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "no dataset at 'mujoco/nothing/here-v0'" in r.output
    assert str(minari_root) in r.output and "does not download" in r.output
    r = run("collect", "--import", tmp_path / "no" / "such", "--label", "soa", "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "no dataset at" in r.output
    (tmp_path / "plain").mkdir()
    r = run("collect", "--import", tmp_path / "plain", "--label", "soa", "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "not a Minari dataset" in r.output
    assert "Traceback" not in r.output


def test_recorded_env_that_does_not_exist_here(tmp_path):
    env = gym.make("HalfCheetah-v5")
    spec = gym.envs.registration.EnvSpec("nowhere/Gone-v0", entry_point="nowhere:GoneEnv")
    (tmp_path / "gone-v0").mkdir()
    storage = MinariStorage.new(tmp_path / "gone-v0" / "data", observation_space=env.observation_space,
                                action_space=env.action_space, env_spec=spec)
    storage.update_episodes([EpisodeBuffer(observations=np.zeros((3, 17)), actions=np.zeros((2, 6), np.float32),
                                           rewards=np.zeros(2), terminations=np.array([False, True]),
                                           truncations=np.zeros(2, bool))])
    storage.update_metadata({"dataset_id": "gone-v0", "minari_version": minari.__version__})
    r = run("collect", "--import", tmp_path / "gone-v0", "--label", "soa", "--run-dir", tmp_path / "run")
    assert r.exit_code == 2 and "records the env nowhere/Gone-v0" in r.output and "pass --env" in r.output
    r = run("collect", "--import", tmp_path / "gone-v0", "--label", "soa", "--env", "HalfCheetah-v5",
            "--run-dir", tmp_path / "run")
    assert r.exit_code == 0, r.output
    ds = open_dataset(tmp_path / "run" / "datasets" / "soa-v0")
    assert ds.env_id == "HalfCheetah-v5" and ds.uges["imported_from"]["source_env_id"] == "nowhere/Gone-v0"
    assert ds.stats().successful == 0 and ds.stats().success_undefined == 1  # no rule: not defined


def test_existing_name_needs_force(tmp_path):
    src = write_foreign(tmp_path / "hc-v0", "hc-v0")
    rd = tmp_path / "run"
    assert run("collect", "--import", src, "--label", "soa", "--run-dir", rd).exit_code == 0
    before = open_dataset(rd / "datasets" / "soa-v0").content_hash
    r = run("collect", "--import", src, "--label", "soa", "--success-return", "5", "--run-dir", rd)
    assert r.exit_code == 1 and "already exists" in r.output
    assert open_dataset(rd / "datasets" / "soa-v0").content_hash == before
    r = run("collect", "--import", src, "--label", "soa", "--success-return", "5", "--force", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    assert open_dataset(rd / "datasets" / "soa-v0").content_hash != before
    assert [p.name for p in (rd / "datasets").iterdir()] == ["soa-v0"]  # no temp leftovers


@pytest.mark.parametrize(
    "args, message",
    [
        (["--import", "x-v0"], "needs --label"),
        (["--import", "x-v0", "--label", "soa", "--episodes", "3"], "--episodes: not with --import"),
        (["--import", "x-v0", "--label", "soa", "--policy", "random", "--seed", "1"], "--policy, --seed"),
        (["--import", "x-v0", "--label", "bad label"], "--label must be"),
        (["--label", "soa", "--episodes", "1"], "--label is for --import"),
    ],
)
def test_bad_import_options(tmp_path, args, message):
    r = run("collect", *args, "--run-dir", tmp_path / "run")
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
