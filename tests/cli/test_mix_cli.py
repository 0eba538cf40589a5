"""``uges mix`` through the command line: exit codes, one-line errors, stdout paths, ``info``.

Sources are tiny synthetic Monolith datasets written into the run directory, so
they can be named (``--soa soa``); one test mixes real ``uges collect`` output.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

import uges_cli.envs  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.cli import app
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_read import open_dataset
from uges_cli.data.minari_write import write_dataset

runner = CliRunner()

#: 20 SOA episodes, 15 successful; 8 expert episodes, 6 successful.
SOA_SUCCESS = [i % 4 != 3 for i in range(20)]
EXPERT_SUCCESS = [True, True, False, True, True, False, True, True]


def write_source(dest: Path, success: list[bool], source: str, spaces, env_spec=None) -> Path:
    def episodes():
        for i, ok in enumerate(success):
            n = 2 + i % 3
            obs = np.full((n + 1, *spaces[0].shape), i, dtype=spaces[0].dtype)
            term = np.zeros(n, dtype=bool)
            term[-1] = ok
            trunc = np.zeros(n, dtype=bool)
            trunc[-1] = not ok
            yield Episode(obs, np.arange(n) % 4, term.astype(float), term, trunc, source=source, success=ok)

    write_dataset(dest, episodes(), observation_space=spaces[0], action_space=spaces[1],
                  env_spec=env_spec or gym.spec("uges/Monolith-v0"), algorithm_name=source,
                  description="synthetic test data")
    return dest


@pytest.fixture
def run(tmp_path, spaces):
    write_source(tmp_path / "run" / "datasets" / "soa-v0", SOA_SUCCESS, "soa", spaces)
    write_source(tmp_path / "run" / "datasets" / "human-v0", EXPERT_SUCCESS, "human", spaces)
    return tmp_path / "run"


def uges(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def datasets_in(run: Path) -> list[str]:
    return sorted(p.name for p in (run / "datasets").iterdir())


def assert_refused(result, code: int, *fragments: str) -> None:
    assert result.exit_code == code, result.stderr
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for f in fragments:
        assert f in lines[0], lines[0]


def test_mix_prints_the_path_and_a_summary(run):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--ratio", "5:1", "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    assert r.stdout.splitlines() == [str(run / "datasets" / "mix-v0")]
    assert "mixed mix-v0" in r.stderr and "30:6" not in r.stderr and "15:3" in r.stderr
    ds = open_dataset(run / "datasets" / "mix-v0")
    roles = [e.extra["role"] for e in ds.iter_episodes()]
    assert roles == ["soa"] * 15 + ["expert"] * 3
    entry = json.loads((run / "manifest.json").read_text())["entries"][-1]
    assert entry["command"] == "mix" and entry["outputs"]["dataset"] == "datasets/mix-v0"


def test_info_shows_the_composition(run):
    uges("mix", "--soa", "soa", "--expert", "human", "--ratio", "2:1", "--expert-trajectories", "4", "--run-dir", run)
    r = uges("info", "mix", "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "mix ratio (SOA:expert)" in text and "2:1 asked; 8:4 achieved" in text
    assert "mix soa" in text and "soa-v0: 8 trajectories (8 successful)" in text
    assert "mix expert" in text and "human-v0: 4 trajectories (4 successful)" in text
    assert "seed 0, successful only" in text
    j = json.loads(uges("info", "mix", "--run-dir", run, "--json").stdout)
    assert j["composition"]["sources"]["expert"]["trajectories"] == 4
    assert j["algorithm_name"] == "mix" and j["env_id"] == "uges/Monolith-v0"


def test_minari_reads_the_mix(run, monkeypatch):
    import minari
    from minari.cli import app as minari_app

    uges("mix", "--soa", "soa", "--expert", "human", "--run-dir", run)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(run / "datasets"))
    ds = minari.load_dataset("mix-v0")
    assert ds.total_episodes == 18 and ds.spec.env_spec.id == "uges/Monolith-v0"
    shown = runner.invoke(minari_app, ["show", "mix-v0"])
    assert shown.exit_code == 0 and "mix-v0" in shown.stdout


def test_sweep(run):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--ratio", "2:1",
             "--expert-trajectories", "1,2", "--expert-trajectories", "3", "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    names = ["mix-e1-v0", "mix-e2-v0", "mix-e3-v0"]
    assert r.stdout.splitlines() == [str(run / "datasets" / n) for n in names]
    for k, n in enumerate(names, start=1):
        assert open_dataset(run / "datasets" / n).total_episodes == 3 * k


def test_include_unsuccessful_reports_the_count(run):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--ratio", "1:1", "--include-unsuccessful", "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    c = open_dataset(run / "datasets" / "mix-v0").uges["composition"]
    assert c["include_unsuccessful"] is True
    assert c["sources"]["soa"]["successful"] == c["sources"]["expert"]["successful"] == 6
    unsuccessful = c["sources"]["soa"]["unsuccessful"] + c["sources"]["expert"]["unsuccessful"]
    assert unsuccessful > 0
    total_row = [line for line in r.stderr.splitlines() if "total" in line][0]
    assert f" {unsuccessful} " in total_row


@pytest.mark.parametrize("ratio", ["5:0", "0:1", "-1:5", "5", "a:b", "1.5:1"])
def test_bad_ratio(run, ratio):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--ratio", ratio, "--run-dir", run)
    assert_refused(r, 2, "bad ratio", repr(ratio))
    assert datasets_in(run) == ["human-v0", "soa-v0"]


def test_other_env_or_spaces(run, spaces):
    write_source(run / "datasets" / "cp-v0", [True] * 3, "human", spaces, env_spec=gym.spec("CartPole-v1"))
    r = uges("mix", "--soa", "soa", "--expert", "cp", "--run-dir", run)
    assert_refused(r, 1, "different envs", "soa-v0", "cp-v0", "uges/Monolith-v0", "CartPole-v1")
    write_source(run / "datasets" / "d5-v0", [True] * 3, "human", (spaces[0], gym.spaces.Discrete(5)))
    r = uges("mix", "--soa", "soa", "--expert", "d5", "--run-dir", run)
    assert_refused(r, 1, "different action spaces", "soa-v0", "d5-v0", "Discrete(4)", "Discrete(5)")
    assert datasets_in(run) == ["cp-v0", "d5-v0", "human-v0", "soa-v0"]


def test_too_few_successful(run):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "7", "--ratio", "1:1", "--run-dir", run)
    assert_refused(r, 1, "human-v0", "has 6 successful trajectories, the mix needs 7")
    r = uges("mix", "--soa", "soa", "--expert", "human", "--soa-trajectories", "16", "--ratio", "1:1", "--run-dir", run)
    assert_refused(r, 1, "soa-v0", "has 15 successful trajectories, the mix needs 16")
    assert datasets_in(run) == ["human-v0", "soa-v0"]


def test_empty_or_unsuccessful_source(run, spaces):
    write_source(run / "datasets" / "fails-v0", [False] * 5, "human", spaces)
    r = uges("mix", "--soa", "soa", "--expert", "fails", "--run-dir", run)
    assert_refused(r, 1, "fails-v0", "no successful trajectories (5 episodes)")
    r = uges("mix", "--soa", "nothing", "--expert", "human", "--run-dir", run)
    assert_refused(r, 1, "no dataset 'nothing'")
    assert datasets_in(run) == ["fails-v0", "human-v0", "soa-v0"]


def test_bad_sizes(run):
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "x", "--run-dir", run)
    assert_refused(r, 2, "--expert-trajectories takes whole numbers")
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "3", "--ratio", "3:2", "--run-dir", run)
    assert_refused(r, 2, "multiple of 2")
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "0", "--run-dir", run)
    assert_refused(r, 2, "positive")
    assert datasets_in(run) == ["human-v0", "soa-v0"]


def test_existing_output_needs_force(run):
    assert uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "1", "--run-dir", run).exit_code == 0
    before = (run / "datasets" / "mix-v0" / "data" / "main_data.hdf5").read_bytes()
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "2", "--run-dir", run)
    assert_refused(r, 1, "already exists", "--force")
    assert (run / "datasets" / "mix-v0" / "data" / "main_data.hdf5").read_bytes() == before
    r = uges("mix", "--soa", "soa", "--expert", "human", "--expert-trajectories", "2", "--force", "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    assert open_dataset(run / "datasets" / "mix-v0").total_episodes == 12
    assert not [p for p in (run / "datasets").iterdir() if p.name.startswith(".")]  # no temporaries left


def test_mix_of_collected_data(tmp_path):
    """Real data: scripted (about all successful) and random (about 1 in 5) Monolith episodes."""
    run = tmp_path / "run"
    assert uges("collect", "--policy", "scripted", "--episodes", "10", "--name", "soa", "--run-dir", run).exit_code == 0
    assert uges("collect", "--policy", "random", "--episodes", "20", "--name", "human", "--run-dir", run).exit_code == 0
    assert open_dataset(run / "datasets" / "human-v0").stats().successful >= 1
    r = uges("mix", "--soa", "soa", "--expert", "human", "--ratio", "2:1", "--expert-trajectories", "1",
             "--run-dir", run)
    assert r.exit_code == 0, r.stderr
    eps = list(open_dataset(run / "datasets" / "mix-v0").iter_episodes())
    assert [(e.source, e.extra["role"]) for e in eps] == [("scripted", "soa")] * 2 + [("random", "expert")]
