"""The ``uges`` command line: parse options, call one library function, print.

Each command's options come from its config dataclass (:mod:`uges_cli.config`),
so defaults, help and checks live there once. Progress and tables go to stderr
(:mod:`uges_cli.cli_views`); the path of what a command produced goes to stdout,
so commands compose in shell pipelines. Errors are one line, exit 2 for bad
usage and 1 otherwise (:mod:`uges_cli.cli_support`); ``uges --debug ...`` shows
the traceback.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import fields
import sys
from pathlib import Path
from typing import Optional

import typer

from uges_cli import __version__, cli_views as views
from uges_cli.cli_support import THREADS_HELP, OneLineErrors, handle_errors, say, set_torch_threads, state
from uges_cli.config import CollectConfig, EvalConfig, ImportConfig, MixConfig, ReportOptions, TrainConfig
from uges_cli.config.cli_params import config_command, param, was_given
from uges_cli.config.schema import meta_of

app = typer.Typer(
    name="uges",
    help=(
        "Offline RL from cheap sub-optimal agent data plus a few human demonstrations, "
        "with Uncertainty-Guided Expert Sampling (UGES).\n\n"
        "Typical pipeline: uges collect -> uges mix --ratio 5:1 -> uges train --sampler uges -> uges eval."
    ),
    cls=OneLineErrors,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

RUN_DIR_HELP = "Run directory shared by all commands (datasets, checkpoints, metrics, manifest)."


def _run_dir(default: Optional[str] = "runs/default", help: str = RUN_DIR_HELP):
    return param("run_dir", typer.Option(Path(default) if default else None, "--run-dir", help=help),
                 Path if default else Optional[Path])


def _threads():
    return param("threads", typer.Option(1, "--threads", help=THREADS_HELP), int)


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


# --------------------------------------------------------------------------- collect

_IMPORT = {f.name: f for f in fields(ImportConfig)}
COLLECT_ORDER = ["env", "policy", "episodes", "successful", "max_episodes", "seed", "obs", "image_size", "name",
                 "success_return", "author", "operator", "window_scale", "import_source", "label", "target", "agent",
                 "agent_steps", "optimal", "agent_name", "device", "force", "run_dir"]


@app.command()
@handle_errors
@config_command(
    CollectConfig,
    param("obs", typer.Option(None, "--obs", help="Monolith observations: state | depth | rgb | rgbd \\[default: state]."),
          Optional[str]),
    param("image_size", typer.Option(None, "--image-size", help="Monolith camera image side in pixels \\[default: 48]."),
          Optional[int]),
    param("import_source", typer.Option(None, "--import", help=meta_of(_IMPORT["source"]).help), Optional[str]),
    param("label", typer.Option(None, "--label", help=meta_of(_IMPORT["label"]).help), Optional[str]),
    _run_dir(),
    order=COLLECT_ORDER,
)
def collect(ctx: typer.Context, given: dict, obs: Optional[str], image_size: Optional[int],
            import_source: Optional[str], label: Optional[str], run_dir: Path) -> None:
    """Roll out a policy, record a person, or import a dataset, as a Minari dataset in the run directory.

    --policy human opens a window (camera, top-down view, status): arrows or WASD
    drive, one press = one step; Backspace/Delete discards the episode (new start),
    R re-records it (same start); Esc/Q quits, keeping the completed episodes.
    --import PATH_OR_ID --label LABEL copies an existing dataset after checking its
    spaces against the env. --policy soa trains QR-DQN online until its evaluated
    mean return is in target..target+0.15 of optimal (saved in RUN/agents/soa,
    resumed after an interruption), then collects with it. On MuJoCo envs one SAC training
    (RUN/agents/sac) gives --policy expert (its final snapshot) and --policy soa (the earliest
    snapshot in the band of the share (R - R_random)/(R_ref - R_random), R_ref = --optimal or the
    expert's return). Prints the dataset's path on stdout.
    """
    from uges_cli.commands.collect import collect as run_collect, import_dataset
    from uges_cli.config.collect import collect_config
    from uges_cli.runs import RunDir

    cfg = collect_config(given, obs, image_size, import_source, label)
    title = f"import {label}" if import_source is not None else f"collect {cfg.policy}"
    total = None if import_source is not None else (cfg.episodes if cfg.episodes is not None else cfg.successful)
    unit = "successful" if import_source is None and cfg.episodes is None else "episodes"
    cfg.validate()
    progress = views.CollectProgress(title, total, unit)
    try:
        if import_source is not None:
            result = import_dataset(cfg, RunDir(run_dir), on_start=progress.on_start, on_episode=progress.on_episode)
        else:
            result = run_collect(cfg, RunDir(run_dir), on_episode=progress.on_episode, on_train=progress.on_train)
    finally:
        progress.stop()
    views.print_collected(result, imported=import_source is not None)
    typer.echo(str(result.path))


# --------------------------------------------------------------------------- info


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
    views.print_info(summary, as_table_of_run=isinstance(summary, RunSummary))


# --------------------------------------------------------------------------- mix


@app.command()
@handle_errors
@config_command(MixConfig, _run_dir())
def mix(ctx: typer.Context, given: dict, run_dir: Path) -> None:
    """Mix SOA and expert datasets at a ratio counted in successful trajectories.

    Every episode keeps its source label and gets a role (soa or expert), so the
    trainer can split the mix back into D_SOA and D_H. Prints each dataset's path on stdout.
    """
    from uges_cli.commands.mix import mix as run_mix
    from uges_cli.runs import RunDir

    cfg = MixConfig(**given)
    cfg.validate()
    progress = views.MixProgress()
    try:
        results = run_mix(cfg, RunDir(run_dir), on_progress=progress)
    finally:
        progress.stop()
    views.print_mixed(results)
    for r in results:
        typer.echo(str(r.path))


# --------------------------------------------------------------------------- train


@app.command()
@handle_errors
@config_command(
    TrainConfig,
    param("train_run", typer.Argument(None, help="With --resume: the training run to continue, RUN/train/NAME (or "
                                                 "NAME in --run-dir); its config.json is the configuration.",
                                      show_default=False), Optional[str]),
    _threads(), _run_dir(), exclude_from_file=("resume", "force"),
)
def train(ctx: typer.Context, given: dict, train_run: Optional[str], threads: int, run_dir: Path) -> None:
    """Train CQL on an ensemble of M critics offline, evaluating online as it goes.

    Discrete actions: CQL on QR-DQN critics. Continuous (Box) actions: CQL-SAC.
    `uges train --resume RUN/train/NAME` continues a run with nothing else to retype.

    Prints the training run's folder on stdout.
    """
    from uges_cli.commands.train import train as run_train
    from uges_cli.config.train import resume_hint, train_config
    from uges_cli.runs import RunDir

    cfg, run, saved_threads = train_config(given, train_run, RunDir(run_dir))
    if saved_threads is not None and not was_given(ctx, "threads"):
        threads = saved_threads  # results depend on the thread count: resume with the run's own
    cfg.validate()
    set_torch_threads(threads)
    state["resume"] = lambda: resume_hint(cfg, run)
    progress = views.TrainProgress(f"train {cfg.sampler}", cfg.steps)
    try:
        result = run_train(cfg, run, on_progress=progress)
    finally:
        progress.stop()
    views.print_trained(result)
    typer.echo(str(result.path))


# --------------------------------------------------------------------------- eval, report


@app.command("eval")
@handle_errors
@config_command(EvalConfig)
def eval_command(ctx: typer.Context, given: dict) -> None:
    """Evaluate trained agents online: return, success rate, episode length, normalized score.

    Results are saved in the run directory; prints each result's path on stdout.
    """
    from uges_cli.commands.eval import eval_run

    cfg = EvalConfig(**given)
    cfg.validate()
    outs = eval_run(cfg, on_checkpoint=lambda ck: say(f"evaluating {ck.path} ({cfg.episodes} episodes)"))
    views.print_evaluated(outs, cfg.episodes)
    for o in outs:
        typer.echo(str(o.path))


@app.command()
@handle_errors
@config_command(
    ReportOptions,
    param("runs", typer.Argument(..., help="Run directories and/or training runs (RUN/train/<name>), all on one env."),
          list[Path]),
    param("out", typer.Option(None, "--out", help="Output folder \\[default: <first run>/report]."), Optional[Path]),
    param("force", typer.Option(False, "--force", help="Replace an existing output folder."), bool),
    order=["runs"],
)
def report(ctx: typer.Context, given: dict, runs: list[Path], out: Optional[Path], force: bool) -> None:
    """Compare runs: learning curves with 95% bands, final and best scores, the two sample-complexity measures.

    Writes curves and the expert-data sweep with bands (PNG; SVG, PDF with --format),
    scores (CSV, JSON) and a markdown summary: speed of learning
    (steps to --target of the optimum, UGES against naive) and human-data efficiency
    (how many more expert trajectories naive needs, from a sweep). Prints the output
    folder on stdout.
    """
    from uges_cli.commands.report import report as run_report

    opts = ReportOptions(**given)
    opts.validate()
    res = run_report(runs, opts, out=out, force=force)
    views.print_report(res)
    typer.echo(str(res.out))


@app.command("export")
@handle_errors
def export_command(
    target: Path = typer.Argument(..., help="A training run RUN/train/NAME (its last.pt), or a checkpoint .pt file."),
    fmt: str = typer.Option("torchscript", "--format", help="torchscript | onnx (pip install \"uges\\[onnx]\")."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output file \\[default: RUN/train/NAME/policy.pt or "
                                                           "policy.onnx; policy-STEP.* with --checkpoint]."),
    checkpoint: Optional[int] = typer.Option(None, "--checkpoint", metavar="STEP",
                                             help="Export the checkpoint of this step instead of last.pt."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output file."),
) -> None:
    """Export a trained policy as one file for a robot or another runtime (TorchScript or ONNX).

    Discrete actions: the greedy policy on the ensemble's mean Q; continuous: the
    deterministic actor. Observation preprocessing is inside, so the file takes
    observations as the env returns them. Prints the file's path on stdout.
    """
    from uges_cli.export import export_policy

    path = export_policy(target, fmt, out=out, step=checkpoint, force=force)
    say(f"exported {target} as {fmt}")
    typer.echo(str(path))


# --------------------------------------------------------------------------- run, demo


def _run_recipe_live(recipe, run_dir: Optional[Path], threads: int, again: list[str], jobs: int = 0,
                     executor: str = "local", address: Optional[str] = None) -> None:
    """Run a recipe with a line per step above one live view of the grid, then print the report.

    ``again``: the command line that continues the run after Ctrl-C, less ``--run-dir``.
    ``jobs``, ``executor``, ``address``: where the cells run (:func:`uges_cli.commands.executors.make_executor`).
    A failed cell is listed with its error after the others finish, and the command exits 1.
    """
    import torch

    from uges_cli.commands.run import run_recipe
    from uges_cli.errors import UgesError
    from uges_cli.commands.executors import make_executor
    from uges_cli.cli_grid_progress import GridProgress
    from uges_cli.runs import RunDir

    set_torch_threads(threads)
    cells = make_executor(executor, jobs, torch.get_num_threads(), address)  # threads 0: torch's default, made explicit
    run = RunDir(run_dir or Path("runs") / recipe.name)
    say(f"recipe {recipe.name} ({recipe.source}) -> {run.path}")
    if recipe.info.reproduces:
        say(f"reproduces: {recipe.info.reproduces}")
    n_cells = len(recipe.train_configs())
    say(f"{n_cells} cells (training run + evaluation): {cells.describe_plan()}")
    state["resume"] = shlex.join([*again, "--run-dir", str(run.path)] + (["--threads", str(threads)] if threads != 1 else []))
    with GridProgress(recipe.train_configs()) as progress:
        outcome = run_recipe(recipe, run, on_event=progress.on_event, on_train_progress=progress.on_train,
                             executor=cells)
    skipped = outcome.count("skipped")
    say(f"done in {outcome.seconds:.0f}s ({len(outcome.steps)} steps, {skipped} already complete)")
    if outcome.failures:
        for f in outcome.failures:
            say(f"failed: {f.name} ({f.step}): {f.error}")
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
    threads: int = typer.Option(1, "--threads", help=THREADS_HELP),
    jobs: int = typer.Option(0, "--jobs", "-j", help="Cells (a training run with its evaluation) at a time, in worker processes or Ray tasks (0 = as many as the cores hold at --threads each). Results are the same bit for bit whatever the count."),
    executor: str = typer.Option("local", "--executor", help="Where cells run: local (this machine) | ray (pip install \"uges\\[ray]\")."),
    address: Optional[str] = typer.Option(None, "--address", help="With --executor ray: the cluster to run on (auto | HOST:PORT); the run directory must be on storage every node mounts at the same path \\[default: start a local Ray instance]."),
) -> None:
    """Run a recipe end to end (collect, mix, train each sampler x seed, eval, report) into one run directory.

    Steps already complete are skipped and an interrupted training run resumes, so a
    killed run continues where it stopped. The datasets are made first; then the
    cells run --jobs at a time (on this machine, or on Ray with --executor ray); a
    failed cell does not stop the others. Prints the report folder on stdout.
    """
    from uges_cli.recipes import load_recipe

    _run_recipe_live(load_recipe(recipe, set_ or []), run_dir, threads, ["uges", "run", str(recipe), *_sets(set_)],
                     jobs, executor, address)


@app.command()
@handle_errors
def demo(
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override a value of the demo recipe."),
    run_dir: Path = typer.Option(Path("runs/demo"), "--run-dir", help=RUN_DIR_HELP),
    threads: int = typer.Option(1, "--threads", help=THREADS_HELP),
    jobs: int = typer.Option(0, "--jobs", "-j", help="Cells (a training run with its evaluation) at a time, in worker processes or Ray tasks (0 = as many as the cores hold at --threads each). Results are the same bit for bit whatever the count."),
    executor: str = typer.Option("local", "--executor", help="Where cells run: local (this machine) | ray (pip install \"uges\\[ray]\")."),
    address: Optional[str] = typer.Option(None, "--address", help="With --executor ray: the cluster to run on (auto | HOST:PORT); the run directory must be on storage every node mounts at the same path \\[default: start a local Ray instance]."),
) -> None:
    """The smallest meaningful comparison, UGES against naive on Monolith, on the embedded recipe.

    No downloads; a few minutes on 2 CPU cores; ends with the comparison table and the
    plot's path (the report folder on stdout).
    """
    from uges_cli.recipes import demo_recipe

    _run_recipe_live(demo_recipe(set_ or []), run_dir, threads, ["uges", "demo", *_sets(set_)], jobs, executor, address)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
