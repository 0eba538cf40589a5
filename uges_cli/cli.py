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


THREADS_HELP = (
    "Torch CPU threads for training and evaluation (0 = torch's default, one per core). At batch 32 a "
    "second thread gains little, and on a busy 2-core machine it made training 4-7x slower. "
    "Results depend on it: resume with the same value."
)


def set_torch_threads(threads: int) -> None:
    """Apply --threads (0 keeps torch's default)."""
    from uges_cli.errors import UsageError

    if threads < 0:
        raise UsageError(f"--threads must be 0 or more, got {threads}")
    if threads:
        import torch

        torch.set_num_threads(threads)


# --------------------------------------------------------------------------- collect


@app.command()
@handle_errors
def collect(
    env: Optional[str] = typer.Option(None, "--env", help="Gymnasium env id: uges/Monolith-v0, HalfCheetah-v5, Ant-v5 \\[default: uges/Monolith-v0; with --import: the env the dataset records]."),
    policy: Optional[str] = typer.Option(None, "--policy", help="Who acts: random | scripted | soa (a sub-optimal agent, trained first unless --agent or a matching one in RUN/agents: QR-DQN on Monolith, a SAC snapshot on MuJoCo) | expert (MuJoCo: the fully trained SAC agent) | human (a person at the keyboard, in a window) \\[default: scripted]."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Collect exactly this many episodes."),
    successful: Optional[int] = typer.Option(None, "--successful", help="Collect until this many successful trajectories."),
    max_episodes: Optional[int] = typer.Option(None, "--max-episodes", help="With --successful: give up after this many episodes \\[default: 50 x N]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Base seed; the same seed gives the same dataset (human: the same start poses) \\[default: 0]."),
    obs: Optional[str] = typer.Option(None, "--obs", help="Monolith observations: state | depth | rgb | rgbd \\[default: state]."),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Monolith camera image side in pixels \\[default: 48]."),
    name: Optional[str] = typer.Option(None, "--name", help="Dataset name in the run \\[default: the policy's name; with --import: the label]."),
    success_return: Optional[float] = typer.Option(None, "--success-return", help="Dense tasks: an episode succeeds when its return reaches this."),
    author: Optional[str] = typer.Option(None, "--author", help="Recorded in the dataset \\[default: your login; --import: the source's author]."),
    operator: Optional[str] = typer.Option(None, "--operator", help="--policy human: who drives; stored with every episode and as the dataset's author \\[default: your login]."),
    window_scale: Optional[float] = typer.Option(None, "--window-scale", help="--policy human: size of the window's views, 1 = 256 pixels \\[default: 1]."),
    import_source: Optional[str] = typer.Option(None, "--import", help="Import this Minari dataset instead of collecting: a dataset folder, or an id under MINARI_DATASETS_PATH (else ~/.minari/datasets). Nothing is downloaded."),
    label: Optional[str] = typer.Option(None, "--label", help="With --import: the source label every episode gets (human, soa, ...)."),
    target: Optional[float] = typer.Option(None, "--target", help="--policy soa: train the agent to this fraction of optimal, in (0, 1]; accepted: target..target+0.15 (MuJoCo: of the share (R - R_random)/(R_ref - R_random)) \\[default: 0.6]."),
    agent: Optional[str] = typer.Option(None, "--agent", help="--policy soa|expert: collect with this trained agent (QR-DQN: agent.pt or its folder; SAC: its folder); nothing is trained."),
    agent_steps: Optional[int] = typer.Option(None, "--agent-steps", help="--policy soa|expert: training budget in env steps \\[default: 100000 for QR-DQN, 1000000 for SAC]."),
    optimal: Optional[float] = typer.Option(None, "--optimal", help="--policy soa|expert: the optimal mean return \\[default: the env's reference; Monolith: the scripted expert's measured success rate; MuJoCo: R_ref, e.g. a D4RL reference score, default the trained expert's measured return]."),
    agent_name: Optional[str] = typer.Option(None, "--agent-name", help="--policy soa|expert: the agent's folder RUN/agents/NAME, reused when it matches env, obs, target and optimal (SAC: env, options, seed and --agent-steps) \\[default: soa; SAC: sac]."),
    device: Optional[str] = typer.Option(None, "--device", help="--policy soa|expert on MuJoCo: torch device of the SAC training, cpu or cuda \\[default: cpu]."),
    force: bool = typer.Option(False, "--force", help="Replace a dataset of the same name."),
    run_dir: Path = typer.Option(Path("runs/default"), "--run-dir", help=RUN_DIR_HELP),
) -> None:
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
    from uges_cli.commands.collect import CollectConfig, ImportConfig, collect as run_collect, import_dataset
    from uges_cli.errors import UsageError
    from uges_cli.runs import RunDir

    env_options = _parse_env_options(obs, image_size)
    if import_source is not None:
        not_for_import = {"--policy": policy, "--episodes": episodes, "--successful": successful,
                          "--max-episodes": max_episodes, "--seed": seed, "--operator": operator,
                          "--window-scale": window_scale, "--target": target, "--agent": agent,
                          "--agent-steps": agent_steps, "--optimal": optimal, "--agent-name": agent_name,
                          "--device": device}
        given = [flag for flag, value in not_for_import.items() if value is not None]
        if given:
            raise UsageError(f"{', '.join(given)}: not with --import (it copies every episode of the dataset)")
        if label is None:
            raise UsageError("--import needs --label, the source label of its episodes (e.g. human or soa)")
        icfg = ImportConfig(source=import_source, label=label, env=env, env_options=env_options, name=name,
                            force=force, success_return=success_return, author=author)
        icfg.validate()
        title, total, unit = f"import {label}", None, "episodes"
    else:
        if label is not None:
            raise UsageError("--label is for --import (collected episodes are labelled with their policy)")
        cfg = CollectConfig(
            env=env or "uges/Monolith-v0", policy=policy or "scripted", episodes=episodes, successful=successful,
            max_episodes=max_episodes, seed=0 if seed is None else seed, env_options=env_options, name=name,
            force=force, success_return=success_return, author=author, operator=operator,
            window_scale=1.0 if window_scale is None else window_scale,
            target=target, agent=agent, agent_steps=agent_steps, optimal=optimal, agent_name=agent_name,
            device=device,
        )
        cfg.validate()
        title = f"collect {cfg.policy}"
        total = episodes if episodes is not None else successful
        unit = "episodes" if episodes is not None else "successful"
    progress = Progress(
        TextColumn(title), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
        TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), console=err,
    )
    task = progress.add_task("collect", total=total, detail="", start=False)

    # --policy soa|expert: training progress first (rich shows one live display at a time).
    train_progress = Progress(
        TextColumn("train {task.fields[agent]}"), BarColumn(), MofNCompleteColumn(), TextColumn("env steps"),
        TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), console=err,
    )
    train_state: dict[str, Any] = {"eval": "eval -"}

    def on_train(rec: dict) -> None:
        kind = rec["kind"]
        if kind == "start":
            train_progress.start()
            lo, hi = rec["band"] or (None, None)  # SAC: no band while training (it is chosen after)
            train_state["band"] = f" (band {lo:.2f}..{hi:.2f})" if lo is not None else ""
            train_state["task"] = train_progress.add_task("train", total=rec["agent_steps"], completed=rec["step"],
                                                          agent=rec.get("agent", "soa"),
                                                          detail=("resumed " if rec["resumed"] else "") + train_state["band"])
            return
        if "task" not in train_state:
            return
        if kind == "eval" and not rec.get("snapshot"):
            train_state["eval"] = f"eval {rec['return_mean']:.2f}"
        elif kind == "restart":
            train_state["eval"] = f"overshot, restart {rec['attempt']}"
        if kind in ("train", "eval", "restart"):
            eps = f"eps {rec['epsilon']:.2f} " if "epsilon" in rec else ""
            completed = rec.get("at_step", rec["step"])
            train_progress.update(train_state["task"], completed=completed,
                                  detail=f"{eps}{train_state['eval']}{train_state['band']}")

    def show() -> None:
        # Started at the first news, so that a refusal prints nothing but its error.
        if train_progress.live.is_started:
            train_progress.stop()
        if not progress.live.is_started:
            progress.start()
            progress.start_task(task)

    def on_start(n: int) -> None:
        show()
        progress.update(task, total=n)

    def on_episode(n: int, ok: int, steps: int) -> None:
        show()
        progress.update(task, completed=n if unit == "episodes" else ok, detail=f"{n} ep, {ok} ok, {steps} steps")

    try:
        if import_source is not None:
            result = import_dataset(icfg, RunDir(run_dir), on_start=on_start, on_episode=on_episode)
        else:
            result = run_collect(cfg, RunDir(run_dir), on_episode=on_episode, on_train=on_train)
    finally:
        train_progress.stop()
        progress.stop()
    s = result.stats
    table = Table(title=f"{'imported' if import_source is not None else 'collected'} {result.path.name}", show_header=True)
    for col in ("episodes", "steps", "successful", "success rate", "mean return", "mean length", "steps/s"):
        table.add_column(col, justify="right")
    table.add_row(str(s.episodes), str(s.steps), str(s.successful), f"{s.success_rate:.1%}",
                  f"{s.mean_return:.3f}", f"{s.mean_length:.1f}", f"{result.steps_per_s:,.0f}")
    err.print(table)
    for note in result.notes:
        err.print(f"[yellow]note:[/] {note}", highlight=False, soft_wrap=True)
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


