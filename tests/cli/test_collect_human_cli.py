"""`uges collect --policy human` through CliRunner, headless, with keys injected via teleop.EVENT_SOURCE."""

import json

import pygame
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset
from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT
from uges_cli.envs.monolith_expert import expert_action
from uges_cli.rollout import teleop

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
        if status.holding:  # the window holds the final result: Enter closes it
            return [teleop.key_event(pygame.K_RETURN)]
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
        (["--policy", "human", "--episodes", "1", "--device", "cuda"], "must be one of keyboard, gamepad"),
        (["--policy", "scripted", "--episodes", "1", "--device", "gamepad"], "only for --policy soa, expert or human"),
        (["--policy", "scripted", "--episodes", "1", "--no-hold"], "--no-hold is for --policy human"),
        (["--policy", "human", "--episodes", "1", "--hold", "--no-hold"], "give one of --hold and --no-hold"),
    ],
)
def test_bad_human_input(tmp_path, args, message):
    r = run("collect", *args, "--run-dir", tmp_path / "run")
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    datasets = tmp_path / "run" / "datasets"
    assert not datasets.exists() or not list(datasets.iterdir())


# --- the real thing: `uges collect --policy human` on an X server (Xvfb with Mesa), keys typed by xdotool ---

XDOTOOL_KEYS = {LEFT: "Left", RIGHT: "Right", FORWARD: "Up", BACKWARD: "Down"}


def test_teleop_on_an_x_server_typed_on_the_keyboard(tmp_path, xvfb_env):
    import subprocess
    import sys
    import time

    import gymnasium as gym
    from system_tools import require_tool

    from uges_cli.rollout.core import episode_seed

    require_tool("xdotool", "xdotool")  # skipped without it here, failed in CI
    # The keys: the scripted expert's actions from the first start pose of --seed 4.
    env = gym.make("uges/Monolith-v0")
    env.reset(seed=episode_seed(4, 0))
    actions, done = [], False
    while not done:
        actions.append(expert_action(*env.unwrapped.robot_pose()))
        done = any(env.step(actions[-1])[2:4])
    env.close()
    child_env = xvfb_env
    uges = [sys.executable, "-c", "import sys; from uges_cli.cli import main; sys.argv[0] = 'uges'; main()"]
    cmd = [*uges, "collect", "--policy", "human", "--episodes", "1", "--seed", "4", "--operator", "xvfb",
           "--window-scale", "0.5", "--run-dir", str(tmp_path / "run")]
    child = subprocess.Popen(cmd, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        xdo = {"env": child_env, "capture_output": True, "text": True, "timeout": 30}
        window, deadline = "", time.monotonic() + 90
        while not window:  # the window, found by its _NET_WM_PID (--name misses UTF-8 titles in some locales)
            assert child.poll() is None, child.communicate()[1][-2000:]  # died before showing a window
            assert time.monotonic() < deadline, "no teleop window in 90 s"
            time.sleep(0.2)
            found = subprocess.run(["xdotool", "search", "--pid", str(child.pid)], **xdo)
            window = found.stdout.split()[0] if found.returncode == 0 and found.stdout.split() else ""
        subprocess.run(["xdotool", "windowfocus", "--sync", window], check=True, **xdo)
        for a in actions:  # one press = one step; the recorder redraws between presses
            subprocess.run(["xdotool", "key", XDOTOOL_KEYS[a]], check=True, **xdo)
            time.sleep(0.03)
        time.sleep(1.0)
        assert child.poll() is None, "the window closed on the last step instead of holding the result"
        subprocess.run(["xdotool", "key", "Return"], check=True, **xdo)  # a key that does not drive closes it
        out, err = child.communicate(timeout=90)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 0 and "X Error" not in err, err[-2000:]
    ds = open_dataset(out.strip().splitlines()[-1])
    ep = next(ds.iter_episodes())
    assert ds.total_episodes == 1 and ds.episode_metadata()[0]["success"]
    assert [int(a) for a in ep.actions] == [int(a) for a in actions]


def test_gamepad_without_a_pad_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)  # whatever this machine has plugged in
    monkeypatch.setattr(teleop, "EVENT_SOURCE", operator())
    r = human(tmp_path, "--episodes", "1", "--device", "gamepad")
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert r.output.strip().startswith("error: no gamepad found") and "--device keyboard" in r.output
    datasets = tmp_path / "run" / "datasets"
    assert not datasets.exists() or not list(datasets.iterdir())


