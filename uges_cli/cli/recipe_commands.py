"""``uges run`` and ``uges demo``: a recipe end to end, with one live view of its grid.

The recipe's steps run in :func:`uges_cli.commands.run.run_recipe`; here are the
options, the lines around the live view (:mod:`uges_cli.cli.grid_progress`) and
the command that resumes after Ctrl-C.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Optional

import typer

from uges_cli.cli import views
from uges_cli.cli.support import (
    check_fuse,
    check_jobs,
    handle_errors,
    set_torch_threads,
    state,
)
from uges_cli.cli.typer_app import (
    DEFAULT_FUSE,
    RUN_DIR_HELP,
    address_option,
    app,
    executor_option,
    fuse_option,
    jobs_option,
    threads_option,
)
from uges_cli.config.cli_params import typer_option


def _run_recipe_live(recipe, run_dir: Optional[Path], threads: int, again: list[str], jobs: int = 0,
                     executor: str = "local", address: Optional[str] = None, fuse: int = DEFAULT_FUSE) -> None:
    """Run a recipe with a line per step above one live view of the grid, then print the report.

    ``again``: the command line that continues the run after Ctrl-C, less ``--run-dir``.
    ``jobs``, ``executor``, ``address``: where the cells run (:func:`uges_cli.run.executors.make_executor`);
    ``fuse``: cells per batched ensemble.
    A failed cell is listed with its error after the others finish, and the command exits 1.
    """
    import torch

    from uges_cli.cli.grid_progress import (
        GridProgress,
        print_recipe_outcome,
        print_recipe_plan,
    )
    from uges_cli.commands.run import run_recipe
    from uges_cli.errors import UgesError
    from uges_cli.run.executors import make_executor
    from uges_cli.run.run_dir import RunDir

    check_jobs(jobs)  # bounded at the door, like --threads (set_torch_threads)
    check_fuse(fuse)
    set_torch_threads(threads)
    cells = make_executor(executor, jobs, torch.get_num_threads(), address)  # threads 0: torch's default, made explicit
    run = RunDir(run_dir or Path("runs") / recipe.name)
    print_recipe_plan(recipe, run.path, cells)
    state["resume"] = shlex.join([*again, "--run-dir", str(run.path)] + (["--threads", str(threads)] if threads != 1 else []))
    with GridProgress(recipe.train_configs()) as progress:
        outcome = run_recipe(recipe, run, on_event=progress.on_event, on_train_progress=progress.on_train,
                             executor=cells, fuse=fuse)
    print_recipe_outcome(outcome)
    if outcome.failures:
        raise UgesError(f"{len(outcome.failures)} of {outcome.cells} cells failed (listed above); the others "
                        f"are complete, and the same command again retries only what is missing")
    views.print_report(outcome.report)
    typer.echo(str(outcome.report.out))


def _sets(values: Optional[list[str]]) -> list[str]:
    return [arg for v in values or [] for arg in ("--set", v)]


@app.command("run")
@handle_errors
def run_command(
    recipe: Path = typer.Argument(..., help="A recipe TOML file (see recipes/README.md)."),
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                             help="Override a recipe value, e.g. train.steps=2000 or train.seeds=[0,1,2] (repeatable)."),
    run_dir: Optional[Path] = typer.Option(None, "--run-dir", help="Run directory \\[default: runs/<recipe name>]."),
    threads: int = threads_option(),
    jobs: int = jobs_option(),
    executor: str = executor_option(),
    address: Optional[str] = address_option(),
    fuse: int = fuse_option(),
) -> None:
    """Run a recipe end to end (collect, mix, train each sampler x seed, eval, report) into one run directory.

    Steps already complete are skipped and an interrupted training run resumes, so a
    killed run continues where it stopped. The datasets are made first; then the
    cells run --jobs at a time (on this machine, or on Ray with --executor ray); a
    failed cell does not stop the others. Prints the report folder on stdout.
    """
    from uges_cli.run.recipes import load_recipe

    _run_recipe_live(load_recipe(recipe, set_ or []), run_dir, threads, ["uges", "run", str(recipe), *_sets(set_)],
                     jobs, executor, address, fuse)


@app.command()
@handle_errors
def demo(
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override a value of the demo recipe."),
    run_dir: Path = typer_option(Path("runs/demo"), "--run-dir", help=RUN_DIR_HELP),
    threads: int = threads_option(),
    jobs: int = jobs_option(),
    executor: str = executor_option(),
    address: Optional[str] = address_option(),
    fuse: int = fuse_option(),
) -> None:
    """The smallest meaningful comparison, UGES against naive on Monolith, on the embedded recipe.

    No downloads; a few minutes on 2 CPU cores; ends with the comparison table and the
    plot's path (the report folder on stdout).
    """
    from uges_cli.run.recipes import demo_recipe

    _run_recipe_live(demo_recipe(set_ or []), run_dir, threads, ["uges", "demo", *_sets(set_)], jobs, executor, address,
                     fuse)