# --------------------------------------------------------------------------- train


def _parse_widths(text: str) -> list[int]:
    from uges_cli.errors import UsageError

    try:
        widths = [int(w) for w in text.split(",") if w.strip()]
    except ValueError:
        raise UsageError(f"--hidden takes comma-separated positive integers, got {text!r}") from None
    if not widths or min(widths) <= 0:
        raise UsageError(f"--hidden takes comma-separated positive integers, got {text!r}")
    return widths


@app.command()
@handle_errors
def train(
    dataset: str = typer.Option("mix", "--dataset", help="Dataset: its name in --run-dir, its id, or a path."),
    algo: str = typer.Option("auto", "--algo", help="auto (from the dataset's actions) | discrete-cql (Discrete) | cql-sac (Box)."),
    sampler: str = typer.Option("uges", "--sampler", help="naive | uges | soa-only | expert-only | ratio."),
    threshold: str = typer.Option("auto", "--threshold", help="UGES eps: 'auto' (relative to sigma's running mean) or a positive number in units of Q."),
    threshold_scale: float = typer.Option(1.0, "--threshold-scale", help="With --threshold auto: expert batch when sigma > scale x running mean."),
    expert_ratio: float = typer.Option(0.5, "--expert-ratio", help="With --sampler ratio: expert share of every batch."),
    steps: int = typer.Option(50_000, "--steps", help="Gradient steps."),
    seed: int = typer.Option(0, "--seed", help="Seeds network init and the sampler."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="\\[default: 32 discrete-cql, 256 cql-sac]"),
    n_critics: int = typer.Option(10, "--critics", help="Ensemble size M."),
    n_quantiles: int = typer.Option(200, "--quantiles", help="discrete-cql: QR-DQN quantiles per action (1 = mean Q)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Critic learning rate \\[default: 1e-4 discrete-cql, 3e-4 cql-sac]."),
    gamma: float = typer.Option(0.99, "--gamma"),
    alpha: Optional[float] = typer.Option(None, "--alpha", help="CQL conservative weight \\[default: 4 discrete-cql (d3rlpy's QR Atari setting), 5 cql-sac (d3rlpy's CQL)]."),
    target_update_interval: int = typer.Option(500, "--target-update", help="discrete-cql: steps between target-network copies."),
    hidden: str = typer.Option("256,256", "--hidden", help="Hidden layer widths of each critic (and of the cql-sac actor), comma-separated."),
    actor_lr: Optional[float] = typer.Option(None, "--actor-lr", help="cql-sac: actor learning rate \\[default: 1e-4]."),
    n_action_samples: int = typer.Option(10, "--action-samples", help="cql-sac: actions sampled per state for CQL's logsumexp."),
    auto_alpha: bool = typer.Option(True, "--auto-alpha/--fixed-alpha", help="cql-sac: learn CQL's Lagrange multiplier (d3rlpy's default) or keep it at 1."),
    alpha_threshold: float = typer.Option(10.0, "--alpha-threshold", help="cql-sac: the conservative gap the Lagrangian aims for."),
    actor_reduction: str = typer.Option("min", "--actor-reduction", help="cql-sac: the actor maximises the min (pessimistic) or the mean of the M critics."),
    precision: str = typer.Option("auto", "--precision", help="cql-sac: auto | fp32 | bf16 for the conservative term's sampled actions (auto: bf16 on CPUs with AVX512-BF16/AMX)."),
    eval_every: int = typer.Option(5000, "--eval-every", help="Steps between online evaluations (0: start and end only)."),
    eval_episodes: int = typer.Option(20, "--eval-episodes"),
    checkpoint_every: int = typer.Option(5000, "--checkpoint-every"),
    log_every: int = typer.Option(500, "--log-every", help="Steps per metrics line."),
    name: Optional[str] = typer.Option(None, "--name", help="Training run name \\[default: <dataset>-<sampler>-s<seed>]."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run from its last checkpoint."),
    threads: int = typer.Option(1, "--threads", help=THREADS_HELP),
    force: bool = typer.Option(False, "--force", help="Discard an existing run of the same name and start again."),
    run_dir: Path = typer.Option(Path("runs/default"), "--run-dir", help=RUN_DIR_HELP),
) -> None:
    """Train CQL on an ensemble of M critics offline, evaluating online as it goes.

    Discrete actions: CQL on QR-DQN critics. Continuous (Box) actions: CQL-SAC.

    Prints the training run's folder on stdout.
    """
    from uges_cli.commands.train import TrainConfig, train as run_train
    from uges_cli.runs import RunDir

    cfg = TrainConfig(
        dataset=dataset, sampler=sampler, threshold=threshold, threshold_scale=threshold_scale,
        expert_ratio=expert_ratio, steps=steps, seed=seed, batch_size=batch_size, n_critics=n_critics,
        n_quantiles=n_quantiles, lr=lr, gamma=gamma, alpha=alpha, target_update_interval=target_update_interval,
        hidden=_parse_widths(hidden), algo=algo, actor_lr=actor_lr, n_action_samples=n_action_samples,
        auto_alpha=auto_alpha, alpha_threshold=alpha_threshold, actor_reduction=actor_reduction, precision=precision, eval_every=eval_every, eval_episodes=eval_episodes, checkpoint_every=checkpoint_every,
        log_every=log_every, name=name, device=device, resume=resume, force=force,
    )
    cfg.validate()
    set_torch_threads(threads)
    last = {"eval": "-", "train": ""}
    with Progress(
        TextColumn(f"train {sampler}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[detail]}"),
        TimeElapsedColumn(), console=err,
    ) as progress:
        task = progress.add_task("train", total=steps, detail="")

        def on_progress(rec: dict) -> None:
            if rec["kind"] == "eval":
                last["eval"] = f"eval return {rec['return_mean']:.2f} success {rec['success_rate']:.0%}"
            else:
                last["train"] = (f"loss {rec['loss']:.3f} sigma {rec['sigma']:.3g} "
                                 f"expert {rec['expert_share']:.0%} {rec['steps_per_s']:.0f} steps/s")
            progress.update(task, completed=rec["step"], detail=f"{last['train']} | {last['eval']}")

        result = run_train(cfg, RunDir(run_dir), on_progress=on_progress)
    t = Table(title=f"trained {result.path.name}")
    for col in ("", "return", "success", "normalized"):
        t.add_column(col, justify="right")
    for label, ev in (("start", result.first_eval), ("end", result.final_eval)):
        if ev:
            ns = ev.get("normalized_score")
            t.add_row(f"{label} (step {ev['step']})", f"{ev['return_mean']:.3f}", f"{ev['success_rate']:.0%}",
                      "-" if ns is None else f"{ns:.1f}")
    err.print(t)
    err.print(f"{result.steps_per_s:,.1f} gradient steps/s")
    typer.echo(str(result.path))


# --------------------------------------------------------------------------- eval


@app.command("eval")
@handle_errors
def eval_command(
    target: Path = typer.Argument(
        ..., help="A run directory (every training run in it), a training run (RUN/train/<name>) or a checkpoint (.pt)."),
    episodes: int = typer.Option(50, "--episodes", help="Online episodes per checkpoint, from fixed evaluation seeds."),
    video: Optional[Path] = typer.Option(
        None, "--video", help="Also write one episode from the top-down camera: a .gif, or an .mp4 when imageio is installed."),
    env: Optional[str] = typer.Option(None, "--env", help="Refuse a checkpoint trained on another env."),
    out: Optional[Path] = typer.Option(None, "--out", help="Result JSON \\[default: RUN/eval/<train-name>\\[-<step>].json]."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Replace an existing result or video."),
) -> None:
    """Evaluate trained agents online: return, success rate, episode length, normalized score.

    Results are saved in the run directory; prints each result's path on stdout.
    """
    from uges_cli.commands.eval import EvalConfig, eval_run

    cfg = EvalConfig(target=str(target), episodes=episodes, video=str(video) if video else None, env=env,
                     out=str(out) if out else None, force=force, device=device)
    outs = eval_run(cfg, on_checkpoint=lambda ck: err.print(f"evaluating {ck.path} ({episodes} episodes)",
                                                                highlight=False, soft_wrap=True))
    t = Table(title=f"evaluation, {episodes} episodes each")
    for col in ("training run", "step", "return", "success", "length", "normalized"):
        t.add_column(col, justify="left" if col == "training run" else "right")
    for o in outs:
        r = o.result
        t.add_row(o.train_name, str(o.step), f"{r.return_mean:.3f} ± {r.return_std:.3f}", f"{r.success_rate:.0%}",
                  f"{r.length_mean:.1f}", "-" if r.normalized_score is None else f"{r.normalized_score:.1f}")
    err.print(t)
    for o in outs:
        if o.video is not None:
            err.print(f"video: {o.video}")
        typer.echo(str(o.path))


# --------------------------------------------------------------------------- report


def _print_report(res) -> None:
    """The comparison table and the sample-complexity measures, on stderr."""
    from rich import box

    from uges_cli.commands.report import headline, score_rows

    rep = res.report
    o = rep.options

    def f(v, d=3):
        return "-" if v is None or v != v else (f"{v:.{d}g}" if abs(v) < 1000 else f"{v:,.0f}")

    def k(v):  # gradient steps, compact: 45k
        return "-" if v is None or v != v else (f"{v / 1000:.3g}k" if abs(v) >= 1000 else f"{v:.0f}")

    rows = score_rows(rep)
    with_eval = any(r["eval_mean"] is not None for r in rows)
    t = Table(title=f"{rep.env_id}: {o.metric} (threshold {rep.threshold:.3g})", title_justify="left",
              box=box.SIMPLE_HEAD, padding=(0, 1), collapse_padding=True, pad_edge=False)
    for col in ("data", "sampler", "n", "steps", "final", f"{o.ci:.0%} CI", "best", "to thr.", "AUC"):
        t.add_column(col, justify="left" if col in ("data", "sampler") else "right", no_wrap=True)
    if with_eval:
        t.add_column("eval", justify="right", no_wrap=True)
    for r in rows:
        cells = [r["data"], r["sampler"], str(r["seeds"]), k(r["last_step"]), f(r["final_mean"]),
                 f"{f(r['final_lo'], 2)}-{f(r['final_hi'], 2)}", f(r["best"]),
                 k(r["steps_to_target"]) if r["steps_to_target"] is not None else "never", f(r["auc"])]
        if with_eval:
            cells.append(f(r["eval_mean"]))
        t.add_row(*cells)
    err.print(t)
    for line in headline(rep):
        err.print(line, highlight=False, soft_wrap=True)
    for note in rep.notes:
        err.print(f"note: {note}", highlight=False, soft_wrap=True)
    err.print(f"plot: {res.plot}", highlight=False, soft_wrap=True)


@app.command()
@handle_errors
def report(
    runs: list[Path] = typer.Argument(..., help="Run directories and/or training runs (RUN/train/<name>), all on one env."),
    metric: str = typer.Option("return", "--metric", help="return | success | normalized."),
    target: float = typer.Option(0.8, "--target", help="Share of the reference optimum that counts as learned."),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="An absolute threshold in the metric's units instead of --target."),
    match: str = typer.Option("auc", "--match", help="How naive 'follows' UGES in the expert-data sweep: auc (whole curve) | final."),
    tolerance: float = typer.Option(0.05, "--tolerance", help="Naive matches UGES within this share of the optimum."),
    uges_expert: Optional[int] = typer.Option(None, "--uges-expert", help="Expert trajectories of the UGES runs the multiplier starts from \\[default: each]."),
    uges: str = typer.Option("uges", "--uges-sampler", help="The sampler measured."),
    baseline: str = typer.Option("naive", "--baseline", help="The sampler it is compared with."),
    n_boot: int = typer.Option(2000, "--n-boot", help="Bootstrap resamples."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder \\[default: <first run>/report]."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output folder."),
) -> None:
    """Compare runs: learning curves with 95% bands, final and best scores, the two sample-complexity measures.

    Writes curves (PNG), scores (CSV, JSON) and a markdown summary: speed of learning
    (steps to --target of the optimum, UGES against naive) and human-data efficiency
    (how many more expert trajectories naive needs, from a sweep). Prints the output
    folder on stdout.
    """
    from uges_cli.commands.report import report as run_report
    from uges_cli.reporting import ReportOptions

    opts = ReportOptions(metric=metric, target=target, threshold=threshold, match=match, tolerance=tolerance,
                         uges=uges, baseline=baseline, uges_expert=uges_expert, n_boot=n_boot)
    res = run_report(runs, opts, out=out, force=force)
    _print_report(res)
    typer.echo(str(res.out))


# --------------------------------------------------------------------------- run, demo


def _run_recipe_live(recipe, run_dir: Optional[Path], threads: int) -> None:
    """Run a recipe with a line per step and a live bar for training, then print the report."""
    from uges_cli.commands.run import run_recipe
    from uges_cli.runs import RunDir

    set_torch_threads(threads)
    run = RunDir(run_dir or Path("runs") / recipe.name)
    err.print(f"recipe {recipe.name} ({recipe.source}) -> {run.path}", highlight=False)
    if recipe.info.reproduces:
        err.print(f"reproduces: {recipe.info.reproduces}", highlight=False, soft_wrap=True)
    progress = Progress(TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
                        TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), console=err, transient=True)
    tasks: dict[str, Any] = {}
    say = progress.console.print  # lines print above the live bar

    def on_event(ev) -> None:
        head = f"[{ev.index}/{ev.total}] {ev.kind} {ev.label}"
        if ev.status in ("start", "resumed"):
            if ev.status == "resumed":
                say(f"{head}: resuming from its last checkpoint", highlight=False)
            return
        if ev.label in tasks:
            progress.remove_task(tasks.pop(ev.label))
        took = f" in {ev.seconds:.1f}s" if ev.status == "done" else ""
        say(f"{head}: {ev.status}{took}" + (f" ({ev.detail})" if ev.detail else ""), highlight=False, soft_wrap=True)

    def on_train(cfg, rec) -> None:
        name = cfg.run_name(cfg.dataset)
        if name not in tasks:
            tasks[name] = progress.add_task(f"train {name}", total=cfg.steps, detail="")
        detail = ""
        if rec.get("kind") == "eval":
            detail = f"eval return {rec['return_mean']:.2f}, success {rec['success_rate']:.0%}"
        elif rec.get("kind") == "train":
            detail = f"{rec.get('steps_per_s', 0):.0f} steps/s, expert share {rec.get('expert_share', 0):.2f}"
        progress.update(tasks[name], completed=rec.get("step", 0), **({"detail": detail} if detail else {}))

    progress.start()
    try:
        outcome = run_recipe(recipe, run, on_event=on_event, on_train_progress=on_train)
    finally:
        progress.stop()
    skipped = outcome.count("skipped")
    err.print(f"done in {outcome.seconds:.0f}s ({len(outcome.steps)} steps, {skipped} already complete)",
              highlight=False)
    _print_report(outcome.report)
    typer.echo(str(outcome.report.out))


