"""Check a dataset's episodes once, where they enter a run.

``collect --import``, ``mix`` and ``train`` pass every episode they read
through :func:`checked` (or :func:`check_episode`), so bad data is refused
before anything is written, with a message that names the dataset, the
episode, the field and the first offending step:

    dataset soa-v0: episode 3: actions hold 7 at step 12, outside Discrete(5) (0..4)

What is refused: an episode with no steps; observation, reward or flag counts
that do not match the actions (Minari: T actions, T+1 observations); shapes or
dtypes that do not fit the declared observation and action spaces; discrete
actions outside the space; Box actions outside its bounds; NaN or infinite
observations, actions or rewards; a dataset with no episodes. Each check is
one vectorised numpy pass per episode.
"""

from __future__ import annotations

from typing import Iterable, Iterator

import numpy as np
from gymnasium import spaces

from uges_cli.data.episodes import Episode
from uges_cli.errors import UgesError

#: Box actions may overshoot their bounds by this much (relative to the bound's
#: magnitude, at least this absolute), to forgive float32/float64 round trips.
BOUND_TOLERANCE = 1e-6


class InvalidDataset(UgesError):
    """A dataset holds data that uges refuses to use (exit code 1)."""


def _space_name(space) -> str:
    return type(space).__name__


def _first_bad(mask: np.ndarray) -> int:
    """The step (first axis index) of the first True in ``mask``."""
    flat = mask.reshape(len(mask), -1).any(axis=1)
    return int(np.argmax(flat))


def _check_counts(ep: Episode) -> str | None:
    n = len(ep.actions)
    if n == 0:
        return "has no steps (0 actions)"
    if len(ep.observations) != n + 1:
        return f"has {len(ep.observations)} observations for {n} actions (needs {n + 1}: one after the last step)"
    for name in ("rewards", "terminations", "truncations"):
        got = len(getattr(ep, name))
        if got != n:
            return f"has {got} {name} for {n} actions"
    return None


def _check_finite(name: str, arr: np.ndarray) -> str | None:
    if arr.dtype.kind in "fc":
        bad = ~np.isfinite(arr)
        if bad.any():
            step = _first_bad(bad)
            value = arr.reshape(len(arr), -1)[step][bad.reshape(len(arr), -1)[step]][0]
            return f"{name} hold {value} at step {step} (uges uses only finite data)"
    elif arr.dtype.kind not in "biu":
        return f"{name} have dtype {arr.dtype}, not numbers"
    return None


def _check_observations(obs: np.ndarray, space) -> str | None:
    shape = getattr(space, "shape", None)
    if isinstance(space, spaces.Discrete):  # one integer per step
        if obs.ndim != 1 or obs.dtype.kind not in "biu":
            return f"observations have shape {obs.shape[1:]} and dtype {obs.dtype}; {space} needs one integer per step"
        return None
    if not isinstance(space, spaces.Box):
        return None  # Dict/Tuple/... spaces: uges has no learner for them, and says so there
    if tuple(obs.shape[1:]) != tuple(shape):
        return f"observations have shape {tuple(obs.shape[1:])}, the observation space {space} has {tuple(shape)}"
    if not np.can_cast(obs.dtype, space.dtype, "same_kind"):
        return f"observations have dtype {obs.dtype}, the observation space {space} has {space.dtype}"
    return _check_finite("observations", obs)


def _check_actions(act: np.ndarray, space) -> str | None:
    if isinstance(space, spaces.Discrete):
        if act.ndim == 2 and act.shape[1] == 1:
            act = act[:, 0]
        if act.ndim != 1:
            return f"actions have shape {act.shape[1:]}; {space} needs one integer per step"
        if act.dtype.kind == "f":
            if not np.isfinite(act).all():
                return _check_finite("actions", act)
            if (act != np.round(act)).any():
                step = _first_bad(act != np.round(act))
                return f"actions hold {act[step]} at step {step}; {space} needs integers"
        elif act.dtype.kind not in "biu":
            return f"actions have dtype {act.dtype}; {space} needs integers"
        lo, hi = int(getattr(space, "start", 0)), int(getattr(space, "start", 0)) + int(space.n) - 1
        bad = (act < lo) | (act > hi)
        if bad.any():
            step = _first_bad(bad)
            return f"actions hold {act[step].item()} at step {step}, outside {space} ({lo}..{hi})"
        return None
    if not isinstance(space, spaces.Box):
        return None  # MultiDiscrete/MultiBinary/...: no learner takes them, and says so there
    shape = space.shape
    if tuple(act.shape[1:]) != tuple(shape):
        return f"actions have shape {tuple(act.shape[1:])}, the action space {space} has {tuple(shape)}"
    problem = _check_finite("actions", act)
    if problem:
        return problem
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    a = act.astype(np.float64, copy=False)
    tol_low = np.maximum(BOUND_TOLERANCE, BOUND_TOLERANCE * np.abs(low))
    tol_high = np.maximum(BOUND_TOLERANCE, BOUND_TOLERANCE * np.abs(high))
    bad = (a < low - tol_low) | (a > high + tol_high)
    if bad.any():
        step = _first_bad(bad)
        row = a[step].reshape(-1)
        which = int(np.argmax(bad[step].reshape(-1)))
        return (f"actions hold {row[which]:g} (component {which}) at step {step}, outside the action space "
                f"bounds [{low.reshape(-1)[which]:g}, {high.reshape(-1)[which]:g}]")
    return None


