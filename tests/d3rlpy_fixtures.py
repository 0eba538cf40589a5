"""A real ``uges mix`` for the d3rlpy bridge's tests, in and out of d3rlpy's venv (tests/d3rlpy)."""

import minari
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app


@pytest.fixture(scope="module")
def mix_run(tmp_path_factory):
    """A real ``uges mix`` (random SOA, scripted expert, unsuccessful kept): 9 episodes."""
    run = tmp_path_factory.mktemp("d3rlpy") / "run"
    for args in (["collect", "--policy", "random", "--successful", "3", "--seed", "1", "--name", "soa"],
                 ["collect", "--policy", "scripted", "--successful", "2", "--seed", "2", "--name", "expert"],
                 ["mix", "--soa", "soa", "--expert", "expert", "--ratio", "2:1", "--include-unsuccessful"]):
        r = CliRunner().invoke(app, [*args, "--run-dir", str(run)])
        assert r.exit_code == 0, r.output
    return run


def minari_episodes(path):
    return list(minari.MinariDataset(path / "data").iterate_episodes())
