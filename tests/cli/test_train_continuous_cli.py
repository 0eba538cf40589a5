"""`uges train` on continuous actions (CQL-SAC): outputs, samplers, resume, eval, bad input."""

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.train import TrainConfig, train
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_write import write_dataset
from uges_cli.report.metrics_log import read_metrics
from uges_cli.run.run_dir import RunDir

runner = CliRunner()
ENV = "Pendulum-v1"  # a small continuous task: 200-step episodes, actions in [-2, 2]
TINY = ["--critics", "2", "--hidden", "16,16", "--batch-size", "16", "--action-samples", "2",
        "--eval-episodes", "2"]


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("run")
    for name, seed in (("soa", 0), ("expert", 1)):
        r = run("collect", "--env", ENV, "--policy", "random", "--episodes", "3", "--seed", seed, "--name", name,
                "--run-dir", rd)
        assert r.exit_code == 0, r.output
    r = run("mix", "--soa", "soa", "--expert", "expert", "--ratio", "2:1", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    return rd


def tiny_config(**kw):
    base = dict(dataset="mix", sampler="uges", steps=30, n_critics=2, hidden=[16, 16], batch_size=16,
                n_action_samples=2, eval_every=0, eval_episodes=2, checkpoint_every=10, log_every=10)
    base.update(kw)
    return TrainConfig(**base)


def _flat(state, prefix=""):
    if isinstance(state, dict):
        out = {}
        for k, v in state.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    if isinstance(state, (list, tuple)):
        out = {}
        for i, v in enumerate(state):
            out.update(_flat(v, f"{prefix}{i}."))
        return out
    return {prefix: state}


def _same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        if isinstance(fa[k], torch.Tensor):
            assert torch.equal(fa[k], fb[k]), k
        else:
            assert fa[k] == fb[k], k


@pytest.mark.parametrize("sampler", ["naive", "uges", "soa-only", "expert-only", "ratio"])
def test_train_cql_sac_writes_run_and_resolves_defaults(pendulum_run, sampler):
    r = run("train", "--dataset", "mix", "--sampler", sampler, "--steps", "20", "--eval-every", "10",
            "--checkpoint-every", "10", "--log-every", "10", "--critics", "2", "--hidden", "16,16",
            "--action-samples", "2", "--eval-episodes", "2", "--run-dir", pendulum_run)
    assert r.exit_code == 0, r.output
    out = pendulum_run / "train" / f"mix-{sampler}-s0"
    cfg = json.loads((out / "config.json").read_text())
    # left at None on the command line: the paper's MuJoCo parameters
    assert cfg["algo"] == "cql-sac" and cfg["batch_size"] == 256 and cfg["lr"] == 3e-4
    assert cfg["actor_lr"] == 1e-4 and cfg["alpha"] == 5.0 and cfg["env_id"] == ENV
    recs = read_metrics(out / "metrics.jsonl")
    trains = [x for x in recs if x["kind"] == "train"]
    assert [t["step"] for t in trains] == [10, 20]
    for t in trains:
        for key in ("loss", "td_loss", "cql_loss", "q_mean", "sigma", "actor_loss", "temperature", "alpha",
                    "expert_share"):
            assert np.isfinite(t[key]), key
    assert [e["step"] for e in recs if e["kind"] == "eval"] == [0, 10, 20]
    shares = [t["expert_share"] for t in trains]
    if sampler == "soa-only":
        assert shares == [0.0, 0.0]
    elif sampler == "expert-only":
        assert shares == [1.0, 1.0]
    elif sampler == "ratio":
        assert all(s == pytest.approx(0.5, abs=0.07) for s in shares)
    else:
        assert all(0.0 <= s <= 1.0 for s in shares)


def test_eval_acts_with_a_cql_sac_checkpoint(pendulum_run):
    train(tiny_config(sampler="naive", name="for-eval", steps=10), RunDir(pendulum_run))
    r = run("eval", pendulum_run / "train" / "for-eval", "--episodes", "2")
    assert r.exit_code == 0, r.output
    res = json.loads((pendulum_run / "eval" / "for-eval.json").read_text())
    assert res["episodes"] == 2 and res["length_mean"] == 200 and res["return_mean"] < 0


@pytest.mark.parametrize("warm", [0, 15])  # 15: the actor's warm start ends between the resumed checkpoint and the end
def test_resume_gives_the_same_result(pendulum_run, warm):
    rd = RunDir(pendulum_run)
    tiny = lambda **kw: tiny_config(actor_bc_steps=warm, **kw)  # noqa: E731
    full = train(tiny(name=f"full{warm}"), rd)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 20:
            raise Stop  # after the checkpoint at 10... and 20's line, before its checkpoint

    with pytest.raises(Stop):
        train(tiny(name=f"cut{warm}", checkpoint_every=10, log_every=5), rd, on_progress=interrupt)
    resumed = train(tiny(name=f"cut{warm}", checkpoint_every=10, log_every=5, resume=True), rd)
    ref = train(tiny(name=f"ref{warm}", checkpoint_every=10, log_every=5), rd)
    _same(torch.load(ref.path / "last.pt", weights_only=True)["learner"],
          torch.load(resumed.path / "last.pt", weights_only=True)["learner"])
    assert full.steps == resumed.steps == 30
    assert json.loads((resumed.path / "config.json").read_text())["actor_bc_steps"] == warm
    if warm:  # the option reaches the learner: the warm-started actor is another actor
        cold = train(tiny_config(name="cold"), rd)
        actors = [torch.load(r.path / "last.pt", weights_only=True)["learner"]["actor"] for r in (full, cold)]
        assert not all(torch.equal(a, b) for a, b in zip(actors[0].values(), actors[1].values()))


def test_uncertainty_weighted_reads_the_actors_action_and_resumes_exactly(pendulum_run):
    from uges_cli.sampling.decisions import read_decisions

    rd = RunDir(pendulum_run)
    kw = dict(sampler="uncertainty-weighted", uw_refresh_every=7, checkpoint_every=10, log_every=5)
    ref = train(tiny_config(name="uw-ref", **kw), rd)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 15:
            raise Stop  # after the checkpoint at 10, which holds the spread of the refresh at 7

    with pytest.raises(Stop):
        train(tiny_config(name="uw-cut", **kw), rd, on_progress=interrupt)
    resumed = train(tiny_config(name="uw-cut", resume=True, **kw), rd)
    _same(torch.load(ref.path / "last.pt", weights_only=True)["learner"],
          torch.load(resumed.path / "last.pt", weights_only=True)["learner"])
    a, b = read_decisions(ref.path), read_decisions(resumed.path)
    assert np.isnan(a.signal[:7]).all() and np.isfinite(a.signal[7:]).all()  # refreshed from step 8 on
    assert np.array_equal(a.signal, b.signal, equal_nan=True) and np.array_equal(a.expert_share, b.expert_share)
    assert (a.expert_share >= 0.1).all()  # the default floor: 2 of 16 from D_H


def test_same_seed_same_run_other_seed_differs(pendulum_run):
    rd = RunDir(pendulum_run)
    a = train(tiny_config(steps=10, name="sa"), rd)
    b = train(tiny_config(steps=10, name="sb"), rd)
    c = train(tiny_config(steps=10, name="sc", seed=1), rd)
    la, lb, lc = (torch.load(x.path / "last.pt", weights_only=True)["learner"] for x in (a, b, c))
    _same(la, lb)
    assert not torch.equal(la["actor"]["mlp.layers.0.weight"], lc["actor"]["mlp.layers.0.weight"])


def test_cql_sac_runs_trained_as_one_group_leave_the_files_of_runs_trained_alone(pendulum_run, tmp_path):
    """`uges run --fuse` trains fusable CQL-SAC cells with train_group: every file as alone, also across a stop."""
    from run_compare import differences

    from uges_cli.commands.train import train_group

    def cfgs(**kw):  # cells that differ in sampler (UGES probes), seed and learning rate
        return [tiny_config(sampler=s, seed=seed, lr=lr, log_every=5, **kw)
                for s, seed, lr in (("naive", 0, 3e-4), ("uges", 0, 3e-4), ("uges", 1, 1e-3), ("soa-only", 2, 3e-4))]

    def run_dir(how):
        shutil.copytree(pendulum_run / "datasets", tmp_path / how / "datasets")
        return RunDir(tmp_path / how)

    alone, group, stopped = run_dir("alone"), run_dir("group"), run_dir("stopped")
    for cfg in cfgs():
        train(cfg, alone)
    assert not [r for r in train_group(cfgs(), group) if isinstance(r, BaseException)]

    class Stop(Exception):
        pass

    def stop_at_15(rec):
        if rec["kind"] == "train" and rec["step"] >= 15:
            raise Stop  # the whole group stops between its checkpoints at 10 and 20

    assert all(isinstance(r, Stop) for r in train_group(cfgs(), stopped, [None, None, stop_at_15, None]))
    assert not [r for r in train_group(cfgs(resume=True), stopped) if isinstance(r, BaseException)]
    assert len(list((group.path / "train").iterdir())) == 4
    assert differences(alone.path / "train", group.path / "train", drop_rates=True) == []
    assert differences(alone.path / "train", stopped.path / "train", drop_rates=True) == []


# ----------------------------------------------------------------------- bad input


def _no_train_dir(rd, name):
    return not (rd / "train" / name).exists()


def test_discrete_learner_on_continuous_data_is_refused(pendulum_run):
    r = run("train", "--dataset", "mix", "--algo", "discrete-cql", "--name", "bad1", *TINY, "--run-dir", pendulum_run)
    assert r.exit_code == 2
    assert "--algo discrete-cql does not fit" in r.output and "continuous" in r.output
    assert "Traceback" not in r.output and _no_train_dir(pendulum_run, "bad1")


def test_continuous_learner_on_discrete_data_is_refused(tmp_path):
    assert run("collect", "--policy", "random", "--episodes", "2", "--run-dir", tmp_path).exit_code == 0
    r = run("train", "--dataset", "random", "--algo", "cql-sac", "--sampler", "naive", "--name", "bad2",
            "--run-dir", tmp_path)
    assert r.exit_code == 2 and "Discrete" in r.output and "--algo discrete-cql" in r.output
    r = run("train", "--dataset", "random", "--sampler", "naive", "--actor-lr", "1e-3", "--name", "bad3",
            "--run-dir", tmp_path)
    assert r.exit_code == 2 and "--actor-lr: not an option of discrete-cql" in r.output
    assert _no_train_dir(tmp_path, "bad2") and _no_train_dir(tmp_path, "bad3")


def test_discrete_only_option_on_continuous_data_is_refused(pendulum_run):
    r = run("train", "--dataset", "mix", "--quantiles", "8", "--name", "bad4", *TINY, "--run-dir", pendulum_run)
    assert r.exit_code == 2 and "--quantiles: not an option of cql-sac" in r.output
    assert _no_train_dir(pendulum_run, "bad4")


def _pendulum_episode(rng, actions=None, rewards=None, obs=None, length=20):
    obs = rng.normal(size=(length + 1, 3)).astype(np.float32) if obs is None else obs
    acts = rng.uniform(-2, 2, size=(length, 1)).astype(np.float32) if actions is None else actions
    rew = -rng.uniform(0, 5, size=length) if rewards is None else rewards
    truncs = np.zeros(length, dtype=bool)
    truncs[-1] = True
    return Episode(obs, acts, rew, np.zeros(length, dtype=bool), truncs, "soa", True)


def _write(rd, name, episodes, action_space=None):
    env = gym.make(ENV)
    try:
        write_dataset(RunDir(rd).dataset_path(name), episodes, observation_space=env.observation_space,
                      action_space=action_space or env.action_space, env_spec=env.spec, algorithm_name="test",
                      description="test data")
    finally:
        env.close()


def test_action_bounds_that_do_not_match_the_env_are_refused(tmp_path, rng):
    # Actions inside the dataset's own (narrower) bounds: the dataset is consistent, but not with its env.
    acts = rng.uniform(-1, 1, size=(20, 1)).astype(np.float32)
    _write(tmp_path, "wide", [_pendulum_episode(rng, actions=acts)], action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float32))
    r = run("train", "--dataset", "wide", "--sampler", "naive", "--name", "bad5", *TINY, "--run-dir", tmp_path)
    assert r.exit_code == 2 and "action bounds [-1, 1]" in r.output and "Pendulum-v1 has [-2, 2]" in r.output
    assert _no_train_dir(tmp_path, "bad5")


