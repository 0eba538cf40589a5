"""Datasets that went through Minari's own tools (combine_datasets), and arrow-format datasets, read right."""

import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import make_episode, write_synthetic  # noqa: E402  (tests/ is on sys.path via its conftest)

from uges_cli.data.minari_read import open_dataset
from uges_cli.errors import UgesError


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "datasets"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def two_uges_datasets(root, rng):
    # random-like: 6 episodes, 2 successful (return 1), 4 timed out with return 0
    a = [make_episode(rng, 5 + i, source="random", success=i < 2, terminated=i < 2) for i in range(6)]
    b = [make_episode(rng, 3 + i, source="scripted", success=True) for i in range(4)]
    write_synthetic(root / "random-v0", a, algorithm_name="random")
    write_synthetic(root / "scripted-v0", b, algorithm_name="scripted")
    return a, b


def test_combined_dataset_keeps_returns_and_successes(minari_root, rng):
    import minari

    a, b = two_uges_datasets(minari_root, rng)
    combined = minari.combine_datasets([minari.load_dataset("random-v0"), minari.load_dataset("scripted-v0")],
                                       new_dataset_id="combined-v0")
    assert combined.total_episodes == 10
    ds = open_dataset(minari_root / "combined-v0")
    stats = ds.stats()
    truth = a + b
    assert stats.episodes == 10 and stats.steps == sum(e.length for e in truth)
    assert stats.mean_return == pytest.approx(np.mean([e.rewards.sum() for e in truth]))
    assert stats.successful == sum(e.success for e in truth) == 6
    assert stats.success_undefined == 0
    eps = list(ds.iter_episodes())
    assert [e.success for e in eps] == [e.success for e in truth]


def test_minari_reads_uges_datasets_with_their_infos(minari_root, rng):
    import minari

    a, b = two_uges_datasets(minari_root, rng)
    for dataset_id, truth in (("random-v0", a), ("scripted-v0", b)):
        ds = minari.load_dataset(dataset_id)
        env = ds.recover_environment()
        env.close()
        assert ds.total_episodes == len(truth) and ds.total_steps == sum(e.length for e in truth)
        for ep, want in zip(ds.iterate_episodes(), truth):
            assert len(ep.observations) == len(ep.actions) + 1 == want.length + 1
            flags = ep.infos["is_success"]
            assert len(flags) == want.length + 1 and flags[-1] == want.success and not flags[:-1].any()


def foreign_dataset(root, dataset_id, data_format, with_infos=True, rng=None):
    """A dataset written by Minari's storage layer directly (no uges attributes), optionally arrow."""
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    rng = rng or np.random.default_rng(0)
    env = gym.make("uges/Monolith-v0")
    (root / dataset_id / "data").mkdir(parents=True)
    storage = MinariStorage.new(root / dataset_id / "data", observation_space=env.observation_space,
                                action_space=env.action_space, env_spec=env.spec, data_format=data_format)
    env.close()
    buffers, truth = [], []
    for i in range(5):
        t = 4 + i
        success = i % 2 == 0
        rewards = np.zeros(t)
        rewards[-1] = float(success)
        infos = {"is_success": np.array([False] * t + [success]), "distance": rng.random(t + 1)}
        if data_format == "arrow":  # minari 0.5.4's arrow reader fails on scalar infos (shape b'')
            infos = {k: v[:, None] for k, v in infos.items()}
        buffers.append(EpisodeBuffer(id=i, observations=rng.normal(size=(t + 1, 7)).astype(np.float32),
                                     actions=rng.integers(0, 4, t), rewards=rewards,
                                     terminations=np.array([False] * (t - 1) + [success]),
                                     truncations=np.array([False] * (t - 1) + [not success]),
                                     infos=infos if with_infos else None))
        truth.append((t, success, rewards.sum()))
    storage.update_episodes(buffers)
    storage.update_metadata({"dataset_id": dataset_id})
    return truth


@pytest.mark.parametrize("data_format", ["hdf5", "arrow"])
def test_foreign_dataset_success_from_infos(minari_root, data_format):
    if data_format == "arrow":
        pytest.importorskip("pyarrow", reason="the arrow extra (pyarrow) is not installed")
    truth = foreign_dataset(minari_root, "foreign-v0", data_format)
    ds = open_dataset(minari_root / "foreign-v0")
    stats = ds.stats()
    assert stats.episodes == 5 and stats.steps == sum(t for t, _, _ in truth)
    assert stats.successful == sum(s for _, s, _ in truth) == 3
    assert stats.mean_return == pytest.approx(0.6)
    eps = list(ds.iter_episodes())
    assert [e.length for e in eps] == [t for t, _, _ in truth]
    assert [e.success for e in eps] == [s for _, s, _ in truth]


def test_no_success_information_is_undefined_not_success(minari_root):
    foreign_dataset(minari_root, "bare-v0", "hdf5", with_infos=False)
    stats = open_dataset(minari_root / "bare-v0").stats()
    assert stats.successful == 0 and stats.success_undefined == 5
    assert stats.mean_return == pytest.approx(0.6)  # still from the rewards


