"""No file that ``uges run`` writes holds the absolute path of its run directory (issue 29, class 7).

The run directory can be moved, copied or shared: the manifest, recipe.json, each
training run's config.json and checkpoints (pickled configs), the evaluation
results, the mixes' metadata, the report (its Regenerate command included) name the
run's own files relative to it. The run is made from a temporary folder with a
relative ``--run-dir``, so the command line (recorded as typed) does not hold it either.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

from typer.testing import CliRunner

from uges_cli.cli import app


def _contents(path: Path):
    """The bytes of a file, and of each member when it is a zip (a torch .pt file)."""
    data = path.read_bytes()
    yield path.name, data
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            for name in z.namelist():
                yield f"{path.name}:{name}", z.read(name)


def test_no_written_file_holds_the_absolute_run_path(smoke_run_dir):
    run = Path(smoke_run_dir)
    needles = {str(run.absolute()).encode(), os.path.realpath(run).encode()}
    files = [p for p in run.rglob("*") if p.is_file()]
    kinds = {p.suffix for p in files}
    assert {".json", ".jsonl", ".pt", ".hdf5", ".md", ".npz"} <= kinds, kinds  # every kind of file was made
    leaks = [f"{p.relative_to(run)} ({member})" for p in files for member, data in _contents(p)
             if any(n in data for n in needles)]
    assert not leaks, leaks


def test_the_recorded_paths_are_relative_and_resolve_in_the_run(smoke_run_dir):
    run = Path(smoke_run_dir)
    cfg = json.loads(next((run / "train").glob("*/config.json")).read_text())
    assert not os.path.isabs(cfg["dataset_path"]) and (run / cfg["dataset_path"]).is_dir()
    ev = json.loads(next((run / "eval").glob("*.json")).read_text())
    assert not os.path.isabs(ev["checkpoint"]) and (run / ev["checkpoint"]).is_file()
    summary = (run / "report" / "summary.md").read_text()
    assert "    uges report . " in summary and "--out report --force" in summary


def test_a_moved_run_directory_reports_and_reruns_from_its_new_place(smoke_run_dir, tmp_path, monkeypatch):
    """Relative paths are read from the run directory: a copy elsewhere is complete on its own."""
    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(smoke_run_dir, moved)
    monkeypatch.chdir(moved)  # the Regenerate command runs from the run directory
    command = json.loads((moved / "report" / "report.json").read_text())["command"].split()
    r = CliRunner().invoke(app, command[1:])
    assert r.exit_code == 0, r.output
    assert json.loads((moved / "report" / "report.json").read_text())["paths"] == ["."]
