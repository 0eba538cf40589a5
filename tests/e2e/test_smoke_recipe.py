"""``uges run`` on the smoke recipe, interrupted in the middle of a training run and resumed.

The first run is stopped by an exception raised from the training progress hook
after the second training run's first checkpoint (as a Ctrl-C would); the second
run must skip what is complete, resume that training run from its checkpoint, and
finish; a third has nothing left to do. Then ``uges eval`` on one of the tiny
checkpoints reproduces the run's own final evaluation (fixed evaluation seeds).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.run import run_recipe
from uges_cli.errors import UgesError
from uges_cli.run.executors import InProcessExecutor
from uges_cli.run.recipes import load_recipe
from uges_cli.run.run_dir import RunDir

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
runner = CliRunner()


class Killed(Exception):
    """Stands in for the signal that stops a real run."""


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """The smoke recipe run twice: killed once, then to the end. Returns (run dir, first, second outcome)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `uges run` does by default (--threads 1)
    try:
        yield _killed_and_resumed(tmp_path_factory)
    finally:
        torch.set_num_threads(threads)


def _killed_and_resumed(tmp_path_factory):
    run = RunDir(tmp_path_factory.mktemp("smoke") / "run")
    recipe = load_recipe(SMOKE)
    victim = recipe.train_configs()[1]
    victim_name = victim.run_name(victim.dataset)
    first_ckpt = victim.checkpoint_every
    events = []

    def kill(cfg, rec):
        if cfg.run_name(cfg.dataset) == victim_name and rec["kind"] == "train" and rec["step"] > first_ckpt:
            raise Killed()

    with pytest.raises(Killed):
        run_recipe(recipe, run, on_event=events.append, on_train_progress=kill)
    state = {
        "victim": victim_name,
        "step_at_kill": int(torch.load(run.train_dir(victim_name) / "last.pt", weights_only=True)["step"]),
        "done_before": [(e.kind, e.label) for e in events if e.status == "done"],
    }
    second = run_recipe(load_recipe(SMOKE), run)
    return run, state, second


def test_the_killed_run_stopped_inside_a_training_run(smoke_run):
    run, state, _ = smoke_run
    assert state["step_at_kill"] == load_recipe(SMOKE).train.get("checkpoint_every")
    kinds = [k for k, _ in state["done_before"]]
    assert kinds == ["collect", "collect", "mix", "mix", "train", "eval"]  # the first cell finished


def test_the_rerun_skips_completed_steps_and_resumes(smoke_run):
    run, state, second = smoke_run
    by = {(s.kind, s.label): s for s in second.steps}
    for kind, label in state["done_before"]:
        assert by[(kind, label)].status == "skipped", (kind, label)
    resumed = by[("train", state["victim"])]
    assert resumed.status == "done" and f"resumed from step {state['step_at_kill']}" in resumed.detail
    recipe = load_recipe(SMOKE)
    for cfg in recipe.train_configs():
        name = cfg.run_name(cfg.dataset)
        ck = torch.load(run.train_dir(name) / "last.pt", weights_only=True)
        assert ck["step"] == cfg.steps
        evals = [json.loads(x) for x in (run.train_dir(name) / "metrics.jsonl").read_text().splitlines()]
        steps = [r["step"] for r in evals if r["kind"] == "eval"]
        assert steps == list(range(0, cfg.steps + 1, cfg.eval_every)), name  # no gaps, no duplicates
        assert (run.eval_dir() / f"{name}.json").is_file()
    assert second.report is not None and (second.report.out / "curves.png").is_file()
    rep = json.loads((second.report.out / "report.json").read_text())
    assert {g["sampler"] for g in rep["groups"]} == {"naive", "uges"}
    assert len(rep["human_data_efficiency"]) == 2  # the sweep over 1 and 2 expert trajectories
    assert (run.path / "recipe.json").is_file()
    entries = json.loads((run.path / "manifest.json").read_text())["entries"]
    assert entries[-1]["command"] == "run"


def test_a_third_run_has_nothing_left_but_the_report(smoke_run):
    run, _, _ = smoke_run
    r = runner.invoke(app, ["run", str(SMOKE), "--run-dir", str(run.path)])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == str(run.path / "report")
    assert "13 steps, 12 already complete" in r.output
    assert "human-data efficiency" in r.output and "plot:" in r.output


def test_a_changed_recipe_is_refused_not_mixed_in(smoke_run):
    run, _, _ = smoke_run
    before = {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()}
    with pytest.raises(UgesError, match=r"dataset .*soa-v0 was made with another config \(seed: 1 -> 5\)"):
        run_recipe(load_recipe(SMOKE, ["collect.soa.seed=5"]), run)
    with pytest.raises(UgesError, match=r"training run .* exists with another config \(n_critics: 2 -> 3\)"):
        run_recipe(load_recipe(SMOKE, ["train.n_critics=3"]), run)
    # refused before anything is written: recipe.json still records what the run holds
    assert {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()} == before


def test_an_unreadable_checkpoint_is_named_not_loaded(smoke_run):
    run, _, _ = smoke_run
    victim = run.train_dir("mix-e1-naive-s0") / "last.pt"
    saved = victim.read_bytes()
    try:
        victim.write_bytes(saved[: len(saved) // 2])  # a truncated checkpoint
        with pytest.raises(UgesError, match=r"last.pt .*cannot be read.*it was not loaded"):
            run_recipe(load_recipe(SMOKE), run)
    finally:
        victim.write_bytes(saved)


class _Unshared(InProcessExecutor):
    """An executor whose workers do not see the run directory."""

    def storage_token_needed(self):
        return True

    def check_storage(self, token):
        raise UgesError("the run directory is not shared with the worker on elsewhere")


def test_a_run_refused_by_its_workers_leaves_no_folder(tmp_path):
    with pytest.raises(UgesError, match="not shared with the worker"):
        run_recipe(load_recipe(SMOKE), RunDir(tmp_path / "new"), executor=_Unshared(1))
    assert list(tmp_path.iterdir()) == []


def test_eval_on_a_tiny_trained_checkpoint(smoke_run, tmp_path):
    run, _, _ = smoke_run
    name = "mix-e2-uges-s0"
    out = tmp_path / "again.json"
    r = runner.invoke(app, ["eval", str(run.train_dir(name)), "--episodes", "3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    again = json.loads(out.read_text())
    before = json.loads((run.eval_dir() / f"{name}.json").read_text())
    assert again["returns"] == before["returns"] and again["lengths"] == before["lengths"]
    assert again["step"] == load_recipe(SMOKE).train["steps"]
