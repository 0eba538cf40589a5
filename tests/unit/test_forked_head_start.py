"""The Ray executor's first dataset, made in a process forked from the driver (``ForkedHeadStart``)."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

from uges_cli.commands.executors.base import ForkedHeadStart
from uges_cli.commands.executors.tasks import DatasetTask
from uges_cli.recipes import load_recipe

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"


class _Graph:
    """What ``ForkedHeadStart`` calls on the run's task graph."""

    def __init__(self, task):
        self.ready = [task]
        self.finished = {}

    def peek_ready(self):
        return self.ready[0] if self.ready else None

    def next_ready(self):
        return self.ready.pop(0)

    def finish(self, index, outcome):
        self.finished[index] = outcome


def _collect(run: Path, label: str, **changes) -> DatasetTask:
    cfg = dataclasses.replace(load_recipe(SMOKE).collect[label], **changes)
    return DatasetTask(3, str(run), "collect", label, cfg, 1)


def test_the_task_runs_in_a_fork_and_its_messages_and_outcome_reach_the_driver(tmp_path):
    graph = _Graph(_collect(tmp_path / "run", "expert"))
    head = ForkedHeadStart.begin(graph)
    messages = []
    deadline = time.monotonic() + 120
    while not head.pump(graph, messages.append):
        assert time.monotonic() < deadline
        head.wait(0.2)
    assert graph.finished[3].error is None, graph.finished[3].error
    assert [m.status for m in messages if m.kind == "step"] == ["start", "done"]
    worker = next(m.worker for m in messages if m.worker)
    assert int(worker.rsplit(" ", 1)[1]) != os.getpid()  # not in the driver's process
    assert head.worker.proc.exitcode == 0  # it exits once its task is done
    assert list((tmp_path / "run" / "datasets").iterdir())


def test_stop_ends_the_task_cleanly(tmp_path):
    run = tmp_path / "run"
    head = ForkedHeadStart.start(_collect(run, "soa", successful=100_000))  # far longer than the test waits
    messages = []
    deadline = time.monotonic() + 60
    while not any(m.status == "start" for m in messages) and time.monotonic() < deadline:
        head.wait(0.1)
        messages += head.messages
        head.messages = []
    time.sleep(1.0)  # inside the collection
    head.stop(30)
    assert head.outcome.error == "the worker process exited with code 143; rerun to make it again"
    assert head.worker.proc.exitcode == 143
    assert not [p for p in run.rglob("*") if ".tmp" in p.name or p.name.endswith(".old")]
