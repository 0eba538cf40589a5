"""``uges run`` with cells in parallel: the same results bit for bit, failures kept to their cell.

One serial run of the smoke recipe (``--jobs 1``) is the reference. The same
recipe with ``--jobs 2`` (worker processes) and on a local Ray instance must
give identical datasets, metrics, checkpoints and evaluations; a cell whose
worker is SIGKILLed mid-training must resume, on a rerun, to the same result;
a cell that fails must not stop the others.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from run_compare import differences
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.run import run_recipe
from uges_cli.errors import UgesError
from uges_cli.run.executors import ProcessExecutor, make_executor
from uges_cli.run.recipes import load_recipe
from uges_cli.run.run_dir import RunDir
from uges_cli.run.tasks import worker_label

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
#: A checkpoint at every log line, so that a cell killed mid-training has one to resume from.
SETS = ["--set", "train.checkpoint_every=20"]
runner = CliRunner()

def _invoke(*args: str):
    r = runner.invoke(app, ["run", str(SMOKE), *SETS, *args])
    return r


class Timeline:
    """``on_event`` that records when each task (a dataset, or a cell's training and evaluation) runs, and where."""

    def __init__(self):
        self.events, self.workers = [], set()

    def __call__(self, ev):
        if ev.kind != "report":
            self.events.append((ev.kind, ev.label, ev.status))
        if ev.worker:
            self.workers.add(ev.worker)

    def most_at_once(self) -> int:
        running, most = set(), 0
        for kind, label, status in self.events:
            if status in ("start", "resumed") and kind != "eval":
                running.add(label)
            elif kind in ("collect", "mix", "eval") or status == "failed":
                running.discard(label)
            most = max(most, len(running))
        return most

    def order(self, status: str) -> list[tuple[str, str]]:
        return [(k, label) for k, label, st in self.events if st == status]


# --------------------------------------------------------------------------- the runs


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The reference: the smoke recipe, cells one after another in this process."""
    run_dir = tmp_path_factory.mktemp("serial") / "run"
    threads = torch.get_num_threads()
    try:
        r = _invoke("--run-dir", str(run_dir), "--jobs", "1")
    finally:
        torch.set_num_threads(threads)
    assert r.exit_code == 0, r.output
    return run_dir


def _datasets_only(serial: Path, dest: Path) -> RunDir:
    """A copy of the reference run with its datasets but no cell done (skips collect and mix)."""
    shutil.copytree(serial, dest)
    for sub in ("train", "eval", "report"):
        shutil.rmtree(dest / sub)
    return RunDir(dest)


def test_two_worker_processes_give_the_serial_result(serial, tmp_path):
    r = _invoke("--run-dir", str(tmp_path / "run"), "--jobs", "2")
    assert r.exit_code == 0, r.output
    assert "2 at a time in worker processes" in r.output
    assert differences(serial, tmp_path / "run") == []
    entries = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"]
    recipe = load_recipe(SMOKE)
    cells = len(recipe.train_configs())
    assert sum(e["command"] == "train" for e in entries) == cells
    assert sum(e["command"] == "eval" for e in entries) == cells
    assert sum(e["command"] == "collect" for e in entries) == len(recipe.collect)
    assert sum(e["command"] == "mix" for e in entries) == len(recipe.mix_configs())
    assert not list((tmp_path / "run").glob(".uges-storage-check-*"))


def test_the_pool_runs_datasets_and_cells_two_at_a_time_in_two_processes(serial, tmp_path):
    timeline = Timeline()
    recipe = load_recipe(SMOKE, ["train.checkpoint_every=20"])
    out = run_recipe(recipe, RunDir(tmp_path / "run"), on_event=timeline, executor=ProcessExecutor(2, 1))
    assert not out.failures
    assert timeline.most_at_once() == 2
    # Every task runs in one of the pool's two workers, one task after another (warm), none in this process.
    assert worker_label() not in timeline.workers and len(timeline.workers) == 2
    started = timeline.order("start")
    assert {started[0], started[1]} == {("collect", "soa"), ("collect", "expert")}  # side by side
    assert differences(serial, tmp_path / "run") == []


def test_a_local_ray_instance_gives_the_serial_result(serial, tmp_path):
    ray = pytest.importorskip("ray")
    from uges_cli.errors import UgesError
    from uges_cli.run.executors.ray_tasks import RayExecutor

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    timeline = Timeline()
    try:
        with RayExecutor(2, 1) as ex, pytest.raises(UgesError, match="not shared with the worker"):
            ex.check_storage((str(tmp_path / "elsewhere" / "token"), "x"))  # a path the workers do not see
        executor = make_executor("ray", 2, 1)
        assert "Ray tasks of 1 CPU(s) each" in executor.describe_plan()
        out = run_recipe(load_recipe(SMOKE, ["train.checkpoint_every=20"]), RunDir(tmp_path / "run"),
                         on_event=timeline, executor=executor)
    finally:
        ray.shutdown()
    assert not out.failures
    # Each task holds its CPU while it runs: never more at once than the instance's 2 CPUs, none in this process.
    assert timeline.most_at_once() <= 2 and worker_label() not in timeline.workers
    assert differences(serial, tmp_path / "run") == []


def test_uges_run_starts_and_stops_its_own_ray_instance(serial, tmp_path):
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    assert not ray.is_initialized()
    # The command's own instance (2 CPUs, no dashboard), shut down at the end.
    r = _invoke("--run-dir", str(tmp_path / "run"), "--executor", "ray", "--jobs", "2")
    assert r.exit_code == 0, r.output
    assert "Ray tasks of 1 CPU(s) each on a local Ray instance of 2 CPUs" in r.output
    assert not ray.is_initialized()
    assert differences(serial, tmp_path / "run") == []
    entry = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"][-1]
    assert entry["command"] == "run" and "2 CPUs seen" in entry["executor"]


def test_a_killed_cell_resumes_to_the_same_result(serial, tmp_path):
    run = _datasets_only(serial, tmp_path / "run")
    recipe = load_recipe(SMOKE, ["train.checkpoint_every=20"])
    victim = recipe.train_configs()[1].run_name(recipe.train_configs()[1].dataset)
    pids, killed = {}, []

    def on_event(ev):
        if ev.kind == "train" and ev.worker:
            pids[ev.label] = int(ev.worker.rsplit(" ", 1)[1])

    def on_train(cfg, rec):
        if cfg.run_name(cfg.dataset) == victim and rec["kind"] == "train" and rec["step"] >= 40 and not killed:
            os.kill(pids[victim], signal.SIGKILL)  # mid-training, after its first checkpoint
            killed.append(rec["step"])

    first = run_recipe(recipe, run, on_event=on_event, on_train_progress=on_train, executor=ProcessExecutor(2, 1))
    # The dead worker breaks the pool, which stops the other worker: the cells in flight fail, the rest finish.
    failed = {f.name for f in first.failures}
    assert killed and victim in failed and first.report is None
    assert all("ended abruptly" in f.error for f in first.failures), [f.error for f in first.failures]
    done_first = {s.label for s in first.steps if s.kind == "eval" and s.status == "done"}
    assert done_first == {c.run_name(c.dataset) for c in recipe.train_configs()} - failed

    second = run_recipe(recipe, run, executor=ProcessExecutor(2, 1))
    by = {(s.kind, s.label): s for s in second.steps}
    assert not second.failures and "resumed from step" in by[("train", victim)].detail
    assert all(by[("train", name)].status == "skipped" for name in done_first)
    assert differences(serial, run.path) == []


def test_a_failing_cell_is_listed_and_the_others_finish(serial, tmp_path):
    run = _datasets_only(serial, tmp_path / "run")
    # The collected soa dataset has no D_SOA/D_H roles: uges sampling cannot train on it, naive can.
    r = runner.invoke(app, ["run", str(SMOKE), "--run-dir", str(run.path), "--jobs", "2",
                            "--set", "train.datasets=['soa','mix-e1']", "--set", "train.steps=20",
                            "--set", "train.eval_episodes=1", "--set", "eval.episodes=1"])
    assert r.exit_code == 1, r.output
    assert "failed: soa-uges-s0 (train): --sampler uges needs" in r.output
    assert "1 of 4 cells failed" in r.output
    for name in ("soa-naive-s0", "mix-e1-naive-s0", "mix-e1-uges-s0"):
        assert (run.eval_dir() / f"{name}.json").is_file(), name
    assert not (run.path / "report").exists()
    entry = json.loads((run.path / "manifest.json").read_text())["entries"][-1]
    assert entry["command"] == "run" and [f["name"] for f in entry["failures"]] == ["soa-uges-s0"]


def test_a_failing_dataset_stops_the_run_with_its_error(tmp_path):
    # The scripted expert collects 2 successful trajectories: a mix of 5 cannot be drawn.
    r = runner.invoke(app, ["run", str(SMOKE), "--run-dir", str(tmp_path / "run"), "--jobs", "2",
                            "--set", "mix.expert_trajectories=[1,5]"])
    assert r.exit_code != 0 and "error:" in r.output and "Traceback" not in r.output, r.output
    assert "mix mix-e5: failed" in r.output
    run = RunDir(tmp_path / "run")
    assert not run.train_dir("mix-e5-naive-s0").exists() and not (run.path / "report").exists()
    entries = json.loads((run.path / "manifest.json").read_text())["entries"]
    assert "run" not in {e["command"] for e in entries}  # what was made is recorded, the run is not complete
    assert not [p for p in (tmp_path / "run").rglob("*") if p.name.endswith((".tmp", ".old"))]


class _WorkerKilledMidWrite(ProcessExecutor):
    """The pool, and a worker process SIGKILLed inside a dataset's atomic writer as the run stops.

    A worker that does not unwind within the grace period after SIGTERM is
    killed like this: it cannot remove its own temporary folder.
    """

    def run(self, graph, on_message):
        super().run(graph, on_message)
        code = ("import os, signal, sys; from uges_cli.storage.atomic import atomic_dir\n"
                "with atomic_dir(sys.argv[1]) as tmp:\n"
                "    (tmp / 'part.hdf5').write_bytes(b'half')\n"
                "    os.kill(os.getpid(), signal.SIGKILL)\n")
        killed = subprocess.run([sys.executable, "-c", code, os.path.join(graph.tasks[0].run_path, "datasets",
                                                                          "mix-e9-v0")])
        assert killed.returncode == -signal.SIGKILL


def test_what_a_killed_worker_left_half_written_is_gone_when_the_run_stops(tmp_path):
    recipe = load_recipe(SMOKE, ["mix.expert_trajectories=[5]"])
    run = RunDir(tmp_path / "run")
    with pytest.raises(UgesError, match="the mix needs 5"):
        run_recipe(recipe, run, executor=_WorkerKilledMidWrite(2, 1))
    assert (run.path / "datasets").is_dir()
    assert not [p for p in run.path.rglob("*") if p.name.endswith((".tmp", ".old"))]


@pytest.mark.parametrize("args, code, message", [
    (["--jobs", "-1"], 2, "--jobs must be 0"),
    (["--executor", "dask"], 2, "--executor must be one of local, ray"),
    (["--address", "auto"], 2, "use it with --executor ray"),
    (["--executor", "ray", "--address", "auto", "--jobs", "2"], 2, "--jobs sizes the local Ray instance"),
])
def test_bad_executor_options_are_one_line_and_write_nothing(tmp_path, args, code, message):
    r = runner.invoke(app, ["run", str(SMOKE), "--run-dir", str(tmp_path / "run"), *args])
    assert r.exit_code == code and message in r.output, r.output
    assert r.output.count("\n") <= 4  # the header lines at most, then one error line
    assert not (tmp_path / "run").exists()


def test_without_ray_the_error_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    r = runner.invoke(app, ["run", str(SMOKE), "--run-dir", str(tmp_path / "run"), "--executor", "ray"])
    assert r.exit_code == 1 and 'pip install "uges[ray]"' in r.output, r.output
    assert not (tmp_path / "run").exists()
