"""The run directory: dataset lookup by name, id and path; names that would escape it; the manifest."""

import json

import pytest
from conftest import make_episode, write_synthetic

from uges_cli.errors import UgesError, UsageError
from uges_cli.run.run_dir import RunDir, resolve_dataset


def test_resolve_by_name_id_and_path(tmp_path, rng):
    run = RunDir(tmp_path)
    for ds_id in ("soa-v0", "soa-v2", "human-v0"):
        write_synthetic(run.datasets_dir / ds_id, [make_episode(rng, 2)])
    assert resolve_dataset("soa", run).name == "soa-v2"  # highest version
    assert resolve_dataset("soa-v0", run).name == "soa-v0"
    assert resolve_dataset(str(run.datasets_dir / "human-v0"), None).name == "human-v0"
    assert resolve_dataset(str(run.datasets_dir / "human-v0" / "data"), None).name == "human-v0"
    assert resolve_dataset(str(run.datasets_dir / "soa"), None).name == "soa-v2"
    with pytest.raises(UgesError, match="datasets there: human-v0, soa-v0, soa-v2"):
        resolve_dataset("nope", run)
    assert run.dataset_ids() == ["human-v0", "soa-v0", "soa-v2"]


def test_manifest_appends_entries(tmp_path):
    run = RunDir(tmp_path / "r")
    run.record("collect", seed=1)
    run.record("mix", seed=2)
    m = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert [e["command"] for e in m["entries"]] == ["collect", "mix"]
    assert m["entries"][1]["seed"] == 2 and "argv" in m["entries"][0] and "versions" in m["entries"][0]


def test_run_dir_that_is_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(UgesError, match="not a folder"):
        RunDir(tmp_path / "f")


def test_run_places_refuse_escaping_names(tmp_path):
    run = RunDir(tmp_path / "run")
    assert run.train_dir("naive-s0") == tmp_path / "run" / "train" / "naive-s0"
    assert run.dataset_path("mix") == tmp_path / "run" / "datasets" / "mix-v0"
    for bad in ("../../escape", "a/b", str(tmp_path / "abs"), "", "..", "a//b", "a/../b", "a/"):
        for place in (run.train_dir, run.agent_dir, run.dataset_path):
            if bad == "a/b" and place == run.dataset_path:
                continue  # a Minari namespace: datasets/a/b-v0 (each part checked)
            with pytest.raises(UsageError):
                place(bad)
    assert run.dataset_path("a/b") == tmp_path / "run" / "datasets" / "a" / "b-v0"
    assert not (tmp_path / "run").exists() and not (tmp_path / "escape").exists()


@pytest.mark.parametrize("content", [b"{not json", b"\x89PNG\r\n\x1a\n\x00", b"[1, 2]", b'{"entries": 3}'])
def test_prepare_to_write_refuses_a_damaged_manifest_before_writing(tmp_path, content):
    (tmp_path / "manifest.json").write_bytes(content)
    with pytest.raises(UgesError, match=r"manifest \S*manifest\.json( is | holds |: )") as info:
        RunDir(tmp_path).prepare_to_write()
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]
    assert (tmp_path / "manifest.json").read_bytes() == content
