"""The Ray executor's first dataset, made in a process forked from the driver (``ForkedHeadStart``).

The driver forks it before it has imported Ray; so do these checks, each in a
fresh Python process (the test process may have run Ray sessions already, and
a fork of such a process can crash).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"

_SCENARIO = textwrap.dedent('''
    import dataclasses, json, os, sys, time
    from pathlib import Path
    from uges_cli.run.executors.base import ForkedHeadStart
    from uges_cli.run.executors.tasks import DatasetTask
    from uges_cli.run.recipes import load_recipe

    smoke, run, mode = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
    assert "ray" not in sys.modules

    class Graph:  # what ForkedHeadStart calls on the run's task graph
        def __init__(self, task):
            self.ready, self.finished = [task], {}
        def peek_ready(self):
            return self.ready[0] if self.ready else None
        def next_ready(self):
            return self.ready.pop(0)
        def finish(self, index, outcome):
            self.finished[index] = outcome

    def collect(label, **changes):
        cfg = dataclasses.replace(load_recipe(smoke).collect[label], **changes)
        return DatasetTask(3, str(run), "collect", label, cfg, 1)

    out = {}
    if mode == "complete":
        graph = Graph(collect("expert"))
        head = ForkedHeadStart.begin(graph)
        messages = []
        deadline = time.monotonic() + 120
        while not head.pump(graph, messages.append) and time.monotonic() < deadline:
            head.wait(0.2)
        outcome = graph.finished.get(3)
        out["error"] = "no outcome" if outcome is None else outcome.error
        out["steps"] = [m.status for m in messages if m.kind == "step"]
        out["worker_pid"] = int(next(m.worker for m in messages if m.worker).rsplit(" ", 1)[1])
        out["exitcode"] = head.worker.proc.exitcode
    else:  # stopped in the middle of a collection far longer than this waits
        head = ForkedHeadStart.start(collect("soa", successful=100_000))
        started, deadline = False, time.monotonic() + 60
        while not started and time.monotonic() < deadline:
            head.wait(0.1)
            started = any(m.status == "start" for m in head.messages)
        time.sleep(1.0)  # inside the collection
        head.stop(30)
        out["error"] = head.outcome.error
        out["exitcode"] = head.worker.proc.exitcode
    out["pid"] = os.getpid()
    out["temporary"] = [str(p) for p in run.rglob("*") if ".tmp" in p.name or p.name.endswith(".old")]
    out["datasets"] = [p.name for p in (run / "datasets").iterdir()] if (run / "datasets").is_dir() else []
    print(json.dumps(out))
''')


def _scenario(tmp_path: Path, mode: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _SCENARIO, str(SMOKE), str(tmp_path / "run"), mode],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_the_task_runs_in_a_fork_and_its_messages_and_outcome_reach_the_driver(tmp_path):
    out = _scenario(tmp_path, "complete")
    assert out["error"] is None, out["error"]
    assert out["steps"] == ["start", "done"]
    assert out["worker_pid"] != out["pid"]  # not in the driver's process
    assert out["exitcode"] == 0  # it exits once its task is done
    assert out["datasets"] and out["temporary"] == []


def test_stop_ends_the_task_cleanly(tmp_path):
    out = _scenario(tmp_path, "stop")
    assert out["error"] == "the worker process exited with code 143; rerun to make it again"
    assert out["exitcode"] == 143
    assert out["temporary"] == []
