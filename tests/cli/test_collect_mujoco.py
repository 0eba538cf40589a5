"""`uges collect` on MuJoCo through typer's CliRunner: SAC expert and SOA, the reference, bad input, D4RL import.

Training here uses a tiny SAC (the CLI's defaults are full scale, 1M env steps on
two 256x256 critics): the test swaps in a SACAgentConfig with small defaults and
passes ``--agent-steps 600``. HalfCheetah-v5 keeps its 1000-step episodes.
"""

import json
from dataclasses import dataclass

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage
from typer.testing import CliRunner

import uges_cli.agents.sac_online as sac_online
from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset

runner = CliRunner()
ENV = "HalfCheetah-v5"
AGENT = ("--agent-steps", "600", "--seed", "3")


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@dataclass
class TinySACConfig(sac_online.SACAgentConfig):
    hidden_sizes: tuple = (32, 32)
    batch_size: int = 64
    start_steps: int = 200
    eval_every: int = 200
    eval_episodes: int = 2
    confirm_episodes: int = 2
    random_episodes: int = 2
    log_every: int = 200


@pytest.fixture(autouse=True)
def tiny_sac(monkeypatch):
    monkeypatch.setattr(sac_online, "SACAgentConfig", TinySACConfig)


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    """A run in which `collect --policy expert` trained the SAC agent and collected 2 episodes."""
    rd = tmp_path_factory.mktemp("run")
    mp = pytest.MonkeyPatch()
    mp.setattr(sac_online, "SACAgentConfig", TinySACConfig)
    try:
        r = run("collect", "--env", ENV, "--policy", "expert", "--episodes", "2", *AGENT, "--run-dir", rd)
    finally:
        mp.undo()
    assert r.exit_code == 0, r.output
    return rd, r


def agent_json(rd):
    return json.loads((rd / "agents" / "sac" / "agent.json").read_text())


def test_expert_trains_sac_and_records_the_reference(expert_run):
    rd, r = expert_run
    path = r.stdout.strip().splitlines()[-1]
    assert path.endswith("datasets/expert-v0") and "trained the SAC agent" in r.output
    ds = open_dataset(path)
    st = ds.stats()
    assert st.episodes == 2 and st.steps == 2000 and set(st.sources) == {"expert"}
    assert st.successful == 0 and st.success_undefined == 2  # dense task, no --success-return: not defined
    a = agent_json(rd)
    r_random, r_expert = a["random"]["return_mean"], a["expert"]["confirm_return"]
    assert r_random < r_expert
    assert ds.metadata["algorithm_name"] == "expert"
    assert ds.metadata["ref_min_score"] == r_random and ds.metadata["ref_max_score"] == r_expert
    meta = ds.uges
    assert meta["source_policy"] == "expert" and meta["acting"] == "stochastic"
    ref = meta["reference_scores"]
    assert ref["R_random"] == r_random and ref["R_ref"] == r_expert and not ref["R_ref_given"]
    assert "trained expert" in ref["R_ref_means"] and "random actions" in ref["R_random_means"]
    sac = meta["sac_agent"]
    assert sac["path"] == "agents/sac" and sac["how"] == "trained" and sac["role"] == "expert"
    assert sac["snapshot_step"] == 600 and sac["snapshot_file"] == "agents/sac/snapshots/0000600.pt"
    assert sac["confirm_share"] == pytest.approx(1.0) and sac["reference"] == ref
    assert sac["snapshot_sha256"].startswith("sha256:")
    desc = ds.metadata["description"]
    assert "R_random" in desc and "R_ref" in desc and "(R - R_random) / (R_ref - R_random)" in desc
    assert "final snapshot" in desc and "stochastically" in desc
    entry = json.loads((rd / "manifest.json").read_text())["entries"][-1]
    assert entry["sac_agent"]["reference"] == ref
    assert entry["sac_agent"]["data_return_mean"] == pytest.approx(st.mean_return)
    assert entry["sac_agent"]["data_share"] == pytest.approx((st.mean_return - r_random) / (r_expert - r_random))
    assert [s["role"] for s in a["selections"]] == ["expert"]
    assert a["selections"][0]["reference"]["R_ref"] == r_expert


