"""``--config FILE`` on the commands whose options have just one declaration: collect, info, export, report.

Each command's options, the command-line-only ones included (``collect --obs``,
``--import``; ``info --json``; ``export --format``), come from its config class,
so a config file may hold every one of them and the command line overrides it.
"""

import json

import pytest
from typer.testing import CliRunner

import uges_cli.commands.collect as collect_mod
import uges_cli.commands.export as export_mod
import uges_cli.commands.info as info_mod
import uges_cli.commands.report as report_mod
from uges_cli.cli import app
from uges_cli.config import CollectConfig, ImportConfig, ReportOptions
from uges_cli.errors import UgesError

runner = CliRunner()


class Captured(UgesError):
    pass


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def seen(monkeypatch):
    """The library functions replaced: the arguments the CLI built are kept, and the command stops there."""
    got = {}

    def keep(name):
        def fake(*args, **kw):
            got[name] = (args, kw)
            raise Captured("captured")
        return fake

    monkeypatch.setattr(collect_mod, "collect", keep("collect"))
    monkeypatch.setattr(collect_mod, "import_dataset", keep("import"))
    monkeypatch.setattr(info_mod, "info", keep("info"))
    monkeypatch.setattr(export_mod, "export_policy", keep("export"))
    monkeypatch.setattr(report_mod, "report", keep("report"))
    return got


def test_collect_env_options_from_a_config_file_and_the_command_line(seen, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('episodes = 2\nobs = "depth"\nimage_size = 32\nseed = 5\n')
    assert invoke("collect", "--config", path, "--image-size", "16", "--run-dir", tmp_path).exit_code == 1
    cfg = seen["collect"][0][0]
    assert type(cfg) is CollectConfig  # what a run records: no command-line-only fields in it
    assert (cfg.episodes, cfg.seed, cfg.env_options) == (2, 5, {"obs": "depth", "image_size": 16})


def test_collect_import_from_a_config_file(seen, tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"import_source": "some/dataset-v0", "label": "human", "name": "demos"}))
    assert invoke("collect", "--config", path, "--run-dir", tmp_path).exit_code == 1
    cfg = seen["import"][0][0]
    assert isinstance(cfg, ImportConfig) and (cfg.source, cfg.label, cfg.name) == ("some/dataset-v0", "human", "demos")
    path.write_text(json.dumps({"label": "human"}))  # the same one-line refusal as --label on the command line
    r = invoke("collect", "--config", path, "--episodes", "1", "--run-dir", tmp_path)
    assert r.exit_code == 2 and r.output.strip() == \
        "error: --label is for --import (collected episodes are labelled with their policy)"


def test_info_options_from_a_config_file(seen, tmp_path):
    path = tmp_path / "i.toml"
    path.write_text(f'json = true\nrun_dir = "{tmp_path / "run"}"\n')
    assert invoke("info", "scripted", "--config", path).exit_code == 1
    (target, run), _ = seen["info"]
    assert target == "scripted" and run.path == tmp_path / "run"
    path.write_text("json = 1\n")
    r = invoke("info", "scripted", "--config", path)
    assert r.exit_code == 2 and "json must be true or false, got 1 (integer)" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_export_options_from_a_config_file(seen, tmp_path):
    path = tmp_path / "e.toml"
    path.write_text(f'format = "onnx"\ncheckpoint = 3\nforce = true\nout = "{tmp_path / "p.onnx"}"\n')
    assert invoke("export", tmp_path / "run" / "train" / "x", "--config", path, "--checkpoint", "7").exit_code == 1
    (target, fmt), kw = seen["export"]
    assert (str(target), fmt) == (str(tmp_path / "run" / "train" / "x"), "onnx")
    assert kw == {"out": str(tmp_path / "p.onnx"), "step": 7, "force": True}
    path.write_text('fromat = "onnx"\n')
    r = invoke("export", tmp_path, "--config", path)
    assert r.exit_code == 2 and r.output.strip() == \
        f"error: {path}: unknown key fromat (known: checkpoint, force, format, out, target)"


def test_collect_help_keeps_its_order():
    out = runner.invoke(app, ["collect", "--help"], terminal_width=200).output
    order = ["--seed", "--obs", "--image-size", "--name", "--window-scale", "--import", "--label", "--target",
             "--device", "--force", "--run-dir", "--config"]
    listed = [line.split()[1] for line in out.splitlines() if line.startswith("│ --")]
    assert [flag for flag in listed if flag in order] == order


def test_report_where_from_a_config_file_and_only_the_options_measured(seen, tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(f'n_boot = 50\nout = "{tmp_path / "rep"}"\nforce = true\n')
    assert invoke("report", tmp_path / "a", tmp_path / "b", "--config", path, "--ci", "0.9").exit_code == 1
    (runs, opts), kw = seen["report"]
    assert [str(r) for r in runs] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert type(opts) is ReportOptions and (opts.n_boot, opts.ci) == (50, 0.9)  # report.json: no paths in it
    assert kw == {"out": str(tmp_path / "rep"), "force": True}
