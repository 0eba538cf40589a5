"""LeRobot datasets through the CLI: `uges export-dataset --format lerobot` and `uges collect --import` of one.

Here with pyarrow only; tests/lerobot loads the same folders with the ``lerobot`` library itself
(and makes one with it), in a venv of its own (.ci/run).
"""

import json
import shutil

import gymnasium as gym
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import write_synthetic
from lerobot_fixtures import same_episodes, strip_feature, uges

from uges_cli.data.episodes import Episode
from uges_cli.data.minari_read import open_dataset


def episodes(path):
    return list(open_dataset(path).iter_episodes())


def test_export_writes_the_v3_layout(labelled_run, exported):
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2  # Monolith's render_fps
    src = episodes(labelled_run / "datasets" / "ops-v0")
    assert info["total_episodes"] == len(src) and info["total_frames"] == sum(e.length for e in src)
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [7], "names": None}
    assert info["features"]["action"]["dtype"] == "int64"
    for f in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet", "meta/uges.json"):
        assert (exported / f).is_file(), f
    frames = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    ends = np.cumsum([e.length for e in src]) - 1
    assert np.flatnonzero(frames["next.done"]).tolist() == ends.tolist()
    assert frames["index"] == list(range(info["total_frames"]))
    eps = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert eps["dataset_to_index"] == (ends + 1).tolist() and eps["tasks"][0] == ["uges/Monolith-v0"]
    assert not list(exported.parent.glob(".*tmp"))  # nothing half-written left beside it


def test_export_and_import_give_back_the_dataset(labelled_run, exported, tmp_path):
    r = uges("collect", "--import", exported, "--label", "human", "--run-dir", labelled_run)
    assert r.exit_code == 0, r.output
    back = labelled_run / "datasets" / "human-v0"
    a, b = episodes(labelled_run / "datasets" / "ops-v0"), episodes(back)
    same_episodes(a, b)
    for x, y in zip(a, b):
        assert (y.success, y.seed, y.extra["operator"]) == (x.success, x.seed, x.extra["operator"])
        assert y.source == "human" and y.extra["original_source"] == "human-model"
        np.testing.assert_array_equal(x.terminations, y.terminations)
        np.testing.assert_array_equal(x.truncations, y.truncations)
    ds = open_dataset(back)
    assert ds.env_id == "uges/Monolith-v0" and ds.uges["imported_from"]["written_by_uges"]
    # and it trains
    r = uges("train", "--dataset", "human", "--sampler", "naive", "--steps", "20", "--eval-every", "20",
             "--eval-episodes", "2", "--critics", "2", "--hidden", "16,16", "--batch-size", "16",
             "--run-dir", labelled_run)
    assert r.exit_code == 0, r.output
    assert (labelled_run / "train" / "human-naive-s0" / "last.pt").is_file()


