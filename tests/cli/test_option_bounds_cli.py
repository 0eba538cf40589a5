"""On the command line: a huge count is one ``error:`` line and exit 2, before anything is written (issue 29, class 2).

The cases come from the commands themselves: every integer option of every command
(typer's, e.g. ``--threads`` and ``--jobs``, and the config dataclasses' options given
as text, e.g. ``--hidden 256,256``), so a new option is covered as it is added. And
one policy for options a sampler, rule or policy does not read (class 3): their values
are checked all the same (every bounded option with a value out of range).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import typer
from option_cases import bounded, number_kind
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.config import (
    CollectCommand,
    EvalConfig,
    ExportConfig,
    ExportDatasetConfig,
    MixConfig,
    ReportCommand,
    TrainConfig,
)
from uges_cli.config.schema import flag_of, meta_of

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
HUGE = str(10**12)
runner = CliRunner()
#: What each command needs to reach its checks (its required arguments).
BASE = {"collect": [], "mix": ["--soa", "a", "--expert", "b"], "train": [], "eval": ["x.pt"], "report": ["x"],
        "export": ["x"], "run": [str(SMOKE)], "demo": [], "info": ["x"], "export-dataset": ["x", "--out", "y"]}
CONFIGS = {"collect": CollectCommand, "mix": MixConfig, "train": TrainConfig, "eval": EvalConfig,
           "report": ReportCommand, "export": ExportConfig, "export-dataset": ExportDatasetConfig}


def _is_int(p) -> bool:
    """Whether click/typer parses option ``p`` as an integer (typer vendoring click or not)."""
    if callable(getattr(p, "bare_type", None)):
        return p.bare_type() is int
    return getattr(getattr(p, "type", None), "name", "") in ("integer", "integer range")


def _int_options():
    """(command, flag) for every integer option of every command."""
    group = typer.main.get_command(app)
    out = set()
    for name, cmd in group.commands.items():
        for p in cmd.params:
            if getattr(p, "param_type_name", "") == "option" and _is_int(p):
                out.add((name, max(p.opts, key=len)))
        cls = CONFIGS.get(name)
        for f in ([] if cls is None else [f for f in cls.__dataclass_fields__.values()]):
            if meta_of(f).cli and not meta_of(f).argument and number_kind(cls, f) in (int, "list"):
                out.add((name, flag_of(f)))
    return sorted(out)


def _invoke(tmp_path, command, *args):
    run_dir = ["--run-dir", str(tmp_path / "run")] if command in ("collect", "mix", "train", "run", "demo",
                                                                          "export-dataset") else []
    return runner.invoke(app, [command, *BASE[command], *map(str, args), *run_dir])


def one_error_line(r) -> str:
    assert r.exit_code == 2, r.output
    lines = [line for line in r.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.output
    assert "Traceback" not in r.output and "unexpected" not in r.output
    return lines[0]


@pytest.mark.parametrize("command, flag", [pytest.param(c, f, id=f"{c} {f}") for c, f in _int_options()])
def test_a_huge_count_is_refused_at_the_door(tmp_path, command, flag):
    line = one_error_line(_invoke(tmp_path, command, flag, HUGE))
    assert flag in line
    assert not (tmp_path / "run").exists()


def test_the_issue_example_threads_100000():
    r = runner.invoke(app, ["train", "--threads", "100000"])
    assert "--threads" in one_error_line(r)


def _bad_cli_values():
    out = []
    for command, cls in CONFIGS.items():
        for f, bad in bounded(cls):
            m = meta_of(f)
            if m.cli and not m.argument:
                value = ",".join(map(str, bad)) if isinstance(bad, list) else str(bad)
                out.append(pytest.param(command, flag_of(f), value, id=f"{command} {flag_of(f)}={value}"))
    return out


@pytest.mark.parametrize("command, flag, value", _bad_cli_values())
def test_an_option_out_of_range_is_refused_whatever_else_is_chosen(tmp_path, command, flag, value):
    """Class 3: with the defaults (UGES detrended, policy scripted), an option they do not read is still checked."""
    line = one_error_line(_invoke(tmp_path, command, f"{flag}={value}"))
    assert flag in line
    assert not (tmp_path / "run").exists()


def test_threshold_scale_minus_one_with_the_default_rule(tmp_path):
    line = one_error_line(_invoke(tmp_path, "train", "--threshold-scale", "-1"))
    assert "--threshold-scale must be a positive number" in line