def test_no_hold_closes_after_the_last_episode(tmp_path, monkeypatch):
    calls = []

    def source(status):
        calls.append(status.holding)
        return [teleop.key_event(ACTION_KEYS[expert_action(*status.env.unwrapped.robot_pose())])]

    monkeypatch.setattr(teleop, "EVENT_SOURCE", source)
    r = human(tmp_path, "--episodes", "1", "--no-hold")
    assert r.exit_code == 0, r.output
    assert calls and not any(calls)
    entry = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"][-1]
    assert entry["config"]["hold"] is False and entry["teleop"]["device"] == "keyboard"


# --- `uges collect --policy human --device gamepad` on an X server, a virtual gamepad attached to SDL ---

_GAMEPAD_SESSION = r"""
import os, sys, threading, time
sys.path.insert(0, sys.argv[1])  # tests/: the virtual gamepad
import pygame
from virtual_gamepad import VirtualGamepad
from uges_cli.cli import main
from uges_cli.rollout import teleop

moves = [tuple(int(v) for v in m.split(":")) for m in sys.argv[2].split(",")]
pad = VirtualGamepad()  # before uges starts: it opens the first pad pygame sees
holding = threading.Event()
real_hold = teleop._hold


def hold(*a, **kw):  # only to know when the result is on screen; the real hold runs
    holding.set()
    return real_hold(*a, **kw)


def wait_for(read, want):
    deadline = time.monotonic() + 30
    while read() != want:  # SDL has polled the pad, so the event is in the queue
        assert time.monotonic() < deadline, f"SDL never saw the pad at {want}"
        time.sleep(0.005)


def operator():
    while not (pygame.display.get_init() and pygame.display.get_surface()):
        time.sleep(0.05)
    seen = pygame.joystick.Joystick(pad.index)
    for move in moves:  # one d-pad press and release per step
        for state in (move, (0, 0)):
            pad.hat(*state)
            wait_for(lambda: seen.get_hat(0), state)
    if not holding.wait(20):  # the episode did not end on the last move: fail now, not at the test's timeout
        print("the recorder never held a result", file=sys.stderr, flush=True)
        os._exit(3)
    time.sleep(0.5)
    print("held:", pygame.display.get_surface() is not None, file=sys.stderr)
    pad.button(0, True)  # A: any button closes the window
    wait_for(lambda: seen.get_button(0), 1)
    pad.button(0, False)


teleop._hold = hold
threading.Thread(target=operator, daemon=True).start()
sys.argv = ["uges", *sys.argv[3:]]
main()
"""


def test_gamepad_teleop_on_an_x_server(tmp_path, xvfb_env):
    import subprocess
    import sys
    from pathlib import Path

    import gymnasium as gym

    from uges_cli.rollout.core import episode_seed

    env = gym.make("uges/Monolith-v0")
    env.reset(seed=episode_seed(4, 0))
    actions, done = [], False
    while not done:
        actions.append(expert_action(*env.unwrapped.robot_pose()))
        done = any(env.step(actions[-1])[2:4])
    env.close()
    hat = {LEFT: "-1:0", RIGHT: "1:0", FORWARD: "0:1", BACKWARD: "0:-1"}
    tests = str(Path(__file__).resolve().parents[1])
    cmd = [sys.executable, "-c", _GAMEPAD_SESSION, tests, ",".join(hat[a] for a in actions),
           "collect", "--policy", "human", "--device", "gamepad", "--episodes", "1", "--seed", "4",
           "--operator", "pad", "--obs", "depth", "--window-scale", "0.5", "--run-dir", str(tmp_path / "run")]
    r = subprocess.run(cmd, env=xvfb_env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "X Error" not in r.stderr, r.stderr[-3000:]
    assert "held: True" in r.stderr  # the window stayed on the result until the button
    ds = open_dataset(r.stdout.strip().splitlines()[-1])
    ep = next(ds.iter_episodes())
    assert ds.total_episodes == 1 and ds.episode_metadata()[0]["success"]
    assert [int(a) for a in ep.actions] == [int(a) for a in actions]
    assert ds.uges["teleop"]["device"] == "gamepad" and "d-pad / left stick" in ds.uges["teleop"]["gamepad"]
    assert "gamepad" in ds.metadata["description"]
    entry = json.loads((tmp_path / "run" / "manifest.json").read_text())["entries"][-1]
    assert entry["teleop"]["device"] == "gamepad" and entry["teleop"]["gamepad"]
