"""`--help` read in an 80-column terminal, and shell completion installed and used as a user would."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

from uges_cli.cli import app

ROOT = Path(__file__).resolve().parents[2]
COMMANDS = sorted(typer.main.get_command(app).commands)
#: The narrowest a description column may be at 80 columns (``uges train`` had 22 characters).
MIN_DESCRIPTION = 36
#: The console script pip makes for ``uges``, running this checkout's code.
CONSOLE_SCRIPT = f"""#!{sys.executable}
import sys
sys.path.insert(0, {str(ROOT)!r})
from uges_cli.cli import main
sys.exit(main())
"""


def help_at(width, *command):
    """``uges COMMAND --help`` as a terminal ``width`` columns wide shows it (rich reads COLUMNS)."""
    env = {k: v for k, v in os.environ.items() if k not in ("TERMINAL_WIDTH", "COLUMNS")}
    env["COLUMNS"] = str(width)
    code = "import sys; from uges_cli.cli import main; sys.argv[0] = 'uges'; main()"
    r = subprocess.run([sys.executable, "-c", code, *command, "--help"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_train_help_fits_an_80_column_terminal():
    # 216 lines before: one boolean pair made a column of its own that squeezed every description.
    out = help_at(80, "train")
    lines = out.splitlines()
    assert len(lines) <= 140, out  # about 130 with every option on its own rows
    assert max(len(line) for line in lines) <= 80
    assert "--fixed-alpha" in out and "--auto-alpha" in out


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_every_help_leaves_room_for_its_descriptions_at_80_columns(monkeypatch, command):
    monkeypatch.setenv("COLUMNS", "80")
    monkeypatch.delenv("TERMINAL_WIDTH", raising=False)
    r = CliRunner().invoke(app, [command, "--help"] if command else ["--help"])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert max(len(line) for line in lines) <= 80
    inside = False
    for i, line in enumerate(lines):
        if line.startswith(("╭", "╰")):
            inside = line.startswith("╭")
            continue
        if inside:
            # a description's continuation line: "│", spaces up to the description column, text
            wrapped = re.match(r"^│( {3,})(\S)", line)
            if wrapped:
                width = len(line.rstrip("│ ")) - wrapped.start(2)
                room = 78 - wrapped.start(2)
                assert room >= MIN_DESCRIPTION, f"{command}: {room} columns for a description:\n{line}"
                assert width <= room
        elif line.strip() and i + 1 < len(lines) and lines[i + 1].strip():
            # the command's own text is wrapped to the terminal, not broken where the source broke it
            words = len(line.split())
            assert words > 3 or line.strip().endswith("."), f"{command}: a ragged line {line!r}"
    if command is None:
        assert len(lines) <= 40 and "--install-completion" in r.output  # tidy, and completion is on


def test_install_completion_then_complete_in_bash(tmp_path):
    # The real thing: `uges --install-completion` from bash (shellingham finds the shell, as for a user),
    # then the installed script completes commands and options by calling uges.
    home, bindir = tmp_path / "home", tmp_path / "bin"
    home.mkdir()
    bindir.mkdir()
    (bindir / "uges").write_text(CONSOLE_SCRIPT)
    (bindir / "uges").chmod(0o755)
    env = {"PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}", "HOME": str(home), "SHELL": "/bin/bash",
           "MUJOCO_GL": "egl", "LANG": "C.UTF-8"}
    script = r"""
        uges --install-completion
        source ~/.bashrc
        fn=$(complete -p uges | sed -E 's/.*-F ([^ ]+) .*/\1/')
        complete_words() { COMP_WORDS=("$@"); COMP_CWORD=$(( $# - 1 )); COMPREPLY=(); "$fn" uges; \
                           echo "${COMPREPLY[*]}"; }
        echo "commands: $(complete_words uges tr)"
        echo "options: $(complete_words uges train --fix)"
        echo "device: $(complete_words uges collect --dev)"
    """
    r = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "bash completion installed in" in r.stdout
    assert (home / ".bash_completions" / "uges.sh").is_file()
    assert "commands: train" in r.stdout and "options: --fixed-alpha" in r.stdout and "device: --device" in r.stdout