def test_actions_outside_the_env_bounds_are_refused(tmp_path, rng):
    acts = np.full((20, 1), 0.5, dtype=np.float32)
    acts[7] = 3.5
    _write(tmp_path, "out", [_pendulum_episode(rng, actions=acts)])
    r = run("train", "--dataset", "out", "--sampler", "naive", "--name", "bad6", *TINY, "--run-dir", tmp_path)
    # The dataset records the env's own action space, so the check at the door refuses it (bad data: exit 1).
    assert r.exit_code == 1 and "episode 0: actions hold 3.5 (component 0) at step 7" in r.output, r.output
    assert _no_train_dir(tmp_path, "bad6")


@pytest.mark.parametrize("where", ["rewards", "observations", "actions"])
def test_nan_or_inf_in_a_dataset_is_refused_by_train_and_mix(tmp_path, rng, where):
    bad = _pendulum_episode(rng)
    arr = getattr(bad, where)
    arr.flat[3] = np.nan if where != "actions" else np.inf
    _write(tmp_path, "good", [_pendulum_episode(rng)])
    _write(tmp_path, "bad", [_pendulum_episode(rng), bad])
    r = run("train", "--dataset", "bad", "--sampler", "naive", "--name", "bad7", *TINY, "--run-dir", tmp_path)
    assert r.exit_code == 1 and f"episode 1: {where} hold" in r.output and "uses only finite data" in r.output
    assert "Traceback" not in r.output and _no_train_dir(tmp_path, "bad7")
    datasets_before = sorted(p.name for p in (tmp_path / "datasets").iterdir())
    r = run("mix", "--soa", "bad", "--expert", "good", "--ratio", "2:1", "--include-unsuccessful",
            "--run-dir", tmp_path)
    assert r.exit_code == 1 and "uses only finite data" in r.output, r.output
    assert sorted(p.name for p in (tmp_path / "datasets").iterdir()) == datasets_before  # nothing written