def _check_rewards_and_flags(ep: Episode) -> str | None:
    rewards = np.asarray(ep.rewards)
    if rewards.ndim != 1:
        return f"rewards have shape {rewards.shape}; one number per step is needed"
    problem = _check_finite("rewards", rewards)
    if problem:
        return problem
    for name in ("terminations", "truncations"):
        flags = np.asarray(getattr(ep, name))
        if flags.ndim != 1:
            return f"{name} have shape {flags.shape}; one flag per step is needed"
        if flags.dtype.kind != "b" and not np.isin(flags, (0, 1)).all():
            step = _first_bad(~np.isin(flags, (0, 1)))
            return f"{name} hold {flags[step]} at step {step}, not a true/false flag"
    return None


def episode_problem(ep: Episode, observation_space, action_space) -> str | None:
    """What is wrong with ``ep`` for these spaces (field, value, first step), or None."""
    return (
        _check_counts(ep)
        or _check_observations(np.asarray(ep.observations), observation_space)
        or _check_actions(np.asarray(ep.actions), action_space)
        or _check_rewards_and_flags(ep)
    )


def check_episode(ep: Episode, index: int, observation_space, action_space, where: str) -> Episode:
    """Return ``ep`` if it is usable, else raise naming ``where`` and episode ``index``.

    Raises:
        InvalidDataset: see the module docstring for what is refused.
    """
    problem = episode_problem(ep, observation_space, action_space)
    if problem is not None:
        raise InvalidDataset(f"{where}: episode {index} {problem}" if problem.startswith(("has ", "is "))
                             else f"{where}: episode {index}: {problem}")
    return ep


def checked(episodes: Iterable[Episode], observation_space, action_space, where: str) -> Iterator[Episode]:
    """Yield ``episodes`` unchanged, checking each on the way (streams: memory stays one episode).

    Raises:
        InvalidDataset: an episode is refused, or there were no episodes at all.
    """
    n = 0
    for n, ep in enumerate(episodes, start=1):
        yield check_episode(ep, n - 1, observation_space, action_space, where)
    if n == 0:
        raise InvalidDataset(f"{where} has no episodes")


def check_all(episodes: Iterable[Episode], observation_space, action_space, where: str) -> int:
    """Check every episode (see :func:`checked`) and return how many there were."""
    n = 0
    for _ in checked(episodes, observation_space, action_space, where):
        n += 1
    return n


def check_transitions(t, lengths: np.ndarray, observation_space, action_space, where: str) -> None:
    """The checks of :func:`check_episode` on a dataset already flattened to ``Transitions``.

    The fast loader reads the arrays straight into place, so the checks run on the
    flat arrays in one vectorised pass each; a problem is reported by episode and step.

    Args:
        t: the flat transitions.
        lengths: ``[n_episodes]`` steps per episode, as the loader read them.

    Raises:
        InvalidDataset: as :func:`check_episode`.
    """
    if len(lengths) == 0:
        raise InvalidDataset(f"{where} has no episodes")
    empty = np.flatnonzero(lengths == 0)
    if len(empty):
        raise InvalidDataset(f"{where}: episode {int(empty[0])} has no steps (0 actions)")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])

    def locate(step: int) -> tuple[int, int]:
        ep = int(np.searchsorted(starts, step, side="right") - 1)
        return ep, step - int(starts[ep])

    obs_rows = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
    for name, problem, step_of in (
        ("observations", _check_observations(t.observations, observation_space),
         lambda row: int(np.searchsorted(obs_rows, row, side="right") - 1)),
        ("actions", _check_actions(t.actions, action_space), None),
        ("rewards", _check_finite("rewards", t.rewards), None),
    ):
        if problem is None:
            continue
        where_step = ""
        if " at step " in problem:
            head, _, tail = problem.partition(" at step ")
            digits = len(tail) - len(tail.lstrip("0123456789"))
            flat = int(tail[:digits])
            if step_of is not None:
                ep = step_of(flat)
                where_step = f"episode {ep}: {head} at step {flat - int(obs_rows[ep])}{tail[digits:]}"
            else:
                ep, step = locate(flat)
                where_step = f"episode {ep}: {head} at step {step}{tail[digits:]}"
        raise InvalidDataset(f"{where}: {where_step or problem}")
