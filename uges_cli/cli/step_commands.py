"""The commands of the pipeline's steps (collect, mix, train, eval, report), and info and export.

Each parses its options (built from its config dataclass, :mod:`uges_cli.config`),
calls one library function and prints: progress and tables on stderr
(:mod:`uges_cli.cli.views`), the path of what it produced on stdout.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from uges_cli.cli import views
from uges_cli.cli.support import (
    check_threads,
    echo_paths,
    handle_errors,
    say,
    set_torch_threads,
    state,
)
from uges_cli.cli.typer_app import app, run_dir_param, threads_param
from uges_cli.config import (
    CollectCommand,
    EvalConfig,
    ExportConfig,
    ExportDatasetConfig,
    InfoConfig,
    MixConfig,
    ReportCommand,
    TrainConfig,
)
from uges_cli.config.cli_params import config_command, param, was_given
from uges_cli.config.collect import CLI_ORDER as COLLECT_ORDER
from uges_cli.config.train import HELP_PANELS as TRAIN_PANELS


@app.command()
@handle_errors
@config_command(CollectCommand, run_dir_param(), order=COLLECT_ORDER)
def collect(ctx: typer.Context, given: dict, run_dir: Path) -> None:
    """Roll out a policy, record a person, or import a dataset, as a Minari dataset in the run directory.

    --policy human opens a window (camera, top-down view, status): arrows or WASD
    drive, one press = one step; Backspace/Delete discards the episode (new start),
    R re-records it (same start); Esc/Q quits, keeping the completed episodes.
    --device gamepad drives with a gamepad's d-pad or left stick (B discards, Y
    re-records, Back quits). The window stays on the last result until a key is
    pressed (--no-hold: it closes at once).

    --import PATH_OR_ID --label LABEL copies an existing dataset after checking its
    spaces against the env.

    --policy soa trains QR-DQN online until its evaluated mean return is in
    target..target+0.15 of optimal (saved in RUN/agents/soa, resumed after an
    interruption), then collects with it. On MuJoCo envs one SAC training
    (RUN/agents/sac) gives --policy expert (its final snapshot) and --policy soa
    (the earliest snapshot in the band of the share (R - R_random)/(R_ref -
    R_random), R_ref = --optimal or the expert's return).

    Prints the dataset's path on stdout. Every option's value is checked, whatever
    the policy.
    """
    from uges_cli.commands.collect import collect as run_collect
    from uges_cli.commands.collect import import_dataset
    from uges_cli.config.collect import ImportConfig, collect_config
    from uges_cli.run.run_dir import RunDir

    cfg = collect_config(given)
    importing = isinstance(cfg, ImportConfig)
    cfg.validate()
    with views.CollectProgress.of(cfg, importing) as progress:
        if importing:
            result = import_dataset(cfg, RunDir(run_dir), on_start=progress.on_start, on_episode=progress.on_episode)
        else:
            result = run_collect(cfg, RunDir(run_dir), on_episode=progress.on_episode, on_train=progress.on_train)
    views.print_collected(result, imported=importing)
    echo_paths([result])


@app.command()
@handle_errors
@config_command(InfoConfig)
def info(ctx: typer.Context, given: dict) -> None:
    """Show what a dataset or a run directory holds."""
    from uges_cli.commands.info import RunSummary
    from uges_cli.commands.info import info as run_info
    from uges_cli.run.run_dir import RunDir

    cfg = InfoConfig(**given)
    summary = run_info(cfg.target, RunDir(cfg.run_dir) if cfg.run_dir else None)
    if cfg.json:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
        return
    views.print_info(summary, as_table_of_run=isinstance(summary, RunSummary))


@app.command()
@handle_errors
@config_command(MixConfig, run_dir_param())
def mix(ctx: typer.Context, given: dict, run_dir: Path) -> None:
    """Mix SOA and expert datasets at a ratio counted in successful trajectories.

    Every episode keeps its source label and gets a role (soa or expert), so the
    trainer can split the mix back into D_SOA and D_H. Prints each dataset's path on stdout.
    """
    from uges_cli.commands.mix import mix as run_mix
    from uges_cli.run.run_dir import RunDir

    cfg = MixConfig(**given)
    cfg.validate()
    with views.MixProgress() as progress:
        results = run_mix(cfg, RunDir(run_dir), on_progress=progress)
    views.print_mixed(results)
    echo_paths(results)


@app.command()
@handle_errors
@config_command(
    TrainConfig,
    param("train_run", typer.Argument(None, help="With --resume: the training run to continue, RUN/train/NAME (or "
                                                 "NAME in --run-dir); its config.json is the configuration.",
                                      show_default=False), Optional[str]),
    threads_param(), run_dir_param(), exclude_from_file=("resume", "force"), panels=TRAIN_PANELS,
)
def train(ctx: typer.Context, given: dict, train_run: Optional[str], threads: int, run_dir: Path) -> None:
    """Train CQL on an ensemble of M critics offline, evaluating online as it goes.

    Discrete actions: CQL on QR-DQN critics; Box actions: CQL-SAC; --algo bc:
    behaviour cloning. `uges train --resume RUN/train/NAME` continues a run.
    Every option is checked, even one the sampler does not read. Prints the
    training run's folder on stdout.
    """
    from uges_cli.commands.train import train as run_train
    from uges_cli.config.saved_runs import resume_hint, train_config
    from uges_cli.run.run_dir import RunDir

    check_threads(threads)  # at the door, before a resumed run's config is read
    cfg, run, saved_threads = train_config(given, train_run, RunDir(run_dir))
    if saved_threads is not None and not was_given(ctx, "threads"):
        threads = saved_threads  # results depend on the thread count: resume with the run's own
    cfg.validate()
    set_torch_threads(threads)
    state["resume"] = lambda: resume_hint(cfg, run)
    with views.TrainProgress(f"train {cfg.sampler}", cfg.steps) as progress:
        result = run_train(cfg, run, on_progress=progress)
    views.print_trained(result)
    echo_paths([result])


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
    echo_paths(outs)


@app.command()
@handle_errors
@config_command(ReportCommand, order=["runs"])
def report(ctx: typer.Context, given: dict) -> None:
    """Compare runs: learning curves with 95% bands, final and best scores, the two sample-complexity measures.

    Writes curves and the expert-data sweep with bands (PNG; SVG, PDF with --format),
    scores (CSV, JSON) and a markdown summary: speed of learning
    (steps to --target of the optimum, UGES against naive) and human-data efficiency
    (how many more expert trajectories naive needs, from a sweep). Prints the output
    folder on stdout.
    """
    from uges_cli.commands.report import report as run_report

    cmd = ReportCommand(**given)
    opts = cmd.options()
    opts.validate()
    res = run_report(cmd.runs, opts, out=cmd.out, force=cmd.force)
    views.print_report(res)
    typer.echo(str(res.out))


@app.command("export")
@handle_errors
@config_command(ExportConfig)
def export_command(ctx: typer.Context, given: dict) -> None:
    """Export a trained policy as one file for a robot or another runtime (TorchScript or ONNX).

    Discrete actions: the greedy policy on the ensemble's mean Q; continuous: the
    deterministic actor. Observation preprocessing is inside, so the file takes
    observations as the env returns them. Prints the file's path on stdout.
    """
    from uges_cli.commands.export import export_policy

    cfg = ExportConfig(**given)
    cfg.validate()
    path = export_policy(Path(cfg.target), cfg.format, out=cfg.out, step=cfg.checkpoint, force=cfg.force)
    say(f"exported {cfg.target} as {cfg.format}")
    typer.echo(str(path))


@app.command("export-dataset")
@handle_errors
@config_command(ExportDatasetConfig, run_dir_param(), order=["dataset"])
def export_dataset_command(ctx: typer.Context, given: dict, run_dir: Path) -> None:
    """Write a dataset as a LeRobot v3.0 folder (lerobot loads it).

    --format lerobot: state observations, Discrete or Box actions, rewards (next.reward), ends
    (next.done, next.success); meta/uges.json keeps the labels, so `uges collect
    --import OUT --label L` reads it back as it was. Prints the folder on stdout.
    """
    from uges_cli.commands.export_dataset import export_dataset
    from uges_cli.run.run_dir import RunDir

    cfg = ExportDatasetConfig(**given)
    cfg.validate()
    res = export_dataset(cfg, RunDir(run_dir) if run_dir.is_dir() else None)
    say(f"exported {res.episodes} episodes ({res.frames} frames) as {cfg.format}: {', '.join(res.features[:5])}")
    typer.echo(str(res.path))
