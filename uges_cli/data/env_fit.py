"""Does a dataset fit the env it records? Checked before training writes anything."""

from __future__ import annotations

from typing import Any

import numpy as np

from uges_cli.algos.factory import algo_for
from uges_cli.data.replay import ReplayData
from uges_cli.envs.make import make_env
from uges_cli.errors import UsageError


def check_dataset_fits_env(name: str, data: ReplayData, env_id: str, env_options: dict[str, Any]) -> None:
    """Raise UsageError when the dataset's spaces or actions do not fit the env it records.

    The same action space type and size, the same observation shape, Box bounds
    equal to the env's, and every dataset action inside them (the first one outside
    is named).
    """
    env = make_env(env_id, **env_options)
    try:
        space = env.action_space
        obs_shape = tuple(env.observation_space.shape or ())
    finally:
        env.close()
    ds_space = data.reader.action_space
    if algo_for(space) != algo_for(ds_space):
        raise UsageError(f"{name} has {ds_space} actions but its env {env_id} has {space}")
    if tuple(data.observations.shape[1:]) != obs_shape:
        raise UsageError(f"{name} has observations of shape {tuple(data.observations.shape[1:])}, "
                         f"but {env_id} gives {obs_shape}")
    if hasattr(space, "n"):
        if int(ds_space.n) != int(space.n):
            raise UsageError(f"{name} has {ds_space.n} actions but {env_id} has {space.n}")
        bad = int(((data.actions < 0) | (data.actions >= int(space.n))).sum())
        if bad:
            raise UsageError(f"{name}: {bad} actions outside 0..{int(space.n) - 1}, the actions of {env_id}")
        return
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    if ds_space.shape != space.shape or not (np.allclose(ds_space.low, low) and np.allclose(ds_space.high, high)):
        raise UsageError(f"{name} records action bounds [{_fmt(ds_space.low)}, {_fmt(ds_space.high)}] but "
                         f"{env_id} has [{_fmt(low)}, {_fmt(high)}]")
    acts = data.actions.cpu().numpy()
    # Float32 storage rounds bounds such as 0.4: tolerate a relative 1e-6.
    tol = 1e-6 * np.maximum(1.0, np.abs(high - low))
    outside = (acts < low - tol) | (acts > high + tol)
    if outside.any():
        i = int(np.flatnonzero(outside.any(axis=1))[0])
        raise UsageError(f"{name}: {int(outside.any(axis=1).sum())} actions outside {env_id}'s bounds "
                         f"[{_fmt(low)}, {_fmt(high)}] (first: transition {i}, {_fmt(acts[i])})")


def _fmt(x) -> str:
    """Bounds as text: one number when every dimension has the same, else all of them."""
    x = np.asarray(x, dtype=np.float64).ravel()
    vals = x[:1] if np.all(x == x[0]) else x
    return ", ".join(f"{v:g}" for v in vals)
