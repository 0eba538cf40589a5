"""Options declared once: the CLI, recipes, --config files and --resume all read the same dataclass."""

import json
from dataclasses import asdict, fields

import pytest
from typer.testing import CliRunner

import uges_cli.commands.train as train_mod
from uges_cli.cli import app
from uges_cli.config import (
    CollectConfig,
    EvalConfig,
    ExportConfig,
    InfoConfig,
    MixConfig,
    ReportOptions,
    TrainConfig,
)
from uges_cli.config.cli_params import PAIR_OFF_SUFFIX, config_params
from uges_cli.config.collect import CollectCommand
from uges_cli.config.schema import meta_of
from uges_cli.errors import UgesError

runner = CliRunner()


class Captured(UgesError):
    pass


@pytest.fixture
def captured(monkeypatch):
    """Replace the trainer: the config the CLI built is kept, and the command stops there."""
    seen = {}

    def fake_train(cfg, run, on_progress=None):
        seen["cfg"], seen["run"] = cfg, run
        raise Captured("captured")

    monkeypatch.setattr(train_mod, "train", fake_train)
    return seen


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_the_cli_defaults_are_the_dataclass_defaults(captured, tmp_path):
    assert invoke("train", "--run-dir", tmp_path).exit_code == 1
    assert captured["cfg"] == TrainConfig()


def test_one_source_for_the_cql_weight():
    from uges_cli.algos.cql import DiscreteCQLConfig
    from uges_cli.config.train import algo_defaults

    assert algo_defaults("discrete-cql")["alpha"] == DiscreteCQLConfig().alpha == 4.0


@pytest.mark.parametrize("cls", [CollectConfig, CollectCommand, MixConfig, TrainConfig, EvalConfig, ReportOptions,
                                 InfoConfig, ExportConfig])
def test_every_cli_option_is_a_field_with_help(cls):
    params = config_params(cls)
    names = {f.name for f in fields(cls)}
    assert {p.removesuffix(PAIR_OFF_SUFFIX) for p in params} <= names and params
    for f in fields(cls):
        if meta_of(f).cli:
            assert meta_of(f).help or f.name in ("gamma", "eval_episodes", "checkpoint_every"), f.name


@pytest.mark.parametrize("args, auto_alpha", [([], True), (["--auto-alpha"], True), (["--fixed-alpha"], False)])
def test_a_boolean_pair_is_two_switches_of_one_field(captured, tmp_path, args, auto_alpha):
    assert invoke("train", *args, "--run-dir", tmp_path).exit_code == 1
    assert captured["cfg"].auto_alpha is auto_alpha


def test_both_switches_of_a_pair_are_refused(tmp_path):
    r = invoke("train", "--auto-alpha", "--fixed-alpha", "--run-dir", tmp_path)
    assert r.exit_code == 2 and r.output.strip() == "error: give one of --auto-alpha and --fixed-alpha, not both"


def test_a_config_file_sets_a_pair_by_its_field_and_the_command_line_wins(captured, tmp_path):
    path = tmp_path / "t.toml"
    path.write_text("auto_alpha = false\n")
    assert invoke("train", "--config", path, "--run-dir", tmp_path).exit_code == 1
    assert captured["cfg"].auto_alpha is False
    assert invoke("train", "--config", path, "--auto-alpha", "--run-dir", tmp_path).exit_code == 1
    assert captured["cfg"].auto_alpha is True


def test_flags_keep_their_names_and_help():
    out = runner.invoke(app, ["train", "--help"], terminal_width=200).output
    for text in ("--critics", "Ensemble size M.", "--target-update", "--auto-alpha", "--fixed-alpha", "--threads"):
        assert text in out


@pytest.mark.parametrize("suffix, text", [
    (".toml", 'steps = 123\nn_critics = 3\nsampler = "naive"\nhidden = [8, 8]\n'),
    (".json", json.dumps({"steps": 123, "n_critics": 3, "sampler": "naive", "hidden": [8, 8]})),
])
def test_config_file_with_cli_overrides(captured, tmp_path, suffix, text):
    path = tmp_path / f"train{suffix}"
    path.write_text(text)
    assert invoke("train", "--config", path, "--critics", "5", "--run-dir", tmp_path).exit_code == 1
    cfg = captured["cfg"]
    assert (cfg.steps, cfg.n_critics, cfg.sampler, cfg.hidden) == (123, 5, "naive", [8, 8])


@pytest.mark.parametrize("text, expected", [
    ("stpes = 3\n", "unknown key stpes"),
    ('steps = "many"\n', "steps must be an integer, got 'many' (string)"),
    ("steps = 0\n", "--steps must be a positive number"),
    ("resume = true\n", "unknown key resume"),
    ("[train]\nsteps = 3\n", "unknown key train"),
])
def test_bad_config_files_are_one_line_usage_errors(tmp_path, text, expected):
    path = tmp_path / "c.toml"
    path.write_text(text)
    r = invoke("train", "--config", path, "--run-dir", tmp_path)
    assert r.exit_code == 2 and expected in r.output and len(r.output.strip().splitlines()) == 1


def _saved_run(tmp_path, **kw):
    folder = tmp_path / "run" / "train" / "mix-naive-s3"
    folder.mkdir(parents=True)
    cfg = TrainConfig(sampler="naive", seed=3, steps=100, n_critics=2, batch_size=32, lr=1e-4, alpha=4.0,
                      algo="discrete-cql", **kw)
    saved = {**asdict(cfg), "dataset_path": "x", "dataset_hash": "sha256:0", "env_id": "uges/Monolith-v0",
             "env_options": {}, "torch_threads": 1}
    (folder / "config.json").write_text(json.dumps(saved))
    return folder, cfg


def test_resume_needs_nothing_but_the_folder(captured, tmp_path):
    folder, saved = _saved_run(tmp_path)
    assert invoke("train", "--resume", folder, "--steps", "200").exit_code == 1
    cfg = captured["cfg"]
    assert cfg.resume and cfg.steps == 200 and cfg.name == folder.name
    assert {k: v for k, v in asdict(cfg).items() if k not in ("resume", "steps", "name")} == \
        {k: v for k, v in asdict(saved).items() if k not in ("resume", "steps", "name")}
    assert captured["run"].path == folder.parent.parent
    # By name in --run-dir, and spelled with --name, work too.
    assert invoke("train", "--resume", folder.name, "--run-dir", tmp_path / "run").exit_code == 1
    assert captured["cfg"].steps == 100 and captured["cfg"].n_critics == 2
    assert invoke("train", "--resume", "--name", folder.name, "--run-dir", tmp_path / "run").exit_code == 1
    assert captured["cfg"].n_critics == 2


def test_resume_refuses_options_that_differ(tmp_path):
    folder, _ = _saved_run(tmp_path)
    r = invoke("train", "--resume", folder, "--critics", "4", "--lr", "0.5")
    assert r.exit_code == 2 and "--critics, --lr" in r.output and len(r.output.strip().splitlines()) == 1
    r = invoke("train", "--resume", folder, "--critics", "2")  # the same value is not a change
    assert "differ" not in r.output
