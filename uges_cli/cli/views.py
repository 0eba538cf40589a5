"""What the ``uges`` commands print: result tables and live progress, on stderr.

Kept apart from the command definitions (:mod:`uges_cli.cli.step_commands`,
:mod:`uges_cli.cli.recipe_commands`) so that those only parse options and call
the library; nothing here computes anything the library does not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from rich.console import Console
from rich.table import Table

from uges_cli.cli.support import err, progress_bar, say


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
    if "counted_in" in c:
        rows.append(("mix counted in", str(c.pop("counted_in"))))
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


def _counts(groups: dict) -> str:
    """``name: N ep, S successful, T steps; ...`` for per-label counts (sources, operators)."""
    return "; ".join(f"{k}: {v.episodes} ep, {v.successful} successful, {v.steps} steps"
                     for k, v in sorted(groups.items()))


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
        ("successful trajectories", str(s.successful) if not s.success_undefined else
         f"{s.successful} (success not defined for {s.success_undefined} episodes: no success label or "
         f"is_success info; `uges collect --import ... --success-return X` defines it)"),
        ("success rate", s.success_text),
        ("mean return", f"{s.mean_return:.3f}"),
        ("mean length", f"{s.mean_length:.1f}"),
        ("observation space", d.observation_space),
        ("action space", d.action_space),
        ("sources", _counts(s.sources)),
        *([("operators", _counts(s.operators))] if s.operators else []),
        ("author", d.author),
        ("content hash", d.content_hash),
    ]
    if d.ref_scores:
        rows.append(("reference scores", f"min {d.ref_scores[0]:.3f}, max {d.ref_scores[1]:.3f}"))
    rows.extend(_composition_rows(d.composition))
    if d.combined_from:
        rows.append(("combined from", ", ".join(d.combined_from) + " (minari combine)"))
    if d.labels_hint:
        rows.append(("labels", d.labels_hint))
    for k, v in rows:
        t.add_row(k, v)
    return t



def print_report(res) -> None:
    """The comparison table and the sample-complexity measures, on stderr."""
    from rich import box

    from uges_cli.report.text import headline, score_rows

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
    for line in rep.behaviour:
        say(f"data: {line}")
    for line in headline(rep):
        say(line)
    for line in getattr(res, "verdicts", []):
        say(line)
    for note in rep.notes:
        say(f"note: {note}")
    say(f"plot: {res.plot}")



def print_info(summary, as_table_of_run: bool) -> None:
    """``uges info``: a run's datasets, or one dataset's fields, on stdout."""
    out = Console()
    if not as_table_of_run:
        out.print(_dataset_table(summary))
        return
    t = Table(title=f"run {summary.path} ({summary.entries} manifest entries)")
    t.add_column("dataset", no_wrap=True)
    t.add_column("policy", no_wrap=True)
    for col in ("episodes", "steps", "successful", "success", "return"):
        t.add_column(col, justify="right")
    for d in summary.datasets:
        s = d.stats
        t.add_row(d.dataset_id, d.algorithm_name, str(s.episodes), str(s.steps), str(s.successful),
                  f"{s.success_rate:.1%}" if s.success_defined else "n/a", f"{s.mean_return:.3f}")
    out.print(t)
    if not summary.datasets:
        out.print("no datasets yet")


class LiveView:
    """A live display as a ``with`` block: stopped however the block ends (a refusal, an error, Ctrl-C)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        self.progress.stop()


# --------------------------------------------------------------------------- collect


class CollectProgress(LiveView):
    """Live progress of ``uges collect``: the agent's training first (``--policy soa|expert``), then the episodes.

    rich shows one live display at a time, so the training bar stops when the
    first episode arrives; both start at their first news, so that a refusal
    prints nothing but its error.
    """

    def __init__(self, title: str, total: Optional[int], unit: str):
        self.unit = unit
        self.progress = progress_bar(title, unit, "{task.fields[detail]}")
        self.task = self.progress.add_task("collect", total=total, detail="", start=False)
        self.train = progress_bar("train {task.fields[agent]}", "env steps", "{task.fields[detail]}")
        self.train_task: Any = None
        self.eval_text, self.band = "eval -", ""

    @classmethod
    def of(cls, cfg: Any, importing: bool) -> "CollectProgress":
        """The display for ``cfg``: an import (``importing``: an ImportConfig) or a collection (a CollectConfig)."""
        title = f"import {cfg.label}" if importing else f"collect {cfg.policy}"
        total = None if importing else (cfg.episodes if cfg.episodes is not None else cfg.successful)
        unit = "successful" if not importing and cfg.episodes is None else "episodes"
        return cls(title, total, unit)

    def on_train(self, rec: dict) -> None:
        kind = rec["kind"]
        if kind == "start":
            self.train.start()
            lo, hi = rec["band"] or (None, None)  # SAC: no band while training (it is chosen after)
            self.band = f" (band {lo:.2f}..{hi:.2f})" if lo is not None else ""
            self.train_task = self.train.add_task("train", total=rec["agent_steps"], completed=rec["step"],
                                                  agent=rec.get("agent", "soa"),
                                                  detail=("resumed " if rec["resumed"] else "") + self.band)
            return
        if self.train_task is None:
            return
        if kind == "eval" and not rec.get("snapshot"):
            self.eval_text = f"eval {rec['return_mean']:.2f}"
        elif kind == "restart":
            self.eval_text = f"overshot, restart {rec['attempt']}"
        if kind in ("train", "eval", "restart"):
            eps = f"eps {rec['epsilon']:.2f} " if "epsilon" in rec else ""
            self.train.update(self.train_task, completed=rec.get("at_step", rec["step"]),
                              detail=f"{eps}{self.eval_text}{self.band}")

    def _show(self) -> None:
        if self.train.live.is_started:
            self.train.stop()
        if not self.progress.live.is_started:
            self.progress.start()
            self.progress.start_task(self.task)

    def on_start(self, n: int) -> None:
        self._show()
        self.progress.update(self.task, total=n)

    def on_episode(self, n: int, ok: int, steps: int) -> None:
        self._show()
        self.progress.update(self.task, completed=n if self.unit == "episodes" else ok,
                             detail=f"{n} ep, {ok} ok, {steps} steps")

    def stop(self) -> None:
        self.train.stop()
        self.progress.stop()