def test_plain_lerobot_data_needs_the_env_and_repeats_the_last_observation(labelled_run, exported, tmp_path):
    plain = tmp_path / "plain"
    shutil.copytree(exported, plain)
    (plain / "meta" / "uges.json").unlink()  # as LeRobot itself would have written it
    r = uges("collect", "--import", plain, "--label", "human", "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "pass --env" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "run" / "datasets").exists() or not list((tmp_path / "run" / "datasets").iterdir())
    r = uges("collect", "--import", plain, "--label", "human", "--operator", "ana", "--env", "uges/Monolith-v0",
             "--run-dir", tmp_path / "run")
    assert r.exit_code == 0, r.output
    assert "repeats the last one" in r.output
    a, b = episodes(labelled_run / "datasets" / "ops-v0"), episodes(tmp_path / "run" / "datasets" / "human-v0")
    same_episodes(a, b, final_obs=False)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(y.observations[-1], y.observations[-2])
        assert y.success == x.success and y.extra["operator"] == "ana"  # next.success; --operator
        assert bool(y.terminations[-1]) and not y.truncations.any()  # next.done at the end: terminated


def test_no_rewards_is_a_clear_error_or_an_explicit_rule(exported, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(exported, bare)
    (bare / "meta" / "uges.json").unlink()
    strip_feature(bare, "next.reward", "next.success")
    rd = tmp_path / "run"
    r = uges("collect", "--import", bare, "--label", "human", "--env", "uges/Monolith-v0", "--run-dir", rd)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "no rewards (no next.reward feature)" in r.output and "--reward success-at-end" in r.output
    assert not (rd / "datasets").exists() or not list((rd / "datasets").iterdir())  # nothing half-written
    r = uges("collect", "--import", bare, "--label", "human", "--env", "uges/Monolith-v0", "--reward",
             "success-at-end", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    eps = episodes(rd / "datasets" / "human-v0")
    assert all(e.success and e.rewards[-1] == 1.0 and e.rewards[:-1].sum() == 0 for e in eps)
    r = uges("collect", "--import", bare, "--label", "soa", "--env", "uges/Monolith-v0", "--reward", "zero",
             "--run-dir", rd)
    assert r.exit_code == 0, r.output
    eps = episodes(rd / "datasets" / "soa-v0")
    assert all(e.rewards.sum() == 0 and e.success is None for e in eps)


def _edit_info(folder, **changes):
    info = json.loads((folder / "meta" / "info.json").read_text())
    info.update(changes)
    (folder / "meta" / "info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("damage, message", [
    (lambda d: _edit_info(d, codebase_version="v2.1"), "LeRobot v2.1 dataset; uges reads the v3 layout"),
    (lambda d: strip_feature(d, "observation.state"), "has no observation.state"),
    (lambda d: (d / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"not parquet"), "cannot read its frames"),
    (lambda d: (d / "meta" / "info.json").write_text("{"), "cannot read the LeRobot info"),
    (lambda d: shutil.rmtree(d / "data"), "has no frames"),
])
def test_bad_lerobot_input_is_one_line_and_writes_nothing(exported, tmp_path, damage, message):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    damage(bad)
    rd = tmp_path / "run"
    r = uges("collect", "--import", bad, "--label", "human", "--env", "uges/Monolith-v0", "--run-dir", rd)
    assert r.exit_code == 1, r.output
    assert message in r.output and "Traceback" not in r.output
    assert len([line for line in r.output.splitlines() if line.startswith("error:")]) == 1
    assert not (rd / "datasets").exists() or not list((rd / "datasets").iterdir())


def test_a_changed_dataset_does_not_take_the_stale_sidecar(exported, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    side = json.loads((bad / "meta" / "uges.json").read_text())
    side["episodes"][0]["length"] += 1
    (bad / "meta" / "uges.json").write_text(json.dumps(side))
    r = uges("collect", "--import", bad, "--label", "human", "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "does not match the dataset" in r.output


@pytest.mark.parametrize("args, code, message", [
    (["--reward", "sometimes"], 2, "--reward must be one of success-at-end, zero"),
    (["--policy", "random", "--episodes", "1"], 2, "not with --import"),
])
def test_bad_import_options(exported, tmp_path, args, code, message):
    r = uges("collect", "--import", exported, "--label", "human", *args, "--run-dir", tmp_path / "run")
    assert r.exit_code == code and message in r.output, r.output


def test_reward_is_for_imports_of_lerobot_data(labelled_run, tmp_path):
    r = uges("collect", "--reward", "zero", "--run-dir", tmp_path / "run")
    assert r.exit_code == 2 and "--reward is for --import" in r.output
    r = uges("collect", "--import", labelled_run / "datasets" / "ops-v0", "--label", "human", "--reward", "zero",
             "--run-dir", tmp_path / "run")
    assert r.exit_code == 1 and "--reward is for LeRobot datasets" in r.output


def test_export_refuses_what_it_cannot_write(labelled_run, exported, tmp_path):
    r = uges("export-dataset", "ops", "--out", exported, "--run-dir", labelled_run)
    assert r.exit_code == 1 and "already exists (use --force" in r.output
    r = uges("export-dataset", "ops", "--run-dir", labelled_run)
    assert r.exit_code == 2 and "--out DIR is required" in r.output
    r = uges("export-dataset", "ops", "--format", "rlds", "--out", tmp_path / "x", "--run-dir", labelled_run)
    assert r.exit_code == 2 and "--format must be one of lerobot" in r.output
    rd = tmp_path / "run"
    r = uges("collect", "--policy", "random", "--episodes", "1", "--obs", "rgb", "--image-size", "8",
             "--run-dir", rd)
    assert r.exit_code == 0, r.output
    r = uges("export-dataset", "random", "--out", tmp_path / "img", "--run-dir", rd)
    assert r.exit_code == 1 and "1-D state observations" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "img").exists()


def test_box_actions_and_float64_states_round_trip(tmp_path):
    """HalfCheetah-v5: float64 observations, 6 float32 actions, truncated episodes, success not defined."""
    env = gym.make("HalfCheetah-v5")
    rng = np.random.default_rng(0)
    eps = []
    for T in (5, 3):
        truncs = np.zeros(T, bool)
        truncs[-1] = True
        eps.append(Episode(rng.normal(size=(T + 1, 17)), rng.uniform(-1, 1, (T, 6)).astype(np.float32),
                           rng.normal(size=T), np.zeros(T, bool), truncs, "soa", None, seed=T))
    src = tmp_path / "cheetah-v0"
    write_synthetic(src, eps, obs_space=env.observation_space, env_id="HalfCheetah-v5")
    env.close()
    out = tmp_path / "cheetah-lerobot"
    r = uges("export-dataset", src, "--out", out, "--fps", "20")
    assert r.exit_code == 0, r.output
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 20 and info["features"]["observation.state"]["dtype"] == "float64"
    assert info["features"]["action"] == {"dtype": "float32", "shape": [6], "names": None}
    r = uges("collect", "--import", out, "--label", "soa", "--operator", "bot", "--run-dir", tmp_path / "run")
    assert r.exit_code == 0, r.output
    back = episodes(tmp_path / "run" / "datasets" / "soa-v0")
    same_episodes(eps, back)
    assert all(b.success is None and b.truncations[-1] and not b.terminations.any() for b in back)
    assert [b.extra["operator"] for b in back] == ["bot", "bot"] and [b.seed for b in back] == [5, 3]
    assert open_dataset(tmp_path / "run" / "datasets" / "soa-v0").env_id == "HalfCheetah-v5"


def test_operator_labels_a_minari_import_too(labelled_run, tmp_path):
    r = uges("collect", "--import", labelled_run / "datasets" / "ops-v0", "--label", "human", "--operator", "bob",
             "--run-dir", tmp_path / "run")
    assert r.exit_code == 0, r.output
    assert {e.extra["operator"] for e in episodes(tmp_path / "run" / "datasets" / "human-v0")} == {"bob"}


def test_a_one_dimensional_box_action_keeps_its_shape(tmp_path):
    """A Box action of shape (1,) is a plain parquet column (a shape-(1,) LeRobot feature): read back as (T, 1)."""
    from uges_cli.data.lerobot_format import open_lerobot, write_lerobot

    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    act_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    rng = np.random.default_rng(2)
    eps = [Episode(rng.normal(size=(5, 3)).astype(np.float32), rng.uniform(-2, 2, (4, 1)).astype(np.float32),
                   np.ones(4), np.r_[False, False, False, True], np.zeros(4, bool), "soa", True)]
    write_lerobot(tmp_path / "p", eps, observation_space=obs_space, action_space=act_space, fps=10, task="t",
                  env_spec=None, source={})
    schema = pq.read_table(tmp_path / "p" / "data" / "chunk-000" / "file-000.parquet").schema
    assert schema.field("action").type == "float"
    src = open_lerobot(tmp_path / "p")
    np.testing.assert_array_equal(src.episodes[0]["action"], eps[0].actions)