@app.command("run")
@handle_errors
def run_command(
    recipe: Path = typer.Argument(..., help="A recipe TOML file (see recipes/README.md)."),
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                             help="Override a recipe value, e.g. train.steps=2000 or train.seeds=[0,1,2] (repeatable)."),
    run_dir: Optional[Path] = typer.Option(None, "--run-dir", help="Run directory \\[default: runs/<recipe name>]."),
    threads: int = typer.Option(1, "--threads", help=THREADS_HELP),
) -> None:
    """Run a recipe end to end (collect, mix, train each sampler x seed, eval, report) into one run directory.

    Steps already complete are skipped and an interrupted training run resumes, so a
    killed run continues where it stopped. Prints the report folder on stdout.
    """
    from uges_cli.recipes import load_recipe

    _run_recipe_live(load_recipe(recipe, set_ or []), run_dir, threads)


@app.command()
@handle_errors
def demo(
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override a value of the demo recipe."),
    run_dir: Path = typer.Option(Path("runs/demo"), "--run-dir", help=RUN_DIR_HELP),
    threads: int = typer.Option(1, "--threads", help=THREADS_HELP),
) -> None:
    """The smallest meaningful comparison, UGES against naive on Monolith, on the embedded recipe.

    No downloads; a few minutes on 2 CPU cores (3 measured); ends with the comparison table and the
    plot's path (the report folder on stdout).
    """
    from uges_cli.recipes import demo_recipe

    _run_recipe_live(demo_recipe(set_ or []), run_dir, threads)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
