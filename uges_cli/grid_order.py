"""The order of a recipe's cells: matched controls train after the run they are matched to.

A ``ratio`` cell with ``expert_ratio = "match:<sampler>"`` and a ``shuffled``
cell (matched to ``train.match``, UGES by default) read the decisions log of
another cell of the grid: the same dataset and seed, that sampler. So the grid
runs in *waves*: every cell that reads no other first, then the cells that read
those. Each wave goes to the executor whole, so a parallel executor runs as many
cells at a time as it likes and still never starts a control before its run is
complete. A control whose run failed is not started: it fails with a line
naming that run (a rerun trains both).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Callable, Sequence

from uges_cli.errors import UsageError
from uges_cli.sampling import parse_expert_ratio


def matched_sampler(cfg: Any) -> str | None:
    """The sampler whose run of the same dataset and seed ``cfg`` reads, or None."""
    if cfg.sampler == "shuffled":
        return cfg.match or "uges"
    if cfg.sampler == "ratio":
        target = parse_expert_ratio(cfg.expert_ratio)
        return target if isinstance(target, str) else None
    return None


def matched_run(cfg: Any) -> str | None:
    """The name of the training run ``cfg`` reads (same dataset and seed), or None."""
    target = matched_sampler(cfg)
    return None if target is None else replace(cfg, sampler=target, name=None).run_name(cfg.dataset)


def waves(configs: Sequence[Any]) -> list[list[int]]:
    """The grid's cell indices in waves: no cell reads a cell of its own or a later wave.

    Raises:
        UsageError: a cell is matched to a run the grid does not train, or the
            matches go round in a circle.
    """
    index = {cfg.run_name(cfg.dataset): i for i, cfg in enumerate(configs)}
    depth: dict[int, int] = {}

    def level(i: int, seen: tuple[int, ...] = ()) -> int:
        if i in depth:
            return depth[i]
        if i in seen:
            raise UsageError("the recipe's matched controls are matched to each other in a circle")
        cfg = configs[i]
        target = matched_run(cfg)
        if target is None:
            depth[i] = 0
        elif target not in index:
            raise UsageError(f"train: {cfg.run_name(cfg.dataset)} (sampler {cfg.sampler}) is matched to the "
                             f"{matched_sampler(cfg)} run {target}, which the recipe does not train: add "
                             f"{matched_sampler(cfg)!r} to train.samplers")
        else:
            depth[i] = level(index[target], seen + (i,)) + 1
        return depth[i]

    for i in range(len(configs)):
        level(i)
    return [[i for i in range(len(configs)) if depth[i] == d] for d in range(max(depth.values(), default=-1) + 1)]


def run_in_waves(tasks: Sequence[Any], run_wave: Callable[[list[Any]], list[Any]],
                 blocked: Callable[[Any, str], Any]) -> list[Any]:
    """Run ``tasks`` (cells with ``.index``, ``.name`` and ``.config``) wave after wave.

    Args:
        run_wave: runs a list of tasks, returns their outcomes in that order (each with ``.ok``).
        blocked: ``(task, why) -> outcome`` for a cell not started because the run it
            is matched to failed.

    Returns:
        The outcomes in the order of ``tasks``.
    """
    by_index = {t.index: t for t in tasks}
    outcomes: dict[int, Any] = {}
    ok_runs: set[str] = set()
    for wave in waves([t.config for t in tasks]):
        todo = []
        for i in wave:
            task = tasks[i]
            target = matched_run(task.config)
            if target is not None and target not in ok_runs:
                outcomes[task.index] = blocked(task, f"not started: the run it is matched to, {target}, did not "
                                                     f"finish; rerun to train both")
            else:
                todo.append(task)
        for task, out in zip(todo, run_wave(todo) if todo else []):
            outcomes[task.index] = out
            if out.ok:
                ok_runs.add(task.name)
    return [outcomes[t.index] for t in by_index.values()]
