"""``uges run``: execute a recipe into one run directory, step by step, resumably.

Steps run in order, collect -> mix -> train (each dataset x sampler x seed) ->
eval -> report, and each first checks whether its output is already there:

- a dataset is skipped when it exists and the manifest's entry for it records the
  same config (an existing dataset made with another config is an error: the run
  directory belongs to another experiment);
- a mix with a sweep is made one output at a time, so a sweep killed half-way
  redoes only the missing datasets;
- a training run is skipped when its ``last.pt`` is at the final step and its
  metrics hold the final evaluation; one with a ``last.pt`` below that resumes
  (``resume=True``: exactly the uninterrupted result); one killed before its first
  checkpoint starts over; one whose config.json differs from the recipe's is an error;
- an evaluation is skipped when ``RUN/eval/<name>.json`` is for the final step with
  the recipe's episode count;
- the report is always rebuilt (it is cheap and reads everything above).

So a killed ``uges run`` continues where it stopped. The resolved recipe (after
``--set`` overrides) is saved as ``RUN/recipe.json`` and the run is recorded in the
manifest with what each step did.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.eval import Checkpoint, EvalConfig, evaluate_checkpoint, is_current, result_path
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.commands.report import ReportResult, report
from uges_cli.commands.train import RESUMABLE_CHANGES, TrainConfig, train
from uges_cli.data.minari_io import dataset_id_for
from uges_cli.errors import UgesError
from uges_cli.fsutil import atomic_write_json, to_json
from uges_cli.recipes import Recipe
from uges_cli.runs import RunDir

RECIPE_FILE = "recipe.json"


@dataclass
class StepEvent:
    """What ``run_recipe`` reports about a step.

    Attributes:
        index, total: the step's position (1-based) and the number of steps.
        kind: ``collect``, ``mix``, ``train``, ``eval`` or ``report``.
        label: what the step makes (a dataset, a training run...).
        status: ``start``, then ``done``, ``skipped`` or ``resumed`` (a training
            run continued from its checkpoint, reported at start) .
        detail: a few words (why it was skipped, the result).
        seconds: wall time of the step (at the end).
    """

    index: int
    total: int
    kind: str
    label: str
    status: str
    detail: str = ""
    seconds: float = 0.0


@dataclass
class RunOutcome:
    """What ``run_recipe`` did."""

    run_dir: Path
    steps: list[StepEvent] = field(default_factory=list)
    report: ReportResult | None = None
    seconds: float = 0.0

    def count(self, status: str, kind: str | None = None) -> int:
        return sum(1 for s in self.steps if s.status == status and (kind is None or s.kind == kind))


EventFn = Callable[[StepEvent], None]
TrainProgressFn = Callable[[TrainConfig, dict[str, Any]], None]


def _plain(d: Any) -> Any:
    """JSON round trip: what a manifest entry holds for the same data."""
    return json.loads(to_json(d))


def _manifest_config(run: RunDir, command: str, dataset_dir: str) -> dict[str, Any] | None:
    """The config of the latest manifest entry of ``command`` that wrote ``dataset_dir``."""
    found = None
    for e in run.manifest().get("entries", []):
        if e.get("command") == command and (e.get("outputs") or {}).get("dataset") == dataset_dir:
            found = e.get("config")
    return found


def _diff(a: dict[str, Any], b: dict[str, Any], ignore: tuple[str, ...]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))


def dataset_status(run: RunDir, command: str, name: str, cfg: Any) -> str | None:
    """``"done"`` if the dataset exists with this config, None if it does not exist.

    Raises:
        UgesError: it exists but was made with another config (or outside this run).
    """
    rel = f"datasets/{dataset_id_for(name)}"
    if not (run.path / rel).exists():
        return None
    recorded = _manifest_config(run, command, rel)
    want = _plain(asdict(cfg))
    if recorded is None:
        raise UgesError(f"dataset {run.path / rel} exists but this run's manifest has no {command} entry for it; "
                        f"use another --run-dir")
    diff = _diff(recorded, want, ("force", "author"))
    if diff:
        detail = ", ".join(f"{k}: {recorded.get(k)!r} -> {want.get(k)!r}" for k in diff)
        raise UgesError(f"dataset {run.path / rel} was made with another config ({detail}); "
                        f"use another --run-dir or remove it")
    return "done"


def train_status(run: RunDir, cfg: TrainConfig) -> tuple[str, int]:
    """What a training run needs: ``("new", 0)``, ``("restart", 0)``, ``("resume", step)`` or ``("done", step)``.

    Raises:
        UgesError: it exists with another config, or has more steps than asked.
    """
    import torch

    out = run.train_dir(cfg.run_name(cfg.dataset))
    if not out.exists():
        return "new", 0
    cfg_path = out / "config.json"
    if cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        # Options left to the learner's default (None, algo "auto") are resolved in config.json.
        want = {k: v for k, v in _plain(asdict(cfg)).items()
                if v is not None and not (k == "algo" and v == "auto")}
        diff = [k for k in _diff({k: saved.get(k) for k in want}, want, RESUMABLE_CHANGES)]
        if diff:
            detail = ", ".join(f"{k}: {saved.get(k)!r} -> {want.get(k)!r}" for k in diff)
            raise UgesError(f"training run {out} exists with another config ({detail}); "
                            f"use another --run-dir or remove it")
    last = out / "last.pt"
    if not last.exists():
        return "restart", 0  # killed before its first checkpoint: nothing to resume
    step = int(torch.load(last, weights_only=True, map_location="cpu")["step"])
    if step > cfg.steps:
        raise UgesError(f"training run {out} is at step {step}, beyond the recipe's {cfg.steps} steps")
    if step == cfg.steps and _has_eval_at(out / "metrics.jsonl", step):
        return "done", step
    return "resume", step


def _has_eval_at(path: Path, step: int) -> bool:
    if not path.exists():
        return False
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if r.get("kind") == "eval" and r.get("step") == step:
            return True
    return False


def run_recipe(
    recipe: Recipe,
    run: RunDir,
    on_event: EventFn | None = None,
    on_train_progress: TrainProgressFn | None = None,
) -> RunOutcome:
    """Execute ``recipe`` into ``run``, skipping what is already complete (see the module docstring).

    Args:
        recipe: a validated recipe.
        run: the run directory.
        on_event: called at the start and end of every step.
        on_train_progress: called with each training run's metrics records.

    Raises:
        UgesError, UsageError: from the steps; completed steps stay complete.
    """
    t_start = time.perf_counter()
    outcome = RunOutcome(run.path)
    run.path.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run.path / RECIPE_FILE, recipe.resolved())

    mixes = recipe.mix_configs()
    trains = recipe.train_configs()
    total = len(recipe.collect) + len(mixes) + 2 * len(trains) + 1
    counter = [0]

    def step(kind: str, label: str, fn: Callable[[], tuple[str, str]], start_status: str = "start") -> None:
        counter[0] += 1
        ev = StepEvent(counter[0], total, kind, label, start_status)
        if on_event:
            on_event(ev)
        t0 = time.perf_counter()
        status, detail = fn()
        end = StepEvent(counter[0], total, kind, label, status, detail, time.perf_counter() - t0)
        outcome.steps.append(end)
        if on_event:
            on_event(end)

    for name, ccfg in recipe.collect.items():
        def do_collect(ccfg: CollectConfig = ccfg) -> tuple[str, str]:
            if dataset_status(run, "collect", ccfg.name, ccfg) == "done":
                return "skipped", "exists with the same config"
            res = collect(ccfg, run)
            s = res.stats
            return "done", f"{s.episodes} episodes, {s.successful} successful, {s.steps} steps"

        step("collect", name, do_collect)

    for mcfg in mixes:
        def do_mix(mcfg: MixConfig = mcfg) -> tuple[str, str]:
            if dataset_status(run, "mix", mcfg.name, mcfg) == "done":
                return "skipped", "exists with the same config"
            (res,) = mix(mcfg, run)
            return "done", f"ratio {res.composition['ratio_achieved_counts']}, {res.stats.episodes} episodes"

        step("mix", mcfg.name, do_mix)

    for tcfg in trains:
        name = tcfg.run_name(tcfg.dataset)
        state, at = train_status(run, tcfg)

        def do_train(tcfg: TrainConfig = tcfg, state: str = state, at: int = at) -> tuple[str, str]:
            if state == "done":
                return "skipped", f"complete at step {at}"
            cfg = TrainConfig(**{**asdict(tcfg), "resume": state == "resume", "force": state == "restart"})
            progress = (lambda rec, cfg=cfg: on_train_progress(cfg, rec)) if on_train_progress else None
            res = train(cfg, run, on_progress=progress)
            f = res.final_eval or {}
            how = f"resumed from step {at}; " if state == "resume" else ""
            return "done", (f"{how}final return {f.get('return_mean', float('nan')):.3f}, "
                            f"success {f.get('success_rate', float('nan')):.0%}, {res.steps_per_s:.0f} steps/s")

        step("train", name, do_train, "resumed" if state == "resume" else "start")

    for tcfg in trains:
        name = tcfg.run_name(tcfg.dataset)
        tdir = run.train_dir(name)
        ck = Checkpoint(tdir / "last.pt", tdir, run.path, periodic=False)

        def do_eval(tcfg: TrainConfig = tcfg, ck: Checkpoint = ck) -> tuple[str, str]:
            dest = result_path(ck)
            video = dest.with_suffix(".gif") if recipe.eval.video else None
            if is_current(dest, tcfg.steps, recipe.eval.episodes) and (video is None or video.exists()):
                return "skipped", f"{dest.name} is current"
            ecfg = EvalConfig(target=str(ck.path), episodes=recipe.eval.episodes, force=True, device=tcfg.device)
            out = evaluate_checkpoint(ck, ecfg, video=video)
            r = out.result
            return "done", f"return {r.return_mean:.3f} +- {r.return_std:.3f}, success {r.success_rate:.0%}"

        step("eval", name, do_eval)

    def do_report() -> tuple[str, str]:
        outcome.report = report([run.path], recipe.report, force=True)
        return "done", str(outcome.report.out)

    step("report", "report", do_report)
    outcome.seconds = time.perf_counter() - t_start
    run.record("run", recipe=recipe.resolved(),
               steps=[{"kind": s.kind, "label": s.label, "status": s.status, "seconds": round(s.seconds, 2)}
                      for s in outcome.steps],
               seconds=round(outcome.seconds, 2))
    return outcome
