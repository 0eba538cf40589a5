"""The run directory: dataset lookup by name, id and path; the manifest."""

import json

import pytest
from conftest import make_episode, write_synthetic

from uges_cli.errors import UgesError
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
