"""``uges run``'s live display: one progress view for the whole grid, on stderr, and the lines around it.

A line per finished step is printed above the live part, which holds a row for
the grid (cells done, running and failed, and an ETA) and a bar for each
training run in progress, however many run at a time and wherever they run.
The ETA is the training steps still to do over the rate at which this command
has trained so far (steps skipped or resumed from a checkpoint do not count
as speed).
"""

from __future__ import annotations

import time
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from uges_cli.cli.support import err, say
from uges_cli.cli.views import train_record_detail

#: Redraws of the live view per second: the steps it shows last seconds to hours, and every redraw
#: takes CPU (and the GIL) from the driver, which runs the tasks itself with --jobs 1.
REFRESH_PER_S = 2


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class GridProgress:
    """Callbacks for :func:`uges_cli.commands.run.run_recipe` that drive the display.

    Args:
        cells: the recipe's training configs (``Recipe.train_configs()``).
    """

    def __init__(self, cells: list[Any]) -> None:
        self.total_steps = {c.run_name(c.dataset): c.steps for c in cells}
        self.at = dict.fromkeys(self.total_steps, 0)
        self.state = dict.fromkeys(self.total_steps, "waiting")
        self.trained = 0  # training steps done by this command
        self.t_first: float | None = None
        self.progress = Progress(TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), console=err,
                                 transient=True, refresh_per_second=REFRESH_PER_S)
        self.grid = self.progress.add_task("cells", total=len(cells), detail="", visible=bool(cells))
        self.bars: dict[str, Any] = {}

    # ---- the live part
    def __enter__(self) -> "GridProgress":
        self._refresh()
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def eta(self) -> float | None:
        """Seconds until the last training run ends, at this command's rate so far; None before it is known."""
        remaining = sum(self.total_steps[n] - self.at[n] for n, s in self.state.items() if s in ("waiting", "running"))
        if remaining == 0:
            return 0.0
        if self.t_first is None or self.trained == 0:
            return None
        elapsed = time.monotonic() - self.t_first
        return remaining * elapsed / self.trained if elapsed > 0 else None

    def _refresh(self) -> None:
        count = {k: sum(1 for s in self.state.values() if s == k) for k in ("done", "running", "failed")}
        eta = self.eta()
        detail = (f"{count['done']} done, {count['running']} running, {count['failed']} failed, "
                  f"ETA {'-' if eta is None else _clock(eta)}")
        self.progress.update(self.grid, completed=count["done"] + count["failed"], detail=detail)

    # ---- run_recipe's callbacks
    def on_event(self, ev: Any) -> None:
        """A step started or ended (a StepEvent)."""
        head = f"[{ev.index}/{ev.total}] {ev.kind} {ev.label}"
        cell = ev.label if ev.label in self.state and ev.kind in ("train", "eval") else None
        if ev.status in ("start", "resumed"):
            if cell is not None and ev.kind == "train":
                self.state[cell] = "running"
                if ev.status == "resumed":
                    self.at[cell] = _step_of(ev.detail)
                    say(f"{head}: resuming {ev.detail}".rstrip(), console=self.progress.console)
                self._refresh()
            return
        if ev.label in self.bars and ev.kind == "train":
            self.progress.remove_task(self.bars.pop(ev.label))
        took = f" in {ev.seconds:.1f}s" if ev.status == "done" else ""
        say(f"{head}: {ev.status}{took}" + (f" ({ev.detail})" if ev.detail else ""), console=self.progress.console)
        if cell is None:
            return
        if ev.status == "failed":
            self.state[cell] = "failed"
        elif ev.kind == "train":
            self.at[cell] = self.total_steps[cell]
        elif ev.kind == "eval":
            self.state[cell] = "done"
        self._refresh()

    def on_train(self, cfg: Any, rec: dict[str, Any]) -> None:
        """A training run's metrics record."""
        name = cfg.run_name(cfg.dataset)
        step = int(rec.get("step", 0))
        if self.t_first is None:
            self.t_first = time.monotonic()
        if name in self.at and step > self.at[name]:
            self.trained += step - self.at[name]
            self.at[name] = step
        if name not in self.bars:
            self.bars[name] = self.progress.add_task(f"train {name}", total=cfg.steps, detail="")
        detail = train_record_detail(rec)
        self.progress.update(self.bars[name], completed=step, **({"detail": detail} if detail else {}))
        self._refresh()


def _step_of(detail: str) -> int:
    """The step in ``from step N``."""
    try:
        return int(detail.rsplit(" ", 1)[-1])
    except ValueError:
        return 0


def print_recipe_plan(recipe: Any, run_path: Any, cells: Any) -> None:
    """Before the grid: the recipe, where it writes, what it reproduces, and where its cells run (``cells``:
    the executor)."""
    say(f"recipe {recipe.name} ({recipe.source}) -> {run_path}")
    if recipe.info.reproduces:
        say(f"reproduces: {recipe.info.reproduces}")
    n_cells = len(recipe.train_configs())
    say(f"{n_cells} cells (training run + evaluation): {cells.describe_plan()}")


def print_recipe_outcome(outcome: Any) -> None:
    """After the grid: how long it took, then each failed cell with its error."""
    skipped = outcome.count("skipped")
    say(f"done in {outcome.seconds:.0f}s ({len(outcome.steps)} steps, {skipped} already complete)")
    for f in outcome.failures:
        say(f"failed: {f.name} ({f.step}): {f.error}")
