"""LeRobot datasets against the ``lerobot`` library itself: it loads what uges writes, uges imports what it writes.

The round trip: a LeRobot dataset made here with ``LeRobotDataset.create`` / ``add_frame`` /
``save_episode`` / ``finalize`` from real Monolith rollouts, imported into uges, trained on,
exported back, and loaded by ``LeRobotDataset``: the same frames, actions, rewards and episode
boundaries. Run in a venv with lerobot (``.ci/run`` makes one: lerobot 0.4.4 pins torch<2.11 and
numpy<2.4 is needed for its shape-(1,) features, so it is not in the ``test`` extra and this folder
is not collected by the main suite, ``norecursedirs`` in pyproject.toml). Here a missing lerobot
is an import error, never a skip.
"""

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # a dataset that does not load must fail here, not be fetched from the hub

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_fixtures import uges

from uges_cli.data.minari_read import open_dataset
from uges_cli.envs.make import make_env
from uges_cli.rollout.policies import make_policy

TASK = "drive to the monolith"


def frames_of(ds):
    """Every frame of a LeRobotDataset as numpy columns (through ``__getitem__``, as a policy reads it)."""
    items = [ds[i] for i in range(len(ds))]
    return {k: np.stack([np.asarray(it[k]) for it in items]) for k in items[0] if k != "task"}, \
        [it["task"] for it in items]


def boundaries(ds):
    eps = ds.meta.episodes
    return list(zip(eps["dataset_from_index"], eps["dataset_to_index"]))


@pytest.fixture(scope="module")
def made_by_lerobot(tmp_path_factory):
    """A LeRobot dataset recorded with the library from 3 scripted Monolith episodes (no next.success)."""
    root = tmp_path_factory.mktemp("made") / "monolith-lerobot"
    env = make_env("uges/Monolith-v0")
    policy = make_policy("scripted", env)
    features = {
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "int64", "shape": (1,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("local/monolith", fps=2, features=features, root=root, use_videos=False)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        policy.reset(seed=seed)
        done = False
        while not done:
            a = int(policy(obs))
            nxt, r, term, trunc, _ = env.step(a)
            done = term or trunc
            ds.add_frame({"observation.state": np.asarray(obs, np.float32), "action": np.array([a]),
                          "next.reward": np.array([r], np.float32), "next.done": np.array([done]), "task": TASK})
            obs = nxt
        ds.save_episode()
    ds.finalize()
    env.close()
    return root


def test_lerobot_loads_what_uges_exports(labelled_run, exported):
    ds = LeRobotDataset("local/ops", root=exported)
    src = list(open_dataset(labelled_run / "datasets" / "ops-v0").iter_episodes())
    assert ds.num_episodes == len(src) and len(ds) == sum(e.length for e in src) and ds.fps == 2
    cols, tasks = frames_of(ds)
    np.testing.assert_array_equal(cols["observation.state"], np.concatenate([e.observations[:-1] for e in src]))
    np.testing.assert_array_equal(cols["action"], np.concatenate([e.actions for e in src]))
    np.testing.assert_array_equal(cols["next.reward"], np.concatenate([e.rewards for e in src]).astype(np.float32))
    ends = np.cumsum([e.length for e in src])
    assert boundaries(ds) == list(zip([0, *ends[:-1]], ends))
    assert np.flatnonzero(cols["next.done"]).tolist() == (ends - 1).tolist()
    assert cols["next.success"][ends - 1].tolist() == [bool(e.success) for e in src]
    assert set(tasks) == {"uges/Monolith-v0"} and ds.meta.total_tasks == 1
    assert ds.meta.stats["observation.state"]["mean"].shape == (7,)


def test_a_lerobot_dataset_round_trips_through_uges(made_by_lerobot, tmp_path):
    original = LeRobotDataset("local/monolith", root=made_by_lerobot)
    rd = tmp_path / "run"
    r = uges("collect", "--import", made_by_lerobot, "--label", "human", "--operator", "ana", "--env",
             "uges/Monolith-v0", "--success-return", "0.5", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    imported = list(open_dataset(rd / "datasets" / "human-v0").iter_episodes())
    assert [e.length for e in imported] == [b - a for a, b in boundaries(original)]
    assert all(e.extra["operator"] == "ana" and e.source == "human" and e.extra["task"] == TASK for e in imported)
    assert all(e.success for e in imported)  # the scripted expert reaches the monolith: return >= 0.5
    r = uges("train", "--dataset", "human", "--sampler", "naive", "--steps", "20", "--eval-every", "20",
             "--eval-episodes", "2", "--critics", "2", "--hidden", "16,16", "--batch-size", "16", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    out = tmp_path / "back"
    r = uges("export-dataset", "human", "--out", out, "--task", TASK, "--run-dir", rd)
    assert r.exit_code == 0, r.output
    back = LeRobotDataset("local/back", root=out)
    assert back.num_episodes == original.num_episodes and len(back) == len(original)
    assert boundaries(back) == boundaries(original)
    a, ta = frames_of(original)
    b, tb = frames_of(back)
    for key in ("observation.state", "action", "next.reward", "next.done", "frame_index", "episode_index", "index",
                "timestamp"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert ta == tb
    for key in ("observation.state", "action", "next.reward"):  # uges' statistics are lerobot's (quantiles aside)
        for stat in ("min", "max", "mean", "std", "count"):
            np.testing.assert_allclose(back.meta.stats[key][stat], original.meta.stats[key][stat], rtol=1e-5,
                                       err_msg=f"{key} {stat}")


def test_a_lerobot_dataset_without_rewards_needs_a_rule(tmp_path):
    root = tmp_path / "norewards"
    ds = LeRobotDataset.create("local/nr", fps=10, features={
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "int64", "shape": (1,), "names": None}}, root=root, use_videos=False)
    env = make_env("uges/Monolith-v0")
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        for t in range(4):
            ds.add_frame({"observation.state": np.asarray(obs, np.float32), "action": np.array([t % 4]), "task": TASK})
            obs, *_ = env.step(t % 4)
        ds.save_episode()
    ds.finalize()
    env.close()
    rd = tmp_path / "run"
    r = uges("collect", "--import", root, "--label", "human", "--env", "uges/Monolith-v0", "--run-dir", rd)
    assert r.exit_code == 1 and "no rewards (no next.reward feature)" in r.output and "Traceback" not in r.output
    r = uges("collect", "--import", root, "--label", "human", "--env", "uges/Monolith-v0", "--reward",
             "success-at-end", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    eps = list(open_dataset(rd / "datasets" / "human-v0").iter_episodes())
    assert [e.length for e in eps] == [4, 4] and all(e.success and e.rewards.tolist() == [0, 0, 0, 1] for e in eps)
