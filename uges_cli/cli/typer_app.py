"""The typer app itself: its global options, and the options several commands share.

The commands register on :data:`app` in :mod:`uges_cli.cli.step_commands` and
:mod:`uges_cli.cli.recipe_commands`; :mod:`uges_cli.cli` imports both, in the order
``uges --help`` lists them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from uges_cli import __version__
from uges_cli.cli.support import THREADS_HELP, OneLineErrors, state
from uges_cli.config.cli_params import param, typer_option

app = typer.Typer(
    name="uges",
    help=(
        "Offline RL from cheap sub-optimal agent data plus a few human demonstrations, "
        "with Uncertainty-Guided Expert Sampling (UGES).\n\n"
        "Typical pipeline: uges collect -> uges mix --ratio 5:1 -> uges train --sampler uges -> uges eval."
    ),
    cls=OneLineErrors,
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

RUN_DIR_HELP = "Run directory shared by all commands."


def run_dir_param(default: Optional[str] = "runs/default", help: str = RUN_DIR_HELP):
    """``--run-dir`` for a command built from its config (:func:`uges_cli.config.cli_params.config_command`)."""
    return param("run_dir", typer_option(Path(default) if default else None, "--run-dir", help=help),
                 Path if default else Optional[Path])


def threads_option():
    """``--threads``: torch's CPU threads (bounded by :func:`uges_cli.cli.support.set_torch_threads`)."""
    return typer_option(1, "--threads", help=THREADS_HELP)


def threads_param():
    """``--threads`` for a command built from its config."""
    return param("threads", threads_option(), int)


# Where the cells of a recipe run: the same options on ``uges run`` and ``uges demo``.
#: --fuse's default (bench/bench_fused.py measures the throughput by group size).
DEFAULT_FUSE = 8

def jobs_option():
    """``--jobs`` / ``-j``: cells at a time."""
    return typer_option(0, "--jobs", "-j", help="Cells (a training run with its evaluation) at a time, in worker processes or Ray tasks (0 = as many as the cores hold at --threads each). Results are the same bit for bit whatever the count.")


def fuse_option():
    """``--fuse``: cells trained as one batched ensemble per process."""
    return typer_option(DEFAULT_FUSE, "--fuse", help="At most this many ready cells with the same network shapes train in one process as one batched ensemble (1 = each cell alone). A cell's files are the same bit for bit whatever the grouping.")


def executor_option():
    """``--executor``: this machine or Ray."""
    return typer_option("local", "--executor", help="Where cells run: local (this machine) | ray (pip install \"uges\\[ray]\").")


def address_option():
    """``--address``: the Ray cluster."""
    return typer_option(None, "--address", help="With --executor ray: the cluster to run on (auto | HOST:PORT); the run directory must be on storage every node mounts at the same path \\[default: start a local Ray instance].")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"uges {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors."),
) -> None:
    """Global options."""
    state["debug"] = debug
