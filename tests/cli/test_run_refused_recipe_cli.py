"""Validate first, write last, in recipes too (issue 29, class 4).

A recipe that cannot run (an env that does not exist, options the env does not take,
a policy the env has not, an option out of range, a name the recipe does not make...)
is refused with one ``error:`` line before ``uges run`` writes anything: a new run
directory is not created, and an existing one keeps every file as it was
(``recipe.json`` and the manifest included).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from uges_cli.cli import app

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
runner = CliRunner()

BAD = {
    "env does not exist": (["env.id=\"NoSuchEnv-v0\""], "NoSuchEnv-v0"),
    "env option the env does not take": (["env.options={obs = \"state\", bogus = 3}"], "bogus"),
    "env option value": (["env.options={obs = \"sonar\"}"], "sonar"),
    "image size": (["env.options={obs = \"rgb\", image_size = 100000}"], "--image-size"),
    "policy the env has not": (["env.id=\"HalfCheetah-v5\"", "env.options={}", "collect.soa.success_return=0",
                                "collect.expert.success_return=0"], "no scripted policy for HalfCheetah-v5"),
    "dense task without a success return": (["env.id=\"HalfCheetah-v5\"", "env.options={}"], "--success-return"),
    "missing agent": (["collect.soa.policy=\"soa\"", "collect.soa.agent=\"no/such/agent.pt\""], "no/such/agent.pt"),
    "count out of range": (["train.n_critics=1000000000"], "--critics"),
    "option the rule does not read": (["train.threshold_scale=-1"], "--threshold-scale"),
    "train dataset not made": (["train.datasets=[\"nope\"]"], "nope"),
    "mix source not collected": (["mix.soa=\"nope\""], "nope"),
    "report option": (["report.n_boot=0"], "--n-boot"),
    "eval episodes": (["eval.episodes=100000"], "eval.episodes"),
}


def _sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def _state(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``root`` with its hash and modification time."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def _error_line(r, expected: str) -> str:
    assert r.exit_code != 0, r.output
    assert "Traceback" not in r.output and "unexpected" not in r.output, r.output
    lines = [line for line in r.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.output
    assert expected in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_recipe_creates_no_run_directory(tmp_path, case):
    overrides, expected = BAD[case]
    run = tmp_path / "run"
    r = runner.invoke(app, ["run", str(SMOKE), *_sets(overrides), "--run-dir", str(run)])
    _error_line(r, expected)
    assert not run.exists()


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_recipe_leaves_an_existing_run_directory_as_it_was(tmp_path, case):
    overrides, expected = BAD[case]
    run = tmp_path / "run"
    (run / "datasets").mkdir(parents=True)
    (run / "recipe.json").write_text('{"recipe": "the one run before"}\n')
    (run / "manifest.json").write_text('{"uges_manifest": 1, "entries": []}\n')
    (run / "notes.txt").write_text("mine\n")
    os.utime(run / "recipe.json", ns=(1, 1))
    before = _state(run)
    r = runner.invoke(app, ["run", str(SMOKE), *_sets(overrides), "--run-dir", str(run)])
    _error_line(r, expected)
    assert _state(run) == before
    assert sorted(p.name for p in run.iterdir()) == ["datasets", "manifest.json", "notes.txt", "recipe.json"]


def test_the_env_of_the_issue_is_refused_before_recipe_json(tmp_path):
    """The case of the issue: an env that does not exist left recipe.json behind."""
    recipe = tmp_path / "r.toml"
    recipe.write_text(SMOKE.read_text().replace('id = "uges/Monolith-v0"', 'id = "NoSuchEnv-v0"'))
    r = runner.invoke(app, ["run", str(recipe), "--run-dir", str(tmp_path / "run")])
    assert "unknown env 'NoSuchEnv-v0'" in _error_line(r, "NoSuchEnv-v0")
    assert not (tmp_path / "run").exists()
