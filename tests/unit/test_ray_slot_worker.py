"""A Ray slot's worker process (``ray_slots.Slot`` used as a plain object: no Ray needed).

The slot computes its tasks in a warm worker process of its own; these tests
check what happens to that worker from outside: killed while idle, and stopped
in the middle of a task.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from uges_cli.run.executors.ray_slots import Slot
from uges_cli.run.executors.tasks import DatasetTask
from uges_cli.run.recipes import load_recipe

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"


@pytest.fixture(scope="module")
def slot():
    s = Slot()
    yield s
    if s._worker is not None:
        s._worker.terminate()
        s._worker.close()


def _collect(run: Path, label: str, **changes) -> DatasetTask:
    cfg = dataclasses.replace(load_recipe(SMOKE).collect[label], **changes)
    return DatasetTask(0, str(run), "collect", label, cfg, 1)


def _worker_pid(messages) -> int:
    return int(next(m.worker for m in messages if m.worker).rsplit(" ", 1)[1])


def test_a_slot_computes_in_its_worker_and_replaces_it_when_killed_while_idle(slot, tmp_path):
    out = slot.run(_collect(tmp_path / "a", "expert"))
    assert out.error is None, out.error
    first = _worker_pid(slot.drain())
    assert first != os.getpid()  # not in the actor's own process

    os.kill(first, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while slot._worker.proc.exitcode is None and time.monotonic() < deadline:
        time.sleep(0.05)
    out = slot.run(_collect(tmp_path / "b", "expert"))
    assert out.error is None, out.error
    assert _worker_pid(slot.drain()) not in (first, os.getpid())


def test_stop_ends_the_running_task_cleanly(slot, tmp_path):
    run = tmp_path / "run"
    task = _collect(run, "soa", successful=100_000)  # a random policy: far longer than the test waits
    result = []
    runner = threading.Thread(target=lambda: result.append(slot.run(task)))
    runner.start()
    messages = []
    deadline = time.monotonic() + 60
    while not any(m.status == "start" for m in messages) and time.monotonic() < deadline:
        messages += slot.drain()
        time.sleep(0.05)
    time.sleep(1.0)  # inside the collection
    assert slot.stop(30)
    runner.join(10)
    assert not runner.is_alive()
    (out,) = result
    assert out.error == "the worker process exited with code 143; rerun to make it again"
    assert not [p for p in run.rglob("*") if ".tmp" in p.name or p.name.endswith(".old")]
    assert slot.stop(1)  # nothing left running
