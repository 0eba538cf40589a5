"""A real uges run with labelled Monolith data, exported as a LeRobot dataset: shared by tests/cli and tests/lerobot."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app


def uges(*args):
    """``uges ARGS`` through CliRunner (a failure shows its output)."""
    r = CliRunner().invoke(app, [str(a) for a in args])
    return r


@pytest.fixture(scope="module")
def labelled_run(tmp_path_factory):
    """A run with ``ops``: 4 Monolith episodes by the modelled operators (each episode's operator label)."""
    run = tmp_path_factory.mktemp("lerobot") / "run"
    r = uges("collect", "--policy", "human-model", "--episodes", "4", "--seed", "3", "--name", "ops",
             "--run-dir", run)
    assert r.exit_code == 0, r.output
    return run


@pytest.fixture(scope="module")
def exported(labelled_run):
    """``ops`` exported with ``uges export-dataset --format lerobot``: the folder."""
    out = labelled_run.parent / "ops-lerobot"
    r = uges("export-dataset", "ops", "--format", "lerobot", "--out", out, "--run-dir", labelled_run)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == str(out)
    return out


def strip_feature(folder, *keys):
    """Remove frame features ``keys`` from a LeRobot folder written by uges (its data file and info.json)."""
    import pyarrow.parquet as pq

    f = folder / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(f)
    pq.write_table(table.drop_columns(list(keys)), f)
    info = json.loads((folder / "meta" / "info.json").read_text())
    for k in keys:
        del info["features"][k]
    (folder / "meta" / "info.json").write_text(json.dumps(info))


def same_episodes(a, b, *, final_obs=True):
    """Two lists of uges episodes hold the same arrays (rewards as float32, as LeRobot stores them)."""
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b)):
        n = x.length
        assert y.length == n, f"episode {k}"
        obs = slice(None) if final_obs else slice(0, n)
        np.testing.assert_array_equal(x.observations[obs], y.observations[obs], err_msg=f"episode {k}")
        np.testing.assert_array_equal(x.actions, y.actions, err_msg=f"episode {k}")
        np.testing.assert_array_equal(x.rewards.astype(np.float32), y.rewards.astype(np.float32))
