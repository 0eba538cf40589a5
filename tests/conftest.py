"""Shared test set-up: headless rendering, and small datasets made on the fly."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest

import uges_cli  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_io import write_dataset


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
