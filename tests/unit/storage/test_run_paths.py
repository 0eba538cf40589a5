"""Run-relative paths (:mod:`uges_cli.storage.run_paths`): written relative, read from the run directory."""

from __future__ import annotations

import json
from pathlib import Path

from uges_cli.storage.run_paths import relativize, resolve_in_run, run_relative


def test_inside_the_run_relative_outside_absolute(tmp_path):
    run = tmp_path / "run"
    assert run_relative(run / "datasets" / "mix-v0", run) == "datasets/mix-v0"
    assert run_relative(run, run) == "."
    assert run_relative(tmp_path / "other" / "x", run) == str(tmp_path / "other" / "x")
    assert run_relative(tmp_path / "run2" / "x", run) == str(tmp_path / "run2" / "x")  # not a prefix match


def test_a_symlinked_run_is_recognised(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    assert run_relative(tmp_path / "real" / "train" / "a", tmp_path / "link") == "train/a"


def test_relativize_rewrites_only_paths_inside_the_run(tmp_path):
    run = tmp_path / "run"
    data = {"a": str(run / "eval" / "x.json"), "b": [str(run), "uges run r.toml --run-dir " + str(run)],
            "c": str(tmp_path / "runs"), "d": 3, "e": None}
    out = relativize(data, run)
    assert out == {"a": "eval/x.json", "b": [".", data["b"][1]], "c": data["c"], "d": 3, "e": None}
    assert json.dumps(out)  # still plain JSON data


def test_old_absolute_paths_still_resolve(tmp_path):
    run = tmp_path / "run"
    assert resolve_in_run("datasets/mix-v0", run) == run / "datasets" / "mix-v0"
    assert resolve_in_run(str(tmp_path / "old" / "d"), run) == tmp_path / "old" / "d"  # recorded before: as it is
    assert resolve_in_run("d", None) == Path("d")