def test_soa_reuses_the_agent_and_picks_the_earliest_snapshot_in_the_band(expert_run):
    rd, _ = expert_run
    a = agent_json(rd)
    before = (rd / "agents" / "sac" / "snapshots" / "0000400.pt").read_bytes()
    r0, first = a["random"]["return_mean"], a["snapshots"][0]
    optimal = r0 + (first["return_mean"] - r0) / 0.675  # the first snapshot in the middle of 0.6..0.75
    r = run("collect", "--env", ENV, "--policy", "soa", "--target", "0.6", "--optimal", optimal, "--episodes", "2",
            *AGENT, "--run-dir", rd)
    assert r.exit_code == 0, r.output
    assert "reused the SAC agent" in r.output
    ds = open_dataset(r.stdout.strip().splitlines()[-1])
    assert set(ds.stats().sources) == {"soa"} and ds.metadata["algorithm_name"] == "soa"
    sac = ds.uges["sac_agent"]
    assert sac["how"] == "reused" and sac["role"] == "soa" and sac["snapshot_step"] == first["step"]
    assert sac["target"] == 0.6 and sac["band"] == [0.6, 0.75] and 0.6 <= sac["confirm_share"] <= 0.75
    assert sac["eval_share"] == pytest.approx(0.675)
    ref = ds.uges["reference_scores"]
    assert ref["R_ref"] == pytest.approx(optimal) and ref["R_ref_given"] and ref["R_random"] == r0
    assert ds.metadata["ref_max_score"] == pytest.approx(optimal) and ds.metadata["ref_min_score"] == r0
    assert "earliest" in ds.metadata["description"] and "given by the user (--optimal)" in ds.metadata["description"]
    roles = [s["role"] for s in agent_json(rd)["selections"]]
    assert roles == ["expert", "soa"]
    assert (rd / "agents" / "sac" / "snapshots" / "0000400.pt").read_bytes() == before


def test_same_seed_same_dataset(expert_run, tmp_path):
    rd, r = expert_run
    first = open_dataset(r.stdout.strip().splitlines()[-1]).content_hash
    r = run("collect", "--env", ENV, "--policy", "expert", "--episodes", "2", *AGENT, "--run-dir", tmp_path)
    assert r.exit_code == 0, r.output
    assert open_dataset(tmp_path / "datasets" / "expert-v0").content_hash == first
    # a given agent: nothing trained, nothing recorded in it
    r = run("collect", "--env", ENV, "--policy", "expert", "--agent", rd / "agents" / "sac", "--episodes", "2",
            "--seed", "3", "--run-dir", tmp_path / "other")
    assert r.exit_code == 0, r.output
    ds = open_dataset(tmp_path / "other" / "datasets" / "expert-v0")
    assert ds.content_hash == first and ds.uges["sac_agent"]["how"] == "given (--agent)"
    assert not (tmp_path / "other" / "agents").exists()


def test_no_snapshot_in_the_band_and_another_setup_are_one_line_errors(expert_run):
    rd, _ = expert_run
    # the default reference is the expert itself, so every snapshot is near share 1
    r = run("collect", "--env", ENV, "--policy", "soa", "--target", "0.2", "--episodes", "2", *AGENT,
            "--name", "nope", "--run-dir", rd)
    assert r.exit_code == 1, r.output
    assert "no snapshot of the SAC agent" in r.output and "above the band" in r.output and "--target" in r.output
    assert r.output.count("error:") == 1 and "Traceback" not in r.output
    r = run("collect", "--env", ENV, "--policy", "expert", "--episodes", "2", "--agent-steps", "600", "--seed", "4",
            "--name", "nope", "--run-dir", rd)
    assert r.exit_code == 1, r.output
    assert "holds a SAC agent for another setup (--seed 3 there, 4 now)" in r.output and "--agent-name" in r.output
    datasets = sorted(p.name for p in (rd / "datasets").iterdir())
    assert "nope-v0" not in datasets and not any(p.startswith(".") for p in datasets)