def print_collected(result, imported: bool) -> None:
    s = result.stats
    table = Table(title=f"{'imported' if imported else 'collected'} {result.path.name}", show_header=True)
    for col in ("episodes", "steps", "successful", "success rate", "mean return", "mean length", "steps/s"):
        table.add_column(col, justify="right")
    table.add_row(str(s.episodes), str(s.steps), str(s.successful), f"{s.success_rate:.1%}" if s.success_defined
                  else "n/a", f"{s.mean_return:.3f}", f"{s.mean_length:.1f}", f"{result.steps_per_s:,.0f}")
    err.print(table)
    if not s.success_defined:
        err.print(f"success rate: {s.success_text}")
    for note in result.notes:
        say(f"note: {note}")


# --------------------------------------------------------------------------- mix


class MixProgress(LiveView):
    """One bar per dataset ``uges mix`` writes, started at the first write (a refusal prints only its error)."""

    def __init__(self) -> None:
        self.progress = progress_bar("mix {task.description}", "episodes")
        self.tasks: dict[Path, Any] = {}

    def __call__(self, dest: Path, done: int, total: int) -> None:
        if not self.tasks:
            self.progress.start()
        if dest not in self.tasks:
            self.tasks[dest] = self.progress.add_task(dest.name, total=total)
        self.progress.update(self.tasks[dest], completed=done)


def print_mixed(results) -> None:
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
        if "counted_in" in c:
            err.print(f"counted in {c['counted_in']}: every episode was eligible")


# --------------------------------------------------------------------------- train, eval


class TrainProgress(LiveView):
    """The bar of ``uges train``: latest losses and evaluation, started at the first record
    (so that a refusal prints nothing but its error)."""

    def __init__(self, title: str, steps: int) -> None:
        self.progress = progress_bar(title, "{task.fields[detail]}")
        self.task = self.progress.add_task("train", total=steps, detail="")
        self.last = {"train": "", "eval": "-"}

    def __call__(self, rec: dict) -> None:
        if not self.progress.live.is_started:
            self.progress.start()
        if rec["kind"] == "eval":
            from uges_cli.rollout.evaluation import success_text

            self.last["eval"] = f"eval return {rec['return_mean']:.2f} success {success_text(rec.get('success_rate'))}"
        else:
            self.last["train"] = (f"loss {rec['loss']:.3f} sigma {rec['sigma']:.3g} "
                                  f"expert {rec['expert_share']:.0%} {rec['steps_per_s']:.0f} steps/s")
        self.progress.update(self.task, completed=rec["step"], detail=f"{self.last['train']} | {self.last['eval']}")


def print_trained(result) -> None:
    from uges_cli.rollout.evaluation import success_text

    t = Table(title=f"trained {result.path.name}")
    for col in ("", "return", "success", "normalized"):
        t.add_column(col, justify="right")
    for label, ev in (("start", result.first_eval), ("end", result.final_eval)):
        if ev:
            ns = ev.get("normalized_score")
            t.add_row(f"{label} (step {ev['step']})", f"{ev['return_mean']:.3f}", success_text(ev.get("success_rate")),
                      "-" if ns is None else f"{ns:.1f}")
    err.print(t)
    err.print(f"{result.steps_per_s:,.1f} gradient steps/s")


def print_evaluated(outs, episodes: int) -> None:
    from uges_cli.rollout.evaluation import success_text

    t = Table(title=f"evaluation, {episodes} episodes each")
    for col in ("training run", "step", "return", "success", "length", "normalized"):
        t.add_column(col, justify="left" if col == "training run" else "right")
    for o in outs:
        r = o.result
        t.add_row(o.train_name, str(o.step), f"{r.return_mean:.3f} ± {r.return_std:.3f}", success_text(r.success_rate),
                  f"{r.length_mean:.1f}", "-" if r.normalized_score is None else f"{r.normalized_score:.1f}")
    err.print(t)
    for o in outs:
        if o.video is not None:
            say(f"video: {o.video}")


def train_record_detail(rec: dict) -> str:
    """The short text a progress bar shows for one metrics record ("" for other kinds)."""
    if rec.get("kind") == "eval":
        from uges_cli.rollout.evaluation import success_text

        return f"eval return {rec['return_mean']:.2f}, success {success_text(rec.get('success_rate'))}"
    if rec.get("kind") == "train":
        return f"{rec.get('steps_per_s', 0):.0f} steps/s, expert share {rec.get('expert_share', 0):.2f}"
    return ""
