"""uges' direct HDF5 reader and writer against Minari's and h5py's own: the same files, the same values."""

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from conftest import make_episode, write_synthetic

import uges_cli.data.minari_write as minari_write
from uges_cli.data.minari_read import AttributeReader, open_dataset
from uges_cli.data.replay import ReplayData
from uges_cli.data.transitions import flatten, read_flat_of


def _episodes(rng, obs_shape=(7,), obs_dtype=np.float32):
    eps = [make_episode(rng, n, obs_shape=obs_shape, obs_dtype=obs_dtype, terminated=n % 2 == 0,
                        source="soa" if n % 3 else "human", success=n % 4 != 1) for n in (5, 1, 9, 4, 12)]
    eps[0].seed, eps[2].seed = 11, 2**40  # a seed beyond int32
    eps[1].success = None  # undefined success: no attribute, no is_success
    eps[2].extra = {"role": "soa", "origin": "src-v0", "origin_episode": 3, "weight": 0.5, "flag": True}
    eps[3].extra = {"source": "relabelled"}  # an extra that repeats a label replaces it
    eps[4].infos = {"distance": rng.normal(size=13), "contacts": np.arange(13, dtype=np.int32)}
    return eps


def _minari_only(monkeypatch):
    monkeypatch.setattr(minari_write, "_fast_writable", lambda ep: False)


def _h5_items(path):
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            attrs = {k: v for k, v in obj.attrs.items()}
            out[name] = (obj[()] if isinstance(obj, h5py.Dataset) else None, attrs,
                         obj.dtype if isinstance(obj, h5py.Dataset) else None)
        f.visititems(visit)
    return out


def test_the_direct_writer_writes_minaris_file_byte_for_byte(tmp_path, rng, monkeypatch):
    eps = _episodes(rng)
    write_synthetic(tmp_path / "direct-v0", eps)
    with monkeypatch.context() as m:
        _minari_only(m)
        write_synthetic(tmp_path / "minari-v0", eps)
    direct, own = (tmp_path / d / "data" for d in ("direct-v0", "minari-v0"))
    assert (direct / "main_data.hdf5").read_bytes() == (own / "main_data.hdf5").read_bytes()
    meta = [open_dataset(tmp_path / d).metadata for d in ("direct-v0", "minari-v0")]
    for m in meta:
        m.pop("dataset_id")
    assert meta[0] == meta[1]  # dataset_size and totals included


def test_large_arrays_are_one_chunk_and_read_back_the_same(tmp_path, rng, monkeypatch):
    space = gym.spaces.Box(0, 255, (1, 48, 48), np.uint8)
    eps = _episodes(rng, obs_shape=(1, 48, 48), obs_dtype=np.uint8)
    write_synthetic(tmp_path / "direct-v0", eps, obs_space=space)
    with monkeypatch.context() as m:
        _minari_only(m)
        write_synthetic(tmp_path / "minari-v0", eps, obs_space=space)
    a, b = (_h5_items(tmp_path / d / "data" / "main_data.hdf5") for d in ("direct-v0", "minari-v0"))
    assert a.keys() == b.keys()
    for key in a:
        (xa, aa, da), (xb, ab, db) = a[key], b[key]
        assert da == db and aa.keys() == ab.keys(), key
        assert all(np.array_equal(aa[k], ab[k]) for k in aa), key
        assert xa is None or np.array_equal(xa, xb), key
    with h5py.File(tmp_path / "direct-v0" / "data" / "main_data.hdf5", "r") as f:
        obs = f["episode_2/observations"]
        assert obs.chunks == obs.shape == (10, 1, 48, 48) and obs.maxshape == (None, 1, 48, 48)
    ds = minari.MinariDataset(tmp_path / "direct-v0" / "data")  # Minari reads it as its own
    for ep, data in zip(eps, ds.iterate_episodes()):
        np.testing.assert_array_equal(ep.observations, data.observations)
        np.testing.assert_array_equal(ep.actions, data.actions)


@pytest.mark.parametrize("value", ["soa", "ünï", True, False, 7, 2**40, -3, 0.25, np.float32(1.5),
                                   np.int16(4), b"raw", np.bytes_(b"fixed"), np.arange(3), np.array([], float)])
def test_attribute_reader_reads_what_h5py_reads(tmp_path, value):
    with h5py.File(tmp_path / "a.h5", "w") as f:
        for i in range(3):  # the same name again: the reader's cached type is reused and checked
            f.create_group(f"g{i}").attrs["x"] = value if i != 1 else "another type"
        f.create_group("empty").attrs["x"] = h5py.Empty("f8")
    reader = AttributeReader()
    with h5py.File(tmp_path / "a.h5", "r") as f:
        for name in ("g0", "g1", "g2", "empty"):
            want = f[name].attrs["x"]
            got = reader.all(f[name].id)["x"]
            if isinstance(want, np.ndarray):
                assert isinstance(got, np.ndarray) and got.dtype == want.dtype and np.array_equal(got, want)
            elif isinstance(want, h5py.Empty):
                assert isinstance(got, h5py.Empty)
            else:
                plain = want.decode() if isinstance(want, bytes) else want.item() if hasattr(want, "item") else want
                assert got == plain and type(got) is type(plain), (got, plain)
            assert reader.get(f[name].id, b"missing", "default") == "default"


def test_direct_episode_reading_matches_minaris(tmp_path, rng):
    eps = _episodes(rng)
    write_synthetic(tmp_path / "d-v0", eps)
    reader = open_dataset(tmp_path / "d-v0")
    ours = reader._read_raw([4, 0, 2])
    theirs = list(reader._storage.get_episodes([4, 0, 2]))
    for a, b in zip(ours, theirs):
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
        assert a["infos"].keys() == b["infos"].keys()
        for key in a["infos"]:
            assert a["infos"][key].dtype == b["infos"][key].dtype
            np.testing.assert_array_equal(a["infos"][key], b["infos"][key])
    back = list(reader.iter_episodes())
    assert [e.source for e in back] == ["soa", "soa", "human", "relabelled", "human"]
    assert [e.success for e in back] == [False, None, False, True, True]
    assert back[2].extra == {"role": "soa", "origin": "src-v0", "origin_episode": 3, "weight": 0.5, "flag": True}
    assert back[2].seed == 2**40


def test_one_pass_load_gives_what_the_episode_path_gives(tmp_path, rng):
    eps = _episodes(rng)
    eps[0].extra["role"] = "expert"
    write_synthetic(tmp_path / "d-v0", eps)
    data = ReplayData.from_dataset(tmp_path / "d-v0")
    ref = flatten(open_dataset(tmp_path / "d-v0").iter_episodes())
    for k in ("observations", "obs_index", "actions", "rewards", "terminated", "truncated", "episode", "source"):
        a, b = getattr(ref, k), getattr(data.transitions, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert data.roles.how == "episode role (from uges mix)"
    assert data.roles.expert.tolist() == list(range(5)) and data.roles.unassigned == len(ref) - 5 - 9


def test_counts_that_disagree_with_metadata_fall_back_to_reading_episodes(tmp_path, rng):
    import json

    eps = _episodes(rng)
    write_synthetic(tmp_path / "d-v0", eps)
    meta_file = tmp_path / "d-v0" / "data" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["total_steps"] += 3  # a hand-edited count: the one-pass reader declines, the data still loads
    meta_file.write_text(json.dumps(meta))
    assert read_flat_of(open_dataset(tmp_path / "d-v0")) is None
    data = ReplayData.from_dataset(tmp_path / "d-v0")
    assert data.n == sum(e.length for e in eps)