@pytest.mark.parametrize("args, message", [
    (["--policy", "expert"], "the expert of uges/Monolith-v0 is --policy scripted"),
    (["--env", ENV, "--policy", "soa", "--target", "2"], "--target must be a fraction of optimal in (0, 1]"),
    (["--env", ENV, "--policy", "expert", "--target", "0.6"], "--target: only for --policy soa"),
    (["--env", ENV, "--policy", "expert", "--agent", "x", "--agent-steps", "9"], "--agent uses one as it is"),
    (["--env", ENV, "--policy", "random", "--device", "cpu"], "--device: only for --policy soa, expert or human"),
    (["--policy", "soa", "--device", "cpu"], "--device: only for SAC agents"),
    (["--env", ENV, "--policy", "expert", "--agent-steps", "100"], "must exceed the 200 random start steps"),
])
def test_bad_options_exit_2_and_write_nothing(args, message, tmp_path):
    r = run("collect", *args, "--episodes", "2", "--run-dir", tmp_path)
    assert r.exit_code == 2, r.output
    assert message in r.output and r.output.count("error:") == 1 and "Traceback" not in r.output
    assert not (tmp_path / "datasets").exists() and not (tmp_path / "agents").exists()


def test_optimal_below_random_fails_before_training(tmp_path):
    r = run("collect", "--env", ENV, "--policy", "expert", "--optimal", "-100000", "--episodes", "2", *AGENT,
            "--run-dir", tmp_path)
    assert r.exit_code == 2, r.output
    assert "--optimal -100000 must be above the random policy's mean return" in r.output
    assert not (tmp_path / "datasets").exists()
    assert not (tmp_path / "agents").exists() or not list((tmp_path / "agents").iterdir())


def test_missing_sac_agent_exits_1(tmp_path):
    r = run("collect", "--env", ENV, "--policy", "soa", "--agent", tmp_path / "none", "--episodes", "2",
            "--run-dir", tmp_path)
    assert r.exit_code == 1 and "no SAC agent at" in r.output
    assert not (tmp_path / "datasets").exists()


# --------------------------------------------------------------------------- D4RL-style import


