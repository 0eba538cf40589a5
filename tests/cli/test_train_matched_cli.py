"""`uges train` with the UGES rules: their decisions log, matched controls, return weighting."""

import numpy as np
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.train import TrainConfig, train
from uges_cli.errors import UgesError
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling.decisions import read_decisions

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("run")
    assert run("collect", "--policy", "random", "--episodes", "10", "--run-dir", rd).exit_code == 0
    assert run("collect", "--policy", "human-model", "--episodes", "5", "--run-dir", rd).exit_code == 0
    r = run("mix", "--soa", "random", "--expert", "human-model", "--ratio", "1:1", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    return rd


def tiny(**kw):
    base = dict(dataset="mix", sampler="uges", steps=60, n_critics=2, n_quantiles=8, hidden=[32, 32],
                batch_size=16, eval_every=0, eval_episodes=2, checkpoint_every=20, log_every=10,
                target_update_interval=20, uges_window=20)
    base.update(kw)
    return TrainConfig(**base)


def test_detrended_is_the_default_rule_and_every_decision_is_logged(mixed_run):
    assert TrainConfig().threshold == "detrended"
    d = read_decisions(train(tiny(name="d"), RunDir(mixed_run)).path)
    assert d.step.tolist() == list(range(1, 61))
    assert set(np.unique(d.expert_share)) <= {0.0, 1.0}
    assert np.isfinite(d.signal).all()  # log relative sigma less its level: any sign
    assert d.share <= 0.25 + 1e-9  # the default expert budget
    assert d.rule.startswith("detrended")


def test_quantile_rule_logs_the_relative_spread(mixed_run):
    res = train(tiny(name="q", threshold="quantile"), RunDir(mixed_run))
    d = read_decisions(res.path)
    assert d.step.tolist() == list(range(1, 61))
    assert set(np.unique(d.expert_share)) <= {0.0, 1.0}
    assert np.isfinite(d.signal).all() and (d.signal >= 0).all() and (d.signal < 1).all()
    assert d.share <= 0.25 + 1e-9  # the default expert budget of the quantile rule
    assert d.rule.startswith("quantile")


def test_resumed_run_has_the_uninterrupted_decisions(mixed_run):
    rd = RunDir(mixed_run)
    full = read_decisions(train(tiny(name="full"), rd).path)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 50:
            raise Stop

    with pytest.raises(Stop):
        train(tiny(name="cut"), rd, on_progress=interrupt)
    resumed = read_decisions(train(tiny(name="cut", resume=True), rd).path)
    for field in ("step", "expert_share", "signal", "eps"):
        assert np.array_equal(getattr(full, field), getattr(resumed, field), equal_nan=True), field


def test_matched_controls_copy_the_uges_run(mixed_run):
    rd = RunDir(mixed_run)
    with pytest.raises(UgesError, match="train that run first"):
        train(tiny(sampler="shuffled", seed=3), rd)
    uges = read_decisions(train(tiny(seed=3), rd).path)
    ratio = read_decisions(train(tiny(sampler="ratio", expert_ratio="match:uges", seed=3), rd).path)
    shuffled = read_decisions(train(tiny(sampler="shuffled", seed=3), rd).path)
    assert shuffled.expert_batches == uges.expert_batches
    assert not np.array_equal(shuffled.expert_share, uges.expert_share)  # same count, other steps
    assert 0 < ratio.share < 1 and abs(ratio.share - uges.share) < 0.1  # fractional share of every batch


def test_uges_options_leave_other_runs_valid_and_stale_controls_are_refused(mixed_run):
    from dataclasses import replace

    from uges_cli.run.tasks import train_status

    rd = RunDir(mixed_run)
    cells = {name: tiny(sampler=name, seed=7, threshold="quantile", expert_ratio="match:uges")
             for name in ("uges", "ratio", "naive")}
    for cfg in cells.values():
        train(cfg, rd)
    # another UGES rule: naive never read it, so its run stands; UGES's own run does not
    assert train_status(rd, replace(cells["naive"], threshold="detrended"))[0] == "done"
    with pytest.raises(UgesError, match="another config .*threshold"):
        train_status(rd, replace(cells["uges"], threshold="detrended"))
    assert train_status(rd, cells["ratio"])[0] == "done"
    # UGES trained again with another share: the ratio control matched the earlier run
    train(replace(cells["uges"], threshold="1e-9", force=True), rd)
    with pytest.raises(UgesError, match="trained again since"):
        train_status(rd, cells["ratio"])
    with pytest.raises(UgesError, match="differs in matched_share"):
        train(replace(cells["ratio"], steps=80, resume=True), rd)


def test_return_weighted_trains_without_labels(mixed_run):
    d = read_decisions(train(tiny(sampler="return-weighted", name="rw"), RunDir(mixed_run)).path)
    assert d.sampler == "return-weighted" and 0 < d.share < 1


@pytest.mark.parametrize("args, message", [
    (["--sampler", "uges", "--critics", "1"], "needs an ensemble"),
    (["--sampler", "ratio", "--expert-ratio", "1.5"], "--expert-ratio must be a share"),
    (["--sampler", "ratio", "--expert-ratio", "match:nobody"], "is not a sampler"),
    (["--uges-quantile", "1"], "--uges-quantile"),
    (["--expert-budget", "0"], "--expert-budget"),
])
def test_bad_sampler_options(mixed_run, args, message):
    r = run("train", "--steps", "5", *args, "--run-dir", mixed_run)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