def test_arrow_without_pyarrow_is_one_line(minari_root, monkeypatch):
    pytest.importorskip("pyarrow", reason="writing the arrow dataset needs pyarrow")
    foreign_dataset(minari_root, "arrowed-v0", "arrow")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "pyarrow" else real(n, *a))
    with pytest.raises(UgesError, match=r"arrow-format Minari dataset; reading it needs pyarrow: "
                                        r"pip install 'uges\[arrow\]'") as e:
        open_dataset(minari_root / "arrowed-v0")
    assert "\n" not in str(e.value)
    assert os.path.isdir(minari_root / "arrowed-v0")


def test_info_mix_and_train_find_datasets_in_the_minari_root(minari_root, rng, tmp_path):
    import minari
    from typer.testing import CliRunner

    from uges_cli.cli import app
    from uges_cli.run.run_dir import RunDir, resolve_dataset

    two_uges_datasets(minari_root, rng)
    minari.combine_datasets([minari.load_dataset("random-v0"), minari.load_dataset("scripted-v0")],
                            new_dataset_id="combined-v0")
    write_synthetic(minari_root / "shared" / "expert-v1", [make_episode(rng, 3)])  # a namespaced id
    run = RunDir(tmp_path / "run")
    assert resolve_dataset("combined-v0", run) == minari_root / "combined-v0"
    assert resolve_dataset("shared/expert", run) == minari_root / "shared" / "expert-v1"  # highest version
    assert resolve_dataset("shared/expert-v1", None) == minari_root / "shared" / "expert-v1"
    r = CliRunner().invoke(app, ["info", "combined-v0"])
    assert r.exit_code == 0, r.output
    assert "6" in r.output  # 6 successful of 10, from the infos Minari kept
    r = CliRunner().invoke(app, ["info", "nothing-v3"])
    assert r.exit_code == 1 and "MINARI_DATASETS_PATH" in r.output


def test_success_rule_is_undefined_for_a_dense_task_without_a_threshold():
    from uges_cli.rollout.core import SuccessRule

    assert SuccessRule()(123.0, {}, True) is None  # complete, but nothing says it succeeded
    assert SuccessRule()(0.0, {"is_success": True}, False) is True  # a sparse task's own flag
    assert SuccessRule(10.0)(12.0, {}, True) is True and SuccessRule(10.0)(9.0, {}, True) is False


def test_per_step_env_infos_are_stored_and_survive_minari_combine(minari_root, tmp_path):
    """Monolith's `distance` is kept per step (T+1, as Minari keeps infos), read by Minari and kept by combine."""
    import minari
    from typer.testing import CliRunner

    from uges_cli.cli import app

    rd = tmp_path / "run"
    for policy, seed in (("random", "0"), ("scripted", "0"), ("scripted", "1")):
        r = CliRunner().invoke(app, ["collect", "--policy", policy, "--episodes", "3", "--seed", seed,
                                     "--name", f"{policy}{seed}", "--run-dir", str(rd)])
        assert r.exit_code == 0, r.output
    ds = open_dataset(rd / "datasets" / "random0-v0")
    env = gym.make(ds.env_spec)
    for ep, meta, mine in zip(minari.MinariDataset(rd / "datasets" / "random0-v0" / "data").iterate_episodes(),
                              ds.episode_metadata(), ds.iter_episodes()):
        distance = ep.infos["distance"]
        assert distance.shape == (len(ep.actions) + 1,) and np.isfinite(distance).all()
        np.testing.assert_array_equal(mine.infos["distance"], distance)  # uges reads them back too
        _, info = env.reset(seed=int(meta["seed"]))  # the env's own infos, replayed from the stored actions
        truth = [info["distance"]] + [env.step(a)[4]["distance"] for a in ep.actions]
        np.testing.assert_array_equal(distance, np.asarray(truth))
    env.close()

    # `uges mix` carries them on, and Minari's own combine keeps them
    r = CliRunner().invoke(app, ["mix", "--soa", "scripted1", "--expert", "scripted0", "--ratio", "1:1",
                                 "--run-dir", str(rd)])
    assert r.exit_code == 0, r.output
    mixed = next(open_dataset(rd / "datasets" / "mix-v0").iter_episodes())
    assert mixed.infos["distance"].shape == (mixed.length + 1,)
    import shutil
    for name in ("random0-v0", "mix-v0"):
        shutil.copytree(rd / "datasets" / name, minari_root / name)
    combined = minari.combine_datasets([minari.load_dataset("random0-v0"), minari.load_dataset("mix-v0")],
                                       new_dataset_id="both-v0")
    for ep in combined.iterate_episodes():
        assert ep.infos["distance"].shape == (len(ep.actions) + 1,) and "is_success" in ep.infos
    assert open_dataset(minari_root / "both-v0").stats().successful == open_dataset(
        rd / "datasets" / "random0-v0").stats().successful + open_dataset(rd / "datasets" / "mix-v0").stats().successful
