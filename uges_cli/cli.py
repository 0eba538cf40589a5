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


def _short_hash(h: Optional[str]) -> str:
    """``sha256:`` and the first 12 hex digits (``--json`` has the full hash)."""
    if not h:
        return "no content hash"
    algo, _, hexd = str(h).partition(":")
    return f"{algo}:{hexd[:12]}…" if hexd else str(h)[:19]


def _composition_rows(c: dict) -> list[tuple[str, str]]:
    """A mix's ``composition`` block as table rows: the ratio, then one row per side."""
    if not c:
        return []
    rows = []
    c = dict(c)
    if "ratio_requested" in c or "ratio_achieved" in c:
        asked, got = c.pop("ratio_requested", "?"), c.pop("ratio_achieved", None)
        counts = c.pop("ratio_achieved_counts", None)
        achieved = f"{got:.3g}" if isinstance(got, (int, float)) else str(got)
        rows.append(("mix ratio (SOA:expert)", f"{asked} asked; {counts or achieved} achieved (= {achieved}:1)"))
    for role, src in (c.pop("sources", None) or {}).items():
        if not isinstance(src, dict):
            rows.append((f"mix {role}", str(src)))
            continue
        unsuccessful = src.get("unsuccessful", 0)
        rows.append((
            f"mix {role}",
            f"{src.get('dataset_id', '?')}: {src.get('trajectories', '?')} trajectories "
            f"({src.get('successful', '?')} successful"
            + (f", {unsuccessful} unsuccessful" if unsuccessful else "")
            + f"), {src.get('steps', '?')} steps, drawn from {src.get('available_successful', '?')} successful "
            f"of {src.get('available_episodes', '?')} episodes; {_short_hash(src.get('content_hash'))}",
        ))
    if "seed" in c or "include_unsuccessful" in c:
        keep = "unsuccessful kept" if c.pop("include_unsuccessful", False) else "successful only"
        rows.append(("mix selection", f"seed {c.pop('seed', '?')}, {keep}"))
    rows.extend((f"mix {k}", str(v)) for k, v in c.items())
    return rows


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
    rows.extend(_composition_rows(d.composition))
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


# --------------------------------------------------------------------------- mix


def _parse_counts(values: Optional[list[str]], flag: str) -> list[int]:
    """``["10,20", "30"]`` -> ``[10, 20, 30]``: an option given repeatedly or comma-separated."""
    from uges_cli.errors import UsageError

    out = []
    for v in values or []:
        for part in v.split(","):
            part = part.strip()
            if not part.lstrip("+-").isdigit():
                raise UsageError(f"{flag} takes whole numbers, got {part!r}")
            out.append(int(part))
    return out


@app.command()
@handle_errors
def mix(
    soa: str = typer.Option(..., "--soa", help="The sub-optimal agent's dataset: a name in --run-dir, an id, or a path."),
    expert: str = typer.Option(..., "--expert", help="The expert (human) dataset: a name in --run-dir, an id, or a path."),
    ratio: Optional[str] = typer.Option(None, "--ratio", help="SOA:expert in successful trajectories, e.g. 5:1 or 3:2 \\[default: 5:1]."),
    expert_trajectories: Optional[list[str]] = typer.Option(
        None, "--expert-trajectories", metavar="K,K...",
        help="Successful expert trajectories (the SOA count follows from the ratio). Several values "
             "(repeat the option or 10,20,30) make a sweep: one dataset each, named NAME-eK. \\[default: the largest mix]",
    ),
    soa_trajectories: Optional[int] = typer.Option(
        None, "--soa-trajectories",
        help="Successful SOA trajectories (the expert count follows from the ratio). With "
             "--expert-trajectories and no --ratio, both sizes are fixed.",
    ),
    include_unsuccessful: bool = typer.Option(
        False, "--include-unsuccessful",
        help="Also keep the unsuccessful episodes met while drawing the successful ones.",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the random choice of episodes."),
    name: str = typer.Option("mix", "--name", help="Dataset name in the run (a sweep appends -eK)."),
    force: bool = typer.Option(False, "--force", help="Replace datasets of the same names."),
    run_dir: Path = typer.Option(Path("runs/default"), "--run-dir", help=RUN_DIR_HELP),
) -> None:
    """Mix SOA and expert datasets at a ratio counted in successful trajectories.

    Every episode keeps its source label and gets a role (soa or expert), so the
    trainer can split the mix back into D_SOA and D_H. Prints each dataset's path on stdout.
    """
    from uges_cli.commands.mix import MixConfig, mix as run_mix
    from uges_cli.runs import RunDir

    cfg = MixConfig(
        soa=soa, expert=expert, ratio=ratio,
        expert_trajectories=_parse_counts(expert_trajectories, "--expert-trajectories"),
        soa_trajectories=soa_trajectories, include_unsuccessful=include_unsuccessful,
        seed=seed, name=name, force=force,
    )
    cfg.validate()
    progress = Progress(
        TextColumn("mix {task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
        TimeElapsedColumn(), console=err,
    )
    tasks: dict[Path, Any] = {}

    def on_progress(dest: Path, done: int, total: int) -> None:
        if not tasks:  # started at the first write, so that a refusal prints nothing but its error
            progress.start()
        if dest not in tasks:
            tasks[dest] = progress.add_task(dest.name, total=total)
        progress.update(tasks[dest], completed=done)

    try:
        results = run_mix(cfg, RunDir(run_dir), on_progress=on_progress)
    finally:
        progress.stop()
    for r in results:
        c = r.composition
        table = Table(
            title=f"mixed {r.path.name}: ratio {c['ratio_requested']} asked, "
                  f"{c['ratio_achieved_counts']} achieved ({c['ratio_achieved']:.3g}:1)",
        )
        for col in ("role", "dataset", "trajectories", "successful", "unsuccessful", "steps"):
            table.add_column(col, justify="left" if col in ("role", "dataset") else "right")
        for role, src in c["sources"].items():
            table.add_row(role, src["dataset_id"], str(src["trajectories"]), str(src["successful"]),
                          str(src["unsuccessful"]), str(src["steps"]))
        s = r.stats
        table.add_row("total", "", str(s.episodes), str(s.successful), str(s.episodes - s.successful), str(s.steps))
        err.print(table)
    for r in results:
        typer.echo(str(r.path))


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
