"""`uges collect --policy human` through CliRunner, headless, with keys injected via teleop.EVENT_SOURCE."""

import json

import pygame
import pytest
from typer.testing import CliRunner

from uges_cli import teleop
from uges_cli.cli import app
from uges_cli.data.minari_io import open_dataset
from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT
from uges_cli.envs.monolith_expert import expert_action

runner = CliRunner()
ACTION_KEYS = {LEFT: pygame.K_LEFT, RIGHT: pygame.K_RIGHT, FORWARD: pygame.K_UP, BACKWARD: pygame.K_DOWN}


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(autouse=True)
def headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")


def operator(plan=None):
    """An event source: the scripted expert's key each step; ``plan[(attempt, step)]`` = another key."""
    plan = dict(plan or {})

    def source(status):
        key = plan.pop((status.attempt, status.step), None)
        if key is None:
            key = ACTION_KEYS[expert_action(*status.env.unwrapped.robot_pose())]
        return [teleop.key_event(key)]

    return source


def human(tmp_path, *args):
    return run("collect", "--policy", "human", "--window-scale", "0.25", "--run-dir", tmp_path / "run", *args)


def test_human_demonstrations_dataset(tmp_path, monkeypatch):
    # attempt 1 is discarded after 4 steps; attempts 0, 2, 3 are kept
    monkeypatch.setattr(teleop, "EVENT_SOURCE", operator({(1, 4): pygame.K_BACKSPACE}))
    r = human(tmp_path, "--successful", "3", "--operator", "alice", "--seed", "5")
    assert r.exit_code == 0, r.output
    path = r.stdout.strip().splitlines()[-1]
    assert path.endswith("datasets/human-v0")
    ds = open_dataset(path)
    assert ds.total_episodes == 3 and ds.metadata["algorithm_name"] == "human"
    assert ds.metadata["author"] == ["alice"]
    assert ds.uges["operator"] == "alice" and ds.uges["source_policy"] == "human"
    assert ds.env_id == "uges/Monolith-v0" and "render_mode" not in ds.env_spec.kwargs
    metas = ds.episode_metadata()
    assert [m["source"] for m in metas] == ["human"] * 3
    assert [m["operator"] for m in metas] == ["alice"] * 3
    assert all(m["success"] for m in metas)
    eps = list(ds.iter_episodes())
    assert [m["total_steps"] for m in metas] == [e.length for e in eps]
    assert ds.total_steps == sum(e.length for e in eps)
    assert all(e.terminations[-1] and e.rewards[-1] == 1.0 for e in eps)
    entry = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"][-1]
    assert entry["config"]["operator"] == "alice"
    assert entry["teleop"]["discarded"] == 1 and entry["teleop"]["kept"] == 3
    assert not entry["teleop"]["quit_early"]


def test_quit_early_writes_what_was_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(teleop, "EVENT_SOURCE", operator({(2, 3): pygame.K_q}))
    r = human(tmp_path, "--successful", "10", "--operator", "bob", "--obs", "depth", "--image-size", "16")
    assert r.exit_code == 0, r.output
    assert "quit early" in r.output
    ds = open_dataset(tmp_path / "run" / "datasets" / "human-v0")
    assert ds.total_episodes == 2 and ds.stats().successful == 2
    assert next(ds.iter_episodes()).observations.shape[1:] == (1, 16, 16)
    entry = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"][-1]
    assert entry["teleop"]["quit_early"] and entry["teleop"]["kept"] == 2


def test_quit_with_nothing_kept_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(teleop, "EVENT_SOURCE", operator({(0, 2): pygame.K_ESCAPE}))
    r = human(tmp_path, "--episodes", "3")
    assert r.exit_code == 1 and "nothing was written" in r.output and "Traceback" not in r.output
    datasets = tmp_path / "run" / "datasets"
    assert not datasets.exists() or not list(datasets.iterdir())


def test_no_display_suggests_scripted(tmp_path, monkeypatch):
    for var in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(teleop.sys, "platform", "linux")
    r = human(tmp_path, "--episodes", "1")
    assert r.exit_code == 1 and "--policy scripted" in r.output and "Traceback" not in r.output
    assert r.output.strip().count("\n") == 0
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--policy", "scripted", "--episodes", "1", "--operator", "al"], "--operator is for --policy human"),
        (["--policy", "scripted", "--episodes", "1", "--window-scale", "2"], "--window-scale is for"),
        (["--policy", "human", "--successful", "1", "--max-episodes", "3"], "does not apply"),
        (["--policy", "human", "--episodes", "1", "--window-scale", "9"], "window-scale"),
        (["--policy", "human", "--episodes", "1", "--operator", "a", "--author", "b"], "give --operator only"),
        (["--policy", "human", "--episodes", "1", "--env", "HalfCheetah-v5"], "no human policy"),
        (["--policy", "human", "--episodes", "1", "--label", "x"], "--label is for --import"),
    ],
)
def test_bad_human_input(tmp_path, args, message):
    r = run("collect", *args, "--run-dir", tmp_path / "run")
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    datasets = tmp_path / "run" / "datasets"
    assert not datasets.exists() or not list(datasets.iterdir())
