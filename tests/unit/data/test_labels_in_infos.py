"""Labels that survive Minari's own tools: source, role and operator kept in per-step infos."""

import h5py
import minari
import numpy as np
import pytest
from conftest import make_episode, write_synthetic
from typer.testing import CliRunner

import uges_cli.data.dataset_facts as dataset_facts
import uges_cli.data.replay as replay
from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset
from uges_cli.data.replay import ReplayData


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "datasets"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def labelled(rng):
    """A mix-like dataset (roles) and human data whose operator's name is not ASCII."""
    mix = [make_episode(rng, 3 + i, source="random" if i < 3 else "scripted", success=i % 2 == 0) for i in range(5)]
    for i, ep in enumerate(mix):
        ep.extra = {"role": "soa" if i < 3 else "expert", "origin": "soa-v0"}
    human = [make_episode(rng, 4, source="human") for _ in range(2)]
    for ep in human:
        ep.extra = {"operator": "Zoë Ødegård"}
    return mix, human


def labels(metas):
    return [(m.get("source"), m.get("role"), m.get("operator")) for m in metas]


def test_labels_are_infos_too_and_survive_minari_combine(minari_root, rng, monkeypatch):
    mix, human = labelled(rng)
    write_synthetic(minari_root / "mix-v0", mix, algorithm_name="mix")
    write_synthetic(minari_root / "human-v0", human, algorithm_name="human")
    before = labels(open_dataset(minari_root / "mix-v0").episode_metadata() +
                    open_dataset(minari_root / "human-v0").episode_metadata())
    assert before[0] == ("random", "soa", None) and before[-1] == ("human", None, "Zoë Ødegård")

    minari.combine_datasets([minari.load_dataset("mix-v0"), minari.load_dataset("human-v0")], "both-v0")
    with h5py.File(minari_root / "both-v0" / "data" / "main_data.hdf5", "r") as f:
        assert "source" not in f["episode_0"].attrs  # Minari dropped the attributes...
        np.testing.assert_array_equal(f["episode_0/infos/uges_role"][()], [b"soa"] * 4)  # ...not the infos
    ds = open_dataset(minari_root / "both-v0")
    assert labels(ds.episode_metadata()) == before
    assert ds.lost_labels_hint() is None and ds.combined_from == ["mix-v0", "human-v0"]
    assert [e.extra.get("role") for e in ds.iter_episodes()] == [b for _, b, _ in before]
    assert sorted(ds.stats().sources) == ["human", "random", "scripted"]

    fast = ReplayData.from_dataset(minari_root / "both-v0")
    monkeypatch.setattr(replay, "read_flat_of", lambda reader: None)  # the episode-by-episode path
    slow = ReplayData.from_dataset(minari_root / "both-v0")
    for data in (fast, slow):  # the mix's episodes 0-2 are SOA, 3-4 expert; the human ones have no role
        assert [len(data.roles.soa), len(data.roles.expert)] == [3 + 4 + 5, 6 + 7]
        assert data.roles.unassigned == 2 * 4 and data.transitions.source_names == ["random", "scripted", "human"]


def test_a_copy_writes_its_own_labels_not_the_sources(minari_root, rng, tmp_path):
    """An import relabels: its infos follow the new label, the mix's role is not carried over."""
    mix, _ = labelled(rng)
    write_synthetic(minari_root / "mix-v0", mix, algorithm_name="mix")
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["collect", "--import", "mix-v0", "--label", "human", "--name", "again",
                                 "--run-dir", str(run)])
    assert r.exit_code == 0, r.output
    with h5py.File(run / "datasets" / "again-v0" / "data" / "main_data.hdf5", "r") as f:
        infos = f["episode_3/infos"]
        assert set(infos) == {"is_success", "uges_source"}
        np.testing.assert_array_equal(infos["uges_source"][()], [b"human"] * 7)


def test_a_combine_of_data_written_before_the_label_infos_says_how_to_relabel(minari_root, rng, monkeypatch):
    mix, _ = labelled(rng)
    with monkeypatch.context() as m:
        m.setattr(dataset_facts, "label_infos", lambda ep: {})  # what older uges wrote
        write_synthetic(minari_root / "old-v0", mix, algorithm_name="mix")
    write_synthetic(minari_root / "new-v0", [make_episode(rng, 3, source="soa")], algorithm_name="soa")
    minari.combine_datasets([minari.load_dataset("old-v0"), minari.load_dataset("new-v0")], "both-v0")
    hint = open_dataset(minari_root / "both-v0").lost_labels_hint()
    assert hint.startswith("5 of 6 episodes have no source or role: `minari combine` made both-v0 from "
                           "old-v0, new-v0") and "`uges mix` for a mix" in hint and "\n" not in hint
    assert open_dataset(minari_root / "old-v0").lost_labels_hint() is None  # its attributes still say


def test_the_disk_reservation_covers_a_chunk_of_labelled_episodes(tmp_path, rng):
    """The worst case of the labels: all three on every episode (a mix's human data)."""
    from uges_cli.data.minari_write import WRITE_CHUNK
    from uges_cli.storage.space import hdf5_room

    eps = [make_episode(rng, 60, source="human") for _ in range(WRITE_CHUNK)]
    for ep in eps:
        ep.extra = {"role": "expert", "operator": "alice"}
        ep.infos = {"distance": rng.normal(size=61)}
    write_synthetic(tmp_path / "labelled-v0", eps)
    raw = sum(ep.observations.nbytes + ep.actions.nbytes + 10 * ep.length for ep in eps)  # as write_dataset counts
    written = (tmp_path / "labelled-v0" / "data" / "main_data.hdf5").stat().st_size
    assert written < 0.9 * hdf5_room(raw, len(eps))
