"""The one-line promise: every failure is one ``error:`` line and an exit code (2: typed wrong, 1: other, 130: Ctrl-C)."""

import pytest
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.errors import UgesError

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line_error(result) -> str:
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    return lines[0]


# --------------------------------------------------------------------------- typer/click's own usage errors


@pytest.mark.parametrize("args, expected", [
    (["mix"], "Missing options '--soa', '--expert'"),
    (["mix", "--soa", "a"], "Missing option '--expert'"),
    (["eval"], "Missing argument"),
    (["report"], "Missing argument"),
    (["train", "--steps", "abc"], "Invalid value for '--steps'"),
    (["train", "--critics", "1.5"], "Invalid value for '--critics'"),
    (["collect", "--episodes", "many"], "Invalid value for '--episodes'"),
    (["train", "--bogus"], "No such option: --bogus"),
    (["collect", "--polcy", "random"], "No such option: --polcy"),
    (["run", "--set"], "Option '--set' requires an argument"),
    (["nosuchcommand"], "No such command"),
])
def test_usage_errors_are_one_line_exit_2(args, expected):
    r = run(*args)
    assert r.exit_code == 2, r.output
    assert expected in one_line_error(r)
    assert "╭" not in r.output  # no rich panel


# --------------------------------------------------------------------------- bad values: exit 2, before any write


@pytest.mark.parametrize("args, expected", [
    (["train", "--device", "tpu"], "--device tpu"),
    (["train", "--device", "banana"], "--device banana"),
    (["eval", "x.pt", "--device", "tpu"], "--device tpu"),
    (["collect", "--policy", "soa", "--episodes", "1", "--env", "HalfCheetah-v5", "--device", "tpu"], "--device tpu"),
    (["train", "--sampler", "greedy"], "unknown sampler"),
    (["train", "--sampler", "naive", "--critics", "0"], "--critics must be a positive number"),
    (["train", "--gamma", "2"], "--gamma must be in (0, 1]"),
    (["train", "--hidden", "a,b"], "--hidden takes comma-separated"),
    (["report", "x", "--metric", "speed"], "unknown metric"),
    (["mix", "--soa", "a", "--expert", "b", "--expert-trajectories", "x"], "--expert-trajectories takes whole"),
])
def test_bad_values_exit_2(tmp_path, args, expected):
    r = run(*args, *(["--run-dir", tmp_path] if args[0] in ("train", "collect", "mix") else []))
    assert r.exit_code == 2, r.output
    assert expected in one_line_error(r)
    assert not any(tmp_path.iterdir())  # validated before anything was written


@pytest.mark.parametrize("args", [
    ["train", "--name", "../../escape"],
    ["train", "--name", "a/b"],
    ["train", "--name", "/abs"],
    ["collect", "--episodes", "1", "--name", "a/../b"],  # a/b is a Minari namespace, allowed
    ["collect", "--episodes", "1", "--name", "../x"],
    ["mix", "--soa", "a", "--expert", "b", "--name", "../x"],
])
def test_invalid_names_exit_2_in_every_command(tmp_path, args):
    r = run(*args, "--run-dir", tmp_path / "run")
    assert r.exit_code == 2, r.output
    assert "--name" in one_line_error(r) or "invalid dataset name" in one_line_error(r)
    assert not (tmp_path / "run").exists() and not (tmp_path / "escape").exists()


def test_bad_obs_is_refused_before_already_exists(tmp_path):
    (tmp_path / "datasets" / "scripted-v0" / "data").mkdir(parents=True)  # a dataset of that name exists
    for bad in ("foo", "RGB"):
        r = run("collect", "--episodes", "1", "--obs", bad, "--run-dir", tmp_path)
        assert r.exit_code == 2 and "--obs" in one_line_error(r) and "exists" not in r.output
    r = run("collect", "--episodes", "1", "--image-size", "0", "--run-dir", tmp_path)
    assert r.exit_code == 2 and "--image-size" in one_line_error(r)


# --------------------------------------------------------------------------- markup, other failures, bugs, Ctrl-C


def test_bracketed_text_survives_in_messages(tmp_path):
    recipe = tmp_path / "x.toml"
    recipe.write_text("[trian]\nsteps = 1\n")
    assert "unknown section [trian]" in one_line_error(run("run", recipe))
    r = run("run", "recipes/smoke.toml", "--set", "train.samplers=[\"best\"]")
    assert r.exit_code == 2 and "[train]: unknown sampler 'best'" in one_line_error(r)


def test_failures_the_user_did_not_type_exit_1(tmp_path, monkeypatch):
    r = run("train", "--resume", tmp_path / "train" / "gone")
    assert r.exit_code == 1 and "nothing to resume" in one_line_error(r)
    import uges_cli.commands.train as train_mod

    def broken_disk(cfg, run_dir, on_progress=None):
        raise UgesError("no space left on device while writing [x]; nothing was kept")

    monkeypatch.setattr(train_mod, "train", broken_disk)
    r = run("train", "--run-dir", tmp_path)
    assert r.exit_code == 1 and "[x]" in one_line_error(r)


def test_a_bug_is_one_line_unless_debug(tmp_path, monkeypatch):
    import uges_cli.commands.train as train_mod

    def bug(cfg, run_dir, on_progress=None):
        raise ZeroDivisionError("division by zero [here]")

    monkeypatch.setattr(train_mod, "train", bug)
    line = one_line_error(run("train", "--run-dir", tmp_path))
    assert line == ("error: unexpected ZeroDivisionError: division by zero [here] "
                    "(run with --debug for the traceback)")
    r = runner.invoke(app, ["--debug", "train", "--run-dir", str(tmp_path)])
    assert r.exit_code == 1 and "Traceback" in r.output and "ZeroDivisionError" in r.output


def test_ctrl_c_names_the_command_that_resumes(tmp_path, monkeypatch):
    import uges_cli.commands.run as run_mod
    import uges_cli.commands.train as train_mod

    def interrupted_train(cfg, run_dir, on_progress=None):
        folder = run_dir.train_dir(cfg.name)
        folder.mkdir(parents=True)
        (folder / "last.pt").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "train", interrupted_train)
    r = run("train", "--name", "t1", "--run-dir", tmp_path)
    assert r.exit_code == 130
    assert one_line_error(r) == f"error: interrupted; resume with: uges train --resume {tmp_path / 'train' / 't1'}"

    def interrupted_recipe(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_mod, "run_recipe", interrupted_recipe)
    r = run("run", "recipes/smoke.toml", "--set", "train.steps=10", "--run-dir", tmp_path / "r")
    assert r.exit_code == 130
    assert r.output.strip().splitlines()[-1] == (
        f"error: interrupted; resume with: uges run recipes/smoke.toml --set train.steps=10 --run-dir {tmp_path / 'r'}")


def test_a_reader_that_stops_early_gets_no_traceback():
    """``uges train --help | head -1``: the closed pipe ends the command quietly, non-zero."""
    import subprocess
    import sys

    code = "from uges_cli.cli import main; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, "train", "--help"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**__import__("os").environ, "COLUMNS": "80"})
    proc.stdout.close()  # the reader goes away before the help is written (importing takes seconds)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) != 0
    assert "Traceback" not in err and err.strip() == ""
