"""`uges train --sampler uncertainty-weighted`: alone, resumed from the command line, and fused with another run."""

import shutil

import numpy as np
import pytest
from run_compare import differences
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.train import TrainConfig, read_metrics, train, train_group
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling.decisions import read_decisions

runner = CliRunner()
TINY = {"dataset": "mix", "sampler": "uncertainty-weighted", "steps": 60, "n_critics": 3, "n_quantiles": 8,
        "hidden": [32, 32], "batch_size": 16, "eval_every": 0, "eval_episodes": 2, "checkpoint_every": 20,
        "log_every": 10, "target_update_interval": 20, "uw_refresh_every": 15, "expert_floor": 0.25}


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def dataset_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("uw-data")
    assert run("collect", "--policy", "random", "--episodes", "8", "--run-dir", rd).exit_code == 0
    assert run("collect", "--policy", "scripted", "--episodes", "4", "--run-dir", rd).exit_code == 0
    r = run("mix", "--soa", "random", "--expert", "scripted", "--ratio", "1:1", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    return rd


def _copy(dataset_run, tmp_path, name):
    """A run directory of its own holding the same datasets (the runs compared must not share a folder)."""
    return RunDir(shutil.copytree(dataset_run, tmp_path / name))


def test_trains_from_the_command_line_with_the_floor_and_the_refreshes(dataset_run, tmp_path):
    rd = _copy(dataset_run, tmp_path, "cli")
    r = run("train", "--dataset", "mix", "--sampler", "uncertainty-weighted", "--steps", "40", "--critics", "3",
            "--quantiles", "8", "--hidden", "32,32", "--batch-size", "16", "--eval-every", "0", "--eval-episodes", "2",
            "--checkpoint-every", "20", "--log-every", "10", "--uw-refresh-every", "15", "--expert-floor", "0.25",
            "--uw-temperature", "0.5", "--run-dir", rd.path)
    assert r.exit_code == 0, r.output
    out = rd.train_dir("mix-uncertainty-weighted-s0")
    d = read_decisions(out)
    assert d.sampler == "uncertainty-weighted" and d.step.tolist() == list(range(1, 41))
    assert (d.expert_share >= 0.25).all()  # the floor: 4 of 16 from D_H in every batch
    assert np.isnan(d.signal[:15]).all() and np.isfinite(d.signal[15:]).all()  # uniform until the refresh at 15
    trains = [x for x in read_metrics(out / "metrics.jsonl") if x["kind"] == "train"]
    assert trains[0]["uw_ess"] == 1.0 and 0 < trains[-1]["uw_ess"] < 1 and trains[-1]["uw_sigma"] > 0


@pytest.mark.parametrize("args, message", [
    (["--uw-temperature", "0"], "--uw-temperature must be a finite number at least 0.001 from 0"),
    (["--expert-floor", "1.5"], "--expert-floor"),
    (["--sampler", "uncertainty-weighted", "--critics", "1"], "needs an ensemble"),
    (["--sampler", "uncertainty-weighted", "--algo", "bc"], "no Q-ensemble"),
])
def test_bad_options_are_one_line_errors(dataset_run, tmp_path, args, message):
    r = run("train", "--steps", "5", *args, "--run-dir", tmp_path / "bad")
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "bad" / "train").exists()


def test_resume_from_the_command_line_gives_the_uninterrupted_run(dataset_run, tmp_path):
    full, cut = _copy(dataset_run, tmp_path, "full"), _copy(dataset_run, tmp_path, "cut")
    train(TrainConfig(**TINY, name="uw"), full)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 50:
            raise Stop  # after the checkpoint at 40, which holds the spread of the refresh at 30

    with pytest.raises(Stop):
        train(TrainConfig(**TINY, name="uw"), cut, on_progress=interrupt)
    r = run("train", "--resume", cut.train_dir("uw"))
    assert r.exit_code == 0, r.output
    assert differences(full.train_dir("uw"), cut.train_dir("uw"), drop_rates=True) == []


def test_fused_with_another_run_it_writes_the_files_it_writes_alone(dataset_run, tmp_path):
    alone, fused = _copy(dataset_run, tmp_path, "alone"), _copy(dataset_run, tmp_path, "fused")
    uw = TrainConfig(**TINY, name="uw", seed=3)
    train(uw, alone)
    results = train_group([uw, TrainConfig(**{**TINY, "sampler": "uges"}, name="other", seed=4)], fused)
    assert not any(isinstance(x, Exception) for x in results), results
    assert differences(alone.train_dir("uw"), fused.train_dir("uw"), drop_rates=True) == []
    # the group really fused the two: the other run trained beside it, on another sampler
    assert read_decisions(fused.train_dir("other")).sampler == "uges"
