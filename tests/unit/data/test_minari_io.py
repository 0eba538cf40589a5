"""Writing and reading Minari datasets: lossless round trips, labels, atomicity, bad files."""

import json

import gymnasium as gym
import minari
import numpy as np
import pytest
from conftest import make_episode, write_synthetic

from uges_cli.data.minari_ids import dataset_id_for
from uges_cli.data.minari_read import open_dataset
from uges_cli.errors import UgesError


def _assert_same(ep, data):
    np.testing.assert_array_equal(ep.observations, data.observations)
    np.testing.assert_array_equal(ep.actions, data.actions)
    np.testing.assert_array_equal(ep.rewards, data.rewards)
    np.testing.assert_array_equal(ep.terminations, data.terminations)
    np.testing.assert_array_equal(ep.truncations, data.truncations)


def test_round_trip_through_minari_load_dataset(tmp_path, rng, monkeypatch):
    eps = [make_episode(rng, n, terminated=n % 2 == 0, success=n % 3 == 0) for n in (3, 1, 7, 4)]
    digest, stats = write_synthetic(tmp_path / "scripted-v0", eps)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = minari.load_dataset("scripted-v0")
    assert ds.total_episodes == 4 and ds.total_steps == 15
    for ep, data in zip(eps, ds.iterate_episodes()):
        _assert_same(ep, data)
    assert stats.successful == sum(e.success for e in eps)
    assert digest.startswith("sha256:")
    assert "scripted-v0" in minari.list_local_datasets()


def test_images_are_stored_lossless(tmp_path, rng):
    space = gym.spaces.Box(0, 255, (1, 48, 48), np.uint8)
    eps = [make_episode(rng, 5, obs_shape=(1, 48, 48), obs_dtype=np.uint8) for _ in range(2)]
    write_synthetic(tmp_path / "depth-v0", eps, obs_space=space)
    ds = minari.MinariDataset(tmp_path / "depth-v0" / "data")
    for ep, data in zip(eps, ds.iterate_episodes()):
        assert data.observations.dtype == np.uint8
        np.testing.assert_array_equal(ep.observations, data.observations)  # JPEG would change pixels


def test_reader_returns_labels_and_metadata(tmp_path, rng):
    eps = [make_episode(rng, 2, source="soa", success=False), make_episode(rng, 3, source="human")]
    eps[1].extra["role"] = "expert"
    write_synthetic(tmp_path / "m-v0", eps, author="alice", ref_min_score=0.1, ref_max_score=1.0,
                    uges_metadata={"seed": 7})
    r = open_dataset(tmp_path / "m-v0")
    back = list(r.iter_episodes())
    assert [e.source for e in back] == ["soa", "human"]
    assert [e.success for e in back] == [False, True]
    assert back[1].extra["role"] == "expert"
    for ep, b in zip(eps, back):
        _assert_same(ep, b)
    assert r.env_id == "uges/Monolith-v0"
    assert r.metadata["ref_max_score"] == 1.0 and r.metadata["author"] == ["alice"]
    assert r.uges["seed"] == 7
    s = r.stats()
    assert (s.episodes, s.steps, s.successful) == (2, 5, 1)
    assert s.sources["soa"].episodes == 1 and s.sources["human"].steps == 3


def test_content_hash_depends_on_content_only(tmp_path):
    a = [make_episode(np.random.default_rng(1), 4)]
    b = [make_episode(np.random.default_rng(1), 4)]
    c = [make_episode(np.random.default_rng(2), 4)]
    ha, _ = write_synthetic(tmp_path / "a-v0", a)
    hb, _ = write_synthetic(tmp_path / "b-v0", b)
    hc, _ = write_synthetic(tmp_path / "c-v0", c)
    assert ha == hb != hc


def test_existing_dataset_is_kept_without_force(tmp_path, rng):
    write_synthetic(tmp_path / "d-v0", [make_episode(rng, 3)])
    before = open_dataset(tmp_path / "d-v0").content_hash
    with pytest.raises(UgesError, match="already exists"):
        write_synthetic(tmp_path / "d-v0", [make_episode(rng, 5)])
    assert open_dataset(tmp_path / "d-v0").content_hash == before
    write_synthetic(tmp_path / "d-v0", [make_episode(rng, 5)], force=True)
    assert open_dataset(tmp_path / "d-v0").total_steps == 5


def test_failure_while_writing_leaves_nothing(tmp_path, rng):
    def episodes():
        yield make_episode(rng, 3)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_synthetic(tmp_path / "x-v0", episodes())
    assert list(tmp_path.iterdir()) == []


def test_corrupt_and_missing_datasets_give_clear_errors(tmp_path, rng):
    with pytest.raises(UgesError, match="no dataset"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UgesError, match="not a Minari dataset"):
        open_dataset(tmp_path / "empty")
    write_synthetic(tmp_path / "bad-v0", [make_episode(rng, 3)])
    (tmp_path / "bad-v0" / "data" / "main_data.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(UgesError, match="not a readable Minari dataset"):
        open_dataset(tmp_path / "bad-v0")
    write_synthetic(tmp_path / "badjson-v0", [make_episode(rng, 3)])
    (tmp_path / "badjson-v0" / "data" / "metadata.json").write_text("{oops")
    with pytest.raises(UgesError, match="not a readable Minari dataset"):
        open_dataset(tmp_path / "badjson-v0")


def test_dataset_ids():
    assert dataset_id_for("scripted") == "scripted-v0"
    assert dataset_id_for("mix-v3") == "mix-v3"
    for bad in ("", "a b", "../x", "-x", "a.b"):
        with pytest.raises(UgesError):
            dataset_id_for(bad)


def test_metadata_is_plain_json(tmp_path, rng):
    write_synthetic(tmp_path / "j-v0", [make_episode(rng, 3)])
    meta = json.loads((tmp_path / "j-v0" / "data" / "metadata.json").read_text())
    assert meta["dataset_id"] == "j-v0" and meta["uges"]["stats"]["episodes"] == 1
    assert meta["jpeg_encoding"] is False
