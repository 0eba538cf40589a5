"""The ``uges`` command line: parse options, call one library function, print.

Progress and logs go to stderr; the path of what a command produced goes to
stdout, so commands compose in shell pipelines. Exit codes: 0 success, 2 bad
usage, 1 any other failure, always with a one-line ``error:`` message
(``uges --debug ...`` shows the traceback).
"""

from __future__ import annotations

import functools
import json
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from uges_cli import __version__
from uges_cli.errors import UgesError

app = typer.Typer(
    name="uges",
    help=(
        "Offline RL from cheap sub-optimal agent data plus a few human demonstrations, "
        "with Uncertainty-Guided Expert Sampling (UGES).\n\n"
        "Typical pipeline: uges collect -> uges mix --ratio 5:1 -> uges train --sampler uges -> uges eval."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

err = Console(stderr=True)
_state = {"debug": False}

RUN_DIR_HELP = "Run directory shared by all commands (datasets, checkpoints, metrics, manifest)."


def _fail(message: str, code: int) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def handle_errors(fn: Callable) -> Callable:
    """Turn library errors into one-line messages and exit codes (see the module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except UgesError as exc:
            if _state["debug"]:
                traceback.print_exc()
            _fail(str(exc), exc.exit_code)
        except KeyboardInterrupt:
            _fail("interrupted; nothing half-written was left behind", 130)
        except Exception as exc:  # a bug: still one line unless --debug
            if _state["debug"]:
                traceback.print_exc()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            _fail(f"unexpected {type(exc).__name__}: {first} (run with --debug for the traceback)", 1)

    return wrapper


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
    _state["debug"] = debug


def _parse_env_options(obs: Optional[str], image_size: Optional[int]) -> dict[str, Any]:
    opts: dict[str, Any] = {}
    if obs is not None:
        opts["obs"] = obs
    if image_size is not None:
        opts["image_size"] = image_size
    return opts


# --------------------------------------------------------------------------- collect


@app.command()
@handle_errors
def collect(
    env: str = typer.Option("uges/Monolith-v0", "--env", help="Gymnasium env id: uges/Monolith-v0, HalfCheetah-v5, Ant-v5."),
    policy: str = typer.Option("scripted", "--policy", help="Who acts: random | scripted."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Collect exactly this many episodes."),
    successful: Optional[int] = typer.Option(None, "--successful", help="Collect until this many successful trajectories."),
    max_episodes: Optional[int] = typer.Option(None, "--max-episodes", help="With --successful: give up after this many episodes [default: 50 x N]."),
    seed: int = typer.Option(0, "--seed", help="Base seed; the same seed gives the same dataset."),
    obs: Optional[str] = typer.Option(None, "--obs", help="Monolith observations: state | depth | rgb | rgbd [default: state]."),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Monolith camera image side in pixels [default: 48]."),
    name: Optional[str] = typer.Option(None, "--name", help="Dataset name in the run [default: the policy's name]."),
    success_return: Optional[float] = typer.Option(None, "--success-return", help="Dense tasks: an episode succeeds when its return reaches this."),
    author: Optional[str] = typer.Option(None, "--author", help="Recorded in the dataset [default: your login]."),
    force: bool = typer.Option(False, "--force", help="Replace a dataset of the same name."),
    run_dir: Path = typer.Option(Path("runs/default"), "--run-dir", help=RUN_DIR_HELP),
) -> None:
    """Roll out a policy and store its episodes as a Minari dataset in the run directory.

    Prints the dataset's path on stdout.
    """
    from uges_cli.commands.collect import CollectConfig, collect as run_collect
    from uges_cli.runs import RunDir

    cfg = CollectConfig(
        env=env, policy=policy, episodes=episodes, successful=successful, max_episodes=max_episodes,
        seed=seed, env_options=_parse_env_options(obs, image_size), name=name, force=force,
        success_return=success_return, author=author,
    )
    cfg.validate()
    total = episodes if episodes is not None else successful
    label = "episodes" if episodes is not None else "successful"
    with Progress(
        TextColumn(f"collect {policy}"), BarColumn(), MofNCompleteColumn(), TextColumn(label),
        TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), console=err,
    ) as progress:
        task = progress.add_task("collect", total=total, detail="")

        def on_episode(n: int, ok: int, steps: int) -> None:
            progress.update(task, completed=n if episodes is not None else ok,
                            detail=f"{n} ep, {ok} ok, {steps} steps")

        result = run_collect(cfg, RunDir(run_dir), on_episode=on_episode)
    s = result.stats
    table = Table(title=f"collected {result.path.name}", show_header=True)
    for col in ("episodes", "steps", "successful", "success rate", "mean return", "mean length", "steps/s"):
        table.add_column(col, justify="right")
    table.add_row(str(s.episodes), str(s.steps), str(s.successful), f"{s.success_rate:.1%}",
                  f"{s.mean_return:.3f}", f"{s.mean_length:.1f}", f"{result.steps_per_s:,.0f}")
    err.print(table)
    typer.echo(str(result.path))


# --------------------------------------------------------------------------- info


def _dataset_table(d) -> Table:
    t = Table(title=f"{d.dataset_id}", show_header=False, title_justify="left")
    t.add_column("field", style="bold")
    t.add_column("value")
    s = d.stats
    env = d.env_id or "unknown"
    if d.env_options:
        env += " (" + ", ".join(f"{k}={v}" for k, v in d.env_options.items()) + ")"
    rows = [
        ("path", str(d.path)),
        ("env", env),
        ("policy", d.algorithm_name),
        ("episodes", str(s.episodes)),
        ("steps", str(s.steps)),
        ("successful trajectories", str(s.successful)),
        ("success rate", f"{s.success_rate:.1%}"),
        ("mean return", f"{s.mean_return:.3f}"),
        ("mean length", f"{s.mean_length:.1f}"),
        ("observation space", d.observation_space),
        ("action space", d.action_space),
        ("sources", "; ".join(f"{k}: {v.episodes} ep, {v.successful} successful, {v.steps} steps"
                              for k, v in sorted(s.sources.items()))),
        ("author", d.author),
        ("content hash", d.content_hash),
    ]
    if d.ref_scores:
        rows.append(("reference scores", f"min {d.ref_scores[0]:.3f}, max {d.ref_scores[1]:.3f}"))
    for k, v in d.composition.items():
        rows.append((f"mix: {k}", str(v)))
    for k, v in rows:
        t.add_row(k, v)
    return t


@app.command()
@handle_errors
def info(
    target: str = typer.Argument(..., help="A run directory, or a dataset: its name in --run-dir, its id, or a path."),
    run_dir: Optional[Path] = typer.Option(None, "--run-dir", help="Where to look a dataset name up."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Show what a dataset or a run directory holds."""
    from uges_cli.commands.info import RunSummary, info as run_info
    from uges_cli.runs import RunDir

    summary = run_info(target, RunDir(run_dir) if run_dir else None)
    if as_json:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
        return
    out = Console()
    if isinstance(summary, RunSummary):
        t = Table(title=f"run {summary.path} ({summary.entries} manifest entries)")
        t.add_column("dataset", no_wrap=True)
        t.add_column("policy", no_wrap=True)
        for col in ("episodes", "steps", "successful", "success", "return"):
            t.add_column(col, justify="right")
        for d in summary.datasets:
            s = d.stats
            t.add_row(d.dataset_id, d.algorithm_name, str(s.episodes), str(s.steps), str(s.successful),
                      f"{s.success_rate:.1%}", f"{s.mean_return:.3f}")
        out.print(t)
        if not summary.datasets:
            out.print("no datasets yet")
    else:
        out.print(_dataset_table(summary))


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
