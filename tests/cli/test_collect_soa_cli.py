"""`uges collect --policy soa` through typer's CliRunner: train, reuse, collect, bad input.

Training here uses a tiny QR-DQN (the CLI's defaults are the authors' network,
which takes tens of seconds): the test swaps in a SOAConfig with small defaults.
"""

import json
from dataclasses import dataclass

import pytest
from typer.testing import CliRunner

import uges_cli.agents.qrdqn_online as qrdqn_online
from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@dataclass
class TinySOAConfig(qrdqn_online.SOAConfig):
    n_quantiles: int = 16
    hidden_sizes: tuple = (64, 64)
    batch_size: int = 64
    update_every: int = 2
    learning_starts: int = 500
    buffer_size: int = 10_000
    target_update_interval: int = 100
    exploration_steps: int = 2_000
    min_updates: int = 50
    eval_every: int = 500
    snapshots_per_eval: int = 4
    eval_episodes: int = 50
    confirm_episodes: int = 50
    tolerance: float = 0.4
    agent_steps: int = 20_000


@pytest.fixture(scope="module")
def soa_run(tmp_path_factory):
    """A run directory in which `uges collect --policy soa` trained an agent and collected 20 successes."""
    rd = tmp_path_factory.mktemp("run")
    mp = pytest.MonkeyPatch()
    mp.setattr(qrdqn_online, "SOAConfig", TinySOAConfig)
    try:
        r = run("collect", "--policy", "soa", "--successful", "20", "--seed", "1", "--run-dir", rd)
    finally:
        mp.undo()
    assert r.exit_code == 0, r.output
    return rd, r


def test_trains_then_collects_a_labelled_dataset(soa_run):
    rd, r = soa_run
    path = r.stdout.strip().splitlines()[-1]
    assert path.endswith("datasets/soa-v0")
    assert "trained the agent" in r.output
    ds = open_dataset(path)
    assert ds.metadata["algorithm_name"] == "soa"
    st = ds.stats()
    assert st.successful == 20 and set(st.sources) == {"soa"}
    assert all(m["source"] == "soa" for m in ds.episode_metadata())
    agent = ds.uges["soa_agent"]
    assert agent["path"] == "agents/soa/agent.pt" and agent["how"] == "trained"
    assert agent["target"] == 0.6 and agent["optimal"] == 1.0 and "scripted" in agent["optimal_means"]
    assert 0.6 <= agent["measured_success"] <= 1.0 and agent["sha256"].startswith("sha256:")
    assert ds.uges["source_policy"] == "soa" and ds.uges["seed"] == 1
    assert (rd / "agents" / "soa" / "agent.pt").is_file() and (rd / "agents" / "soa" / "config.json").is_file()
    entry = json.loads((rd / "manifest.json").read_text())["entries"][-1]
    assert entry["soa_agent"]["measured_success"] == agent["measured_success"]


def test_reuses_a_matching_agent_and_refuses_another_setup(soa_run):
    rd, _ = soa_run
    before = (rd / "agents" / "soa" / "agent.pt").read_bytes()
    r = run("collect", "--policy", "soa", "--episodes", "5", "--name", "soa-again", "--seed", "2", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    assert "reused the agent" in r.output
    assert open_dataset(r.stdout.strip().splitlines()[-1]).uges["soa_agent"]["how"] == "reused"
    assert (rd / "agents" / "soa" / "agent.pt").read_bytes() == before
    # same folder, another target or observation mode: a one-line error, nothing written
    for extra, what in ((["--target", "0.5"], "target 0.6 there, 0.5 now"), (["--obs", "depth"], "obs state there")):
        r = run("collect", "--policy", "soa", "--episodes", "5", "--name", "nope", *extra, "--run-dir", rd)
        assert r.exit_code == 1, r.output
        assert what in r.output and "--agent-name" in r.output
        assert r.output.count("error:") == 1
        assert not (rd / "datasets" / "nope-v0").exists()


def test_agent_path_skips_training(soa_run, tmp_path):
    rd, _ = soa_run
    r = run("collect", "--policy", "soa", "--agent", rd / "agents" / "soa", "--episodes", "4",
            "--run-dir", tmp_path / "other")
    assert r.exit_code == 0, r.output
    meta = open_dataset(r.stdout.strip().splitlines()[-1]).uges["soa_agent"]
    assert meta["how"] == "given (--agent)" and meta["path"] == str((rd / "agents" / "soa" / "agent.pt").absolute())
    assert not (tmp_path / "other" / "agents").exists()


def test_agent_for_another_observation_mode(soa_run, tmp_path):
    rd, _ = soa_run
    r = run("collect", "--policy", "soa", "--agent", rd / "agents" / "soa" / "agent.pt", "--obs", "depth",
            "--episodes", "2", "--run-dir", tmp_path)
    assert r.exit_code == 1
    assert "obs=state" in r.output and "obs=depth" in r.output and r.output.count("error:") == 1
    assert not (tmp_path / "datasets" / "soa-v0").exists()


@pytest.mark.parametrize("target", ["0", "-0.5", "1.5", "nan"])
def test_target_outside_unit_interval_exits_2(target, tmp_path):
    r = run("collect", "--policy", "soa", "--target", target, "--successful", "5", "--run-dir", tmp_path)
    assert r.exit_code == 2 and "--target must be a fraction of optimal in (0, 1]" in r.output
    assert not (tmp_path / "agents").exists() and not (tmp_path / "datasets").exists()


@pytest.mark.parametrize("args, message", [
    (["--policy", "scripted", "--target", "0.6"], "--target: only for --policy soa"),
    (["--policy", "random", "--agent", "x.pt"], "--agent: only for --policy soa"),
    (["--policy", "soa", "--agent", "x.pt", "--agent-steps", "10"], "--agent uses one as it is"),
    (["--policy", "soa", "--agent-steps", "0"], "--agent-steps must be a positive number"),
    (["--policy", "soa", "--optimal", "-1"], "--optimal must be a positive mean return"),
])
def test_bad_soa_options_exit_2(args, message, tmp_path):
    r = run("collect", *args, "--episodes", "3", "--run-dir", tmp_path)
    assert r.exit_code == 2 and message in r.output, r.output


def test_missing_agent_file_exits_1(tmp_path):
    r = run("collect", "--policy", "soa", "--agent", tmp_path / "nothing.pt", "--episodes", "3", "--run-dir", tmp_path)
    assert r.exit_code == 1 and "no agent at" in r.output
    assert not (tmp_path / "datasets").exists()
