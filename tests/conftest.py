"""Shared test set-up: headless rendering, a real X server for the teleop window, and small datasets made on the fly."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest

import uges_cli  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_write import write_dataset

#: The d3rlpy bridge's real mix (``mix_run``), shared by tests/unit/data and tests/d3rlpy; the LeRobot
#: export of a labelled run (``exported``), shared by tests/cli and tests/lerobot.
pytest_plugins = ["d3rlpy_fixtures", "lerobot_fixtures"]


def make_episode(rng, length, obs_shape=(7,), source="scripted", success=True, terminated=True,
                 obs_dtype=np.float32, n_actions=4):
    """A random episode of ``length`` steps; ends terminated or truncated."""
    if np.issubdtype(obs_dtype, np.integer):
        obs = rng.integers(0, 256, size=(length + 1, *obs_shape), dtype=obs_dtype)
    else:
        obs = rng.normal(size=(length + 1, *obs_shape)).astype(obs_dtype)
    terms = np.zeros(length, dtype=bool)
    truncs = np.zeros(length, dtype=bool)
    if terminated:
        terms[-1] = True
    else:
        truncs[-1] = True
    rewards = np.zeros(length)
    if success:
        rewards[-1] = 1.0
    return Episode(obs, rng.integers(0, n_actions, size=length), rewards, terms, truncs, source, success)


def write_synthetic(dest, episodes, obs_space=None, env_id="uges/Monolith-v0", **kw):
    """Write episodes as a dataset with Monolith's state spaces (or ``obs_space``)."""
    env = gym.make(env_id)
    try:
        return write_dataset(
            dest, episodes,
            observation_space=obs_space or env.observation_space,
            action_space=env.action_space,
            env_spec=env.spec,
            algorithm_name=kw.pop("algorithm_name", "scripted"),
            description="synthetic test data",
            **kw,
        )
    finally:
        env.close()


@pytest.fixture(scope="session")
def spaces():
    """Monolith's `state` observation and action spaces."""
    env = gym.make("uges/Monolith-v0")
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


@pytest.fixture
def one_thread():
    """Tiny tensors run faster on one torch thread, and on a shared 2-core machine idle
    OpenMP workers spinning between ops would otherwise slow every op down."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _start_xvfb():
    """Start Xvfb on a free display number (it picks one and writes it to ``-displayfd``); (process, ':N')."""
    import select
    import subprocess

    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    number = b""
    while not number.endswith(b"\n") and select.select([r], [], [], 30)[0]:  # Xvfb writes it once listening
        chunk = os.read(r, 64)
        if not chunk:
            break
        number += chunk
    os.close(r)
    number = number.decode().strip()
    if not number:
        proc.kill()
        proc.wait()
        raise RuntimeError("Xvfb did not start")
    return proc, f":{number}"


@pytest.fixture
def xvfb_env():
    """The environment of a child process that draws on a real X server (Xvfb with Mesa), stopped afterwards.

    ``DISPLAY`` names the server, MuJoCo renders with EGL, and SDL's dummy driver
    and framebuffer settings of this process are left out, so the child takes the
    real X11 path. Skips when Xvfb is not installed, and fails in CI (``CI=true``), which
    must install it (:mod:`system_tools`).
    """
    from system_tools import require_tool

    require_tool("Xvfb", "xvfb")
    proc, display = _start_xvfb()
    env = {k: v for k, v in os.environ.items() if k not in ("SDL_VIDEODRIVER", "SDL_FRAMEBUFFER_ACCELERATION")}
    env.update(DISPLAY=display, MUJOCO_GL="egl")
    try:
        yield env
    finally:
        proc.kill()
        proc.wait()


SMOKE_RECIPE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "recipes", "smoke.toml")


@pytest.fixture(scope="session")
def smoke_run_dir(tmp_path_factory):
    """``uges run recipes/smoke.toml`` once for the session (about 20 s), in a fresh process.

    It runs from a temporary folder with ``--run-dir run`` (relative), so the absolute
    path of the run directory appears nowhere on its command line: a file that holds it
    got it from uges. Returns the run directory. Read-only for the tests: a test that
    changes it copies it first (``shutil.copytree``).
    """
    import subprocess
    import sys

    where = tmp_path_factory.mktemp("smoke-run")
    code = "import sys; from uges_cli.cli import main; sys.argv[0] = 'uges'; sys.exit(main())"
    r = subprocess.run([sys.executable, "-c", code, "run", SMOKE_RECIPE, "--run-dir", "run"], cwd=where,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return where / "run"
