"""A uges (or any Minari) dataset as d3rlpy's ``MDPDataset``, every episode aligned.

Minari stores T+1 observations per episode (the last is the one after the final
step) against T actions; d3rlpy's flat ``MDPDataset`` wants one observation per
action and finds episodes by their ``terminals``/``timeouts`` flags.
``d3rlpy.datasets.get_minari`` concatenates the T+1 observations as they are, so
each episode shifts the next one's observations by a row: from the second episode
on every observation is paired with a later step's action, and nothing fails. Here
each episode contributes its first T observations (the observation *before* each
action), so d3rlpy's episode k is the dataset's episode k, step for step.

d3rlpy's layout has no room for an episode's final observation: on a terminal step
it bootstraps from nothing, and it drops the last transition of an episode that
did not terminate (it has no next observation there), as it does for every
dataset. An episode ends only at its last step here, with ``terminals`` where
the MDP ended and ``timeouts`` otherwise (a time limit, or a collector's cut),
so d3rlpy never merges two episodes.

:func:`d3rlpy_arrays` is plain numpy; :func:`to_d3rlpy` imports d3rlpy
(``pip install "uges[d3rlpy]"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from uges_cli.data.minari_ids import find_in_minari_root
from uges_cli.data.minari_read import DatasetReader, open_dataset
from uges_cli.data.transitions import flatten, read_flat_of
from uges_cli.data.validate import check_all, check_transitions
from uges_cli.errors import UgesError

#: What to install when d3rlpy is missing (d3rlpy 2.8 pins gymnasium 1.0.0, so it is an extra).
INSTALL_HINT = "pip install 'uges[d3rlpy]'"


@dataclass
class D3rlpyArrays:
    """The arrays of d3rlpy's ``MDPDataset`` constructor, one row per transition.

    Attributes:
        observations: ``[N, *obs_shape]`` the observation each action was taken in
            (float32, or uint8 for images).
        actions: ``[N]`` int64 (discrete) or ``[N, act_dim]`` float32.
        rewards: ``[N, 1]`` float32.
        terminals: ``[N]`` float32, 1 at the last step of an episode that ended the MDP.
        timeouts: ``[N]`` float32, 1 at the last step of every other episode.
        episode: ``[N]`` int32 the dataset episode of each row.
        discrete: whether the actions are discrete.
        action_size: the number of actions (discrete) or the action's dimension.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    episode: np.ndarray
    discrete: bool
    action_size: int


def _reader(dataset: DatasetReader | str | Path) -> DatasetReader:
    if isinstance(dataset, DatasetReader):
        return dataset
    path = Path(dataset)
    if not path.exists():  # a Minari id, looked up where Minari looks (MINARI_DATASETS_PATH)
        path = find_in_minari_root(str(dataset)) or path
    return open_dataset(path)


def _action_size(space: gym.Space) -> tuple[bool, int]:
    if isinstance(space, gym.spaces.Discrete):
        return True, int(space.n)  # from the space: the data may never use the highest action
    if isinstance(space, gym.spaces.Box):
        return False, int(np.prod(space.shape))
    raise UgesError(f"d3rlpy takes Discrete or Box actions; this dataset's action space is {space}")


def d3rlpy_arrays(dataset: DatasetReader | str | Path) -> D3rlpyArrays:
    """The dataset (an open reader, a dataset folder or a Minari id) as :class:`D3rlpyArrays`.

    Raises:
        UgesError: no readable dataset there, data that training would refuse too (NaN, actions
            outside the space...), dictionary observations, or actions d3rlpy cannot take.
    """
    reader = _reader(dataset)
    discrete, action_size = _action_size(reader.action_space)
    if not isinstance(reader.observation_space, gym.spaces.Box):
        raise UgesError(f"d3rlpy takes array observations; {reader.dataset_id} has {reader.observation_space}")
    where = f"dataset {reader.dataset_id}"
    flat = read_flat_of(reader)
    # Checked as at the door of training (counts, spaces, NaN/inf): d3rlpy would train on anything.
    if flat is not None:
        t = flat.transitions
        check_transitions(t, flat.lengths, reader.observation_space, reader.action_space, where)
    else:  # what the one-pass reader does not read: episode by episode
        episodes = list(reader.iter_episodes())
        check_all(episodes, reader.observation_space, reader.action_space, where)
        t = flatten(episodes)
    if len(t) == 0:
        raise UgesError(f"{where} has no transitions to give d3rlpy")
    # obs_index points at the row before each action: the episode's first T of its T+1 rows.
    obs = t.observations[t.obs_index]
    if obs.dtype != np.uint8:
        obs = obs.astype(np.float32, copy=False)
    last = np.append(t.episode[1:] != t.episode[:-1], True)  # [N] each episode's last step
    terminals = (last & (t.terminated[:] > 0)).astype(np.float32)
    timeouts = (last & (terminals == 0)).astype(np.float32)
    actions = t.actions.astype(np.int64 if discrete else np.float32, copy=False)
    if not discrete:
        actions = actions.reshape(len(actions), -1)
    return D3rlpyArrays(observations=obs, actions=actions, rewards=t.rewards.astype(np.float32).reshape(-1, 1),
                        terminals=terminals, timeouts=timeouts, episode=t.episode, discrete=discrete,
                        action_size=action_size)


def to_d3rlpy(dataset: DatasetReader | str | Path, **kwargs: Any):
    """The dataset as a ``d3rlpy.dataset.MDPDataset`` whose episodes are the dataset's, in order.

    Args:
        dataset: an open reader, a dataset folder (``RUN/datasets/mix-v0``) or a Minari id.
        kwargs: passed on to ``MDPDataset`` (``transition_picker``, ``trajectory_slicer``).

    Raises:
        UgesError: d3rlpy is not installed, or :func:`d3rlpy_arrays` refuses the dataset.
    """
    try:
        from d3rlpy.constants import ActionSpace
        from d3rlpy.dataset import MDPDataset
    except ImportError:
        raise UgesError(f"the d3rlpy bridge needs d3rlpy: {INSTALL_HINT}") from None
    a = d3rlpy_arrays(dataset)
    space = ActionSpace.DISCRETE if a.discrete else ActionSpace.CONTINUOUS
    return MDPDataset(a.observations, a.actions, a.rewards, a.terminals, timeouts=a.timeouts,
                      action_space=space, action_size=a.action_size, **kwargs)
