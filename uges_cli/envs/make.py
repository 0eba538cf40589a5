"""Making environments by id, with one-line errors for ids and options that don't exist."""

from __future__ import annotations

import re
from typing import Any

import gymnasium as gym

from uges_cli.envs import MONOLITH_ID
from uges_cli.errors import UsageError

#: The environments uges is built and tested for.
SUPPORTED_ENVS = (MONOLITH_ID, "HalfCheetah-v5", "Ant-v5")


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make(env_id, **kwargs)`` with user-facing errors.

    Options left at None are not passed, so each env keeps its own defaults.

    Raises:
        UsageError: unknown env id or an option the env does not take.
    """
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        if isinstance(exc, (gym.error.NameNotFound, gym.error.NamespaceNotFound,
                            gym.error.VersionNotFound, gym.error.UnregisteredEnv,
                            gym.error.DeprecatedEnv)):
            raise UsageError(f"unknown env {env_id!r} (uges supports: {', '.join(SUPPORTED_ENVS)})") from None
        raise UsageError(f"cannot make {env_id}: {exc}") from None
    except TypeError as exc:
        found = re.search(r"keyword argument '(\w+)'", str(exc))
        if found and found.group(1) in kwargs:  # the one option it does not take
            key = found.group(1)
            raise UsageError(f"{env_id} has no option {key} (given {key}={kwargs[key]!r})") from None
        opts = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
        raise UsageError(f"{env_id} does not take the option(s) {opts}") from None
    except ValueError as exc:
        raise UsageError(f"bad option for {env_id}: {exc}") from None


def max_episode_steps(env: gym.Env, default: int = 1000) -> int:
    """The env's time limit, from its spec."""
    spec = env.spec
    return int(spec.max_episode_steps) if spec is not None and spec.max_episode_steps else default