def test_import_a_d4rl_style_halfcheetah_dataset(tmp_path, monkeypatch):
    """A small `mujoco/halfcheetah/medium-v0` written with Minari's own storage API (Box actions, the
    HalfCheetah-v5 env spec, no uges metadata), imported by id with a source label."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    env = gym.make(ENV)
    rng = np.random.default_rng(0)
    lengths = (7, 5, 9)
    (root / "mujoco" / "halfcheetah" / "medium-v0").mkdir(parents=True)
    storage = MinariStorage.new(root / "mujoco" / "halfcheetah" / "medium-v0" / "data",
                                observation_space=env.observation_space, action_space=env.action_space,
                                env_spec=env.spec)
    storage.update_episodes([
        EpisodeBuffer(id=i, seed=i, observations=rng.normal(size=(T + 1, 17)),
                      actions=rng.uniform(-1, 1, size=(T, 6)).astype(np.float32), rewards=rng.normal(size=T),
                      terminations=np.zeros(T, dtype=bool), truncations=np.arange(T) == T - 1)
        for i, T in enumerate(lengths)
    ])
    storage.update_metadata({"dataset_id": "mujoco/halfcheetah/medium-v0", "algorithm_name": "SAC",
                             "author": {"d4rl"}, "ref_min_score": -280.178953, "ref_max_score": 12135.0,
                             "minari_version": minari.__version__})
    env.close()
    assert "mujoco/halfcheetah/medium-v0" in minari.list_local_datasets()

    rd = tmp_path / "run"
    r = run("collect", "--import", "mujoco/halfcheetah/medium-v0", "--label", "soa", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    ds = open_dataset(r.stdout.strip().splitlines()[-1])
    assert ds.env_id == ENV and isinstance(ds.action_space, gym.spaces.Box) and ds.action_space.shape == (6,)
    st = ds.stats()
    assert st.episodes == 3 and st.steps == sum(lengths) and set(st.sources) == {"soa"}
    # A dense task: ending (truncated) is not success; without --success-return it is not defined.
    assert st.successful == 0 and st.success_undefined == 3 and not st.success_defined
    assert ds.metadata["ref_min_score"] == -280.178953 and ds.metadata["ref_max_score"] == 12135.0
    assert ds.uges["imported_from"]["ref"] == "mujoco/halfcheetah/medium-v0"
    src = minari.load_dataset("mujoco/halfcheetah/medium-v0")
    for a, b in zip(src.iterate_episodes(), ds.iter_episodes()):
        assert b.actions.dtype == np.float32
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.rewards, b.rewards)


def test_dense_task_success_is_undefined_until_a_threshold_defines_it(tmp_path):
    """HalfCheetah reports no is_success: a random policy is not '100% successful' for finishing its episodes."""
    rd = tmp_path / "run"
    for name, seed, episodes in (("slow", 0, 3), ("fast", 1, 2)):
        r = run("collect", "--env", ENV, "--policy", "random", "--episodes", episodes, "--seed", seed,
                "--name", name, "--run-dir", rd)
        assert r.exit_code == 0, r.output
        assert "not defined (dense task; set --success-return)" in " ".join(r.output.split())
    st = open_dataset(rd / "datasets" / "slow-v0").stats()
    assert st.successful == 0 and st.success_undefined == 3 and st.to_dict()["success_rate"] is None
    # MuJoCo's per-step infos are kept (T+1): the reward terms come on steps only, so the reset's entry is NaN
    ep = next(minari.MinariDataset(rd / "datasets" / "slow-v0" / "data").iterate_episodes())
    assert "is_success" not in ep.infos and np.isfinite(ep.infos["x_position"]).all()
    ctrl = ep.infos["reward_ctrl"]
    assert ctrl.shape == (1001,) and np.isnan(ctrl[0]) and np.isfinite(ctrl[1:]).all()
    np.testing.assert_allclose(ctrl[1:] + ep.infos["reward_forward"][1:], ep.rewards, rtol=1e-5, atol=1e-5)
    r = run("info", "slow", "--run-dir", rd)
    assert r.exit_code == 0 and "success rate not defined (dense task; set --success-return)" in " ".join(
        r.output.replace("│", " ").split())

    # mix counts trajectories (every episode eligible) and says so, in its output and metadata
    r = run("mix", "--soa", "slow", "--expert", "fast", "--ratio", "3:2", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    assert "counted in trajectories" in " ".join(r.output.split())
    mixed = open_dataset(rd / "datasets" / "mix-v0")
    c = mixed.uges["composition"]
    assert c["counted_in"].startswith("trajectories") and c["sources"]["soa"]["success_defined"] is False
    assert c["sources"]["soa"]["trajectories"] == 3 and c["sources"]["expert"]["trajectories"] == 2
    assert mixed.stats().success_undefined == 5  # the mix's episodes stay undefined, not False

    # a threshold defines it: the same policy's episodes succeed where their return reaches it
    r = run("collect", "--env", ENV, "--policy", "random", "--episodes", 2, "--success-return", "-1e9",
            "--name", "defined", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    st = open_dataset(rd / "datasets" / "defined-v0").stats()
    assert st.successful == 2 and st.success_undefined == 0 and st.success_rate == 1.0


@pytest.mark.parametrize("env, policy", [(ENV, "random"), (ENV, "soa"), ("Ant-v5", "expert"),
                                         ("CartPole-v1", "random")])  # CartPole: not a known env, probed
def test_successful_on_a_dense_task_needs_success_return(env, policy, tmp_path):
    """No episode of a dense task counts as successful: refused before anything is trained or written."""
    rd = tmp_path / "run"
    r = run("collect", "--env", env, "--policy", policy, "--successful", "2", "--run-dir", rd)
    assert r.exit_code == 2, r.output
    assert r.output.count("error:") == 1 and "Traceback" not in r.output
    assert f"{env} reports no success" in " ".join(r.output.split()) and "--success-return" in r.output
    assert not rd.exists()


def test_a_recipe_asking_for_successful_dense_episodes_is_refused_on_loading(tmp_path):
    recipe = tmp_path / "dense.toml"
    recipe.write_text('[recipe]\nname = "dense"\n[env]\nid = "HalfCheetah-v5"\n'
                      '[collect.soa]\npolicy = "random"\nsuccessful = 2\n')
    rd = tmp_path / "run"
    r = run("run", recipe, "--run-dir", rd)
    assert r.exit_code == 2, r.output
    out = " ".join(r.output.split())
    assert "[collect.soa]" in out and "--success-return" in out and r.output.count("error:") == 1
    assert not rd.exists()
    # with a threshold the collect table passes (this recipe is refused next for having no train matrix)
    recipe.write_text(recipe.read_text() + "success_return = -1e9\n")
    r = run("run", recipe, "--run-dir", rd)
    assert r.exit_code == 2 and "[collect.soa]" not in r.output and "train.samplers" in r.output
