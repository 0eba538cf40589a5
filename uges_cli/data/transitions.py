"""Episodes -> flat transition arrays, the form learners sample batches from.

Observations are stored once per episode (its T+1 rows, back to back) and each
transition points at its row: ``obs = observations[obs_index]`` and
``next_obs = observations[obs_index + 1]``. That keeps image datasets at one
copy of each frame instead of two, and makes a batch one indexing operation.

Termination versus truncation: ``terminated`` is 1 only where the MDP ended
(no bootstrap from ``next_obs``). A step cut by a time limit, or the last step
of an episode that a collector stopped early, keeps ``terminated = 0`` and its
true ``next_obs``, so learners bootstrap there as they should.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from uges_cli.data.episodes import Episode


@dataclass
class Transitions:
    """Flat transitions of many episodes.

    Attributes:
        observations: ``[sum(T_i + 1), *obs_shape]`` every episode's observations, concatenated.
        obs_index: ``[N]`` row of each transition's observation in ``observations``.
        actions: ``[N, *action_shape]``.
        rewards: ``[N]`` float32.
        terminated: ``[N]`` float32, 1 where the episode ended in a terminal state.
        truncated: ``[N]`` float32, 1 at the last step of an episode that did not terminate.
        episode: ``[N]`` int32 index of the episode each transition comes from.
        source: ``[N]`` int16 index into ``source_names``.
        source_names: the source labels, in order of first appearance.
    """

    observations: np.ndarray
    obs_index: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    source: np.ndarray
    source_names: list[str]

    def __len__(self) -> int:
        return len(self.obs_index)

    @property
    def obs(self) -> np.ndarray:
        """``[N, *obs_shape]`` observation at each transition (a copy)."""
        return self.observations[self.obs_index]

    @property
    def next_obs(self) -> np.ndarray:
        """``[N, *obs_shape]`` observation after each transition (a copy)."""
        return self.observations[self.obs_index + 1]

    def source_mask(self, name: str) -> np.ndarray:
        """Boolean ``[N]`` mask of the transitions from source ``name``."""
        if name not in self.source_names:
            return np.zeros(len(self), dtype=bool)
        return self.source == self.source_names.index(name)


def flatten(episodes: Iterable[Episode]) -> Transitions:
    """Concatenate episodes into :class:`Transitions` (see the module docstring)."""
    eps = list(episodes)
    if not eps:
        raise ValueError("no episodes to flatten")
    lengths = np.array([e.length for e in eps], dtype=np.int64)
    n = int(lengths.sum())
    rows = int((lengths + 1).sum())
    first = eps[0]
    observations = np.empty((rows, *first.observations.shape[1:]), dtype=first.observations.dtype)
    actions = np.empty((n, *first.actions.shape[1:]), dtype=first.actions.dtype)
    rewards = np.empty(n, dtype=np.float32)
    terminated = np.zeros(n, dtype=np.float32)
    truncated = np.zeros(n, dtype=np.float32)
    obs_index = np.empty(n, dtype=np.int64)
    episode = np.empty(n, dtype=np.int32)
    source = np.empty(n, dtype=np.int16)
    source_names: list[str] = []

    row = 0
    t = 0
    for i, ep in enumerate(eps):
        T = ep.length
        observations[row : row + T + 1] = ep.observations
        obs_index[t : t + T] = np.arange(row, row + T)
        actions[t : t + T] = ep.actions
        rewards[t : t + T] = ep.rewards
        terminated[t : t + T] = ep.terminations
        if T and not ep.terminations[-1]:
            truncated[t + T - 1] = 1.0  # time limit or a collector's cut: bootstrap from next_obs
        episode[t : t + T] = i
        if ep.source not in source_names:
            source_names.append(ep.source)
        source[t : t + T] = source_names.index(ep.source)
        row += T + 1
        t += T
    return Transitions(
        observations=observations,
        obs_index=obs_index,
        actions=actions,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        episode=episode,
        source=source,
        source_names=source_names,
    )


@dataclass
class FlatDataset:
    """What :func:`read_flat` reads: the transitions and each episode's labels.

    Attributes:
        transitions: every episode, flat.
        lengths: ``[n_episodes]`` int64 steps per episode (the length of its actions).
        sources: each episode's ``source`` label (the dataset's default where it has none).
        roles: each episode's ``role`` (from ``uges mix``), None where it has none.
    """

    transitions: Transitions
    lengths: np.ndarray
    sources: list[str]
    roles: list


def read_flat_of(reader: Any) -> FlatDataset | None:
    """Every episode of an open dataset (a :class:`~uges_cli.data.minari_read.MinariReader`) as
    flat transitions with each episode's ``source`` and ``role``, in one pass over its HDF5
    file; None where that pass does not apply (then read through ``reader.iter_episodes``)."""
    path = reader.main_data_file
    if path is None or reader.total_episodes == 0:
        return None
    default_source = str(reader.metadata.get("algorithm_name", "unknown"))
    return read_flat(path, reader.total_episodes, reader.total_steps, default_source)


def read_flat(h5_path: Path, n_episodes: int, total_steps: int, default_source: str) -> FlatDataset | None:
    """All episodes of a Minari ``main_data.hdf5`` as flat arrays, in one pass, or None.

    The arrays are allocated once at their final size (the dataset's counts from
    metadata.json) and each episode's datasets are read by libhdf5 straight into their
    slices: loading holds the data once, with no per-episode arrays or dictionaries.
    The pass opens each episode group once and reads two attributes (``source``,
    ``role``; from the ``uges_*`` infos where a tool such as ``minari combine``
    dropped them) and four datasets (an episode's steps are the length of its actions);
    that per-group work is the floor of Minari's one-group-per-episode layout. Float64
    observations become float32 (what learners read), float64 rewards float32, both
    converted by libhdf5 as before. The index arrays are then built without a loop.

    Returns None where the file holds what this pass does not read (dictionary
    observations, missing fields, counts that disagree with metadata.json); callers
    then read episode by episode.
    """
    import h5py
    from h5py import h5d, h5g, h5s, h5t

    from uges_cli.data.minari_read import AttributeReader, info_labels, open_h5

    n, rows = int(total_steps), int(total_steps) + int(n_episodes)
    fields = (b"observations", b"actions", b"rewards", b"terminations")
    with open_h5(h5_path) as f:
        first = f.get("episode_0")
        if not isinstance(first, h5py.Group) or any(not isinstance(first.get(k.decode()), h5py.Dataset) for k in fields):
            return None
        obs0, act0 = first["observations"], first["actions"]
        if obs0.ndim < 1 or act0.ndim < 1 or obs0.dtype.kind not in "biuf" or act0.dtype.kind not in "biuf":
            return None
        obs_dtype = np.dtype(np.float32) if obs0.dtype == np.float64 else obs0.dtype
        observations = np.empty((rows, *obs0.shape[1:]), dtype=obs_dtype)
        actions = np.empty((n, *act0.shape[1:]), dtype=act0.dtype)
        rewards = np.empty(n, dtype=np.float32)
        terminations = np.empty(n, dtype=first["terminations"].dtype)
        mtypes = [h5t.py_create(a.dtype) for a in (observations, actions, rewards, terminations)]
        lengths = np.empty(n_episodes, dtype=np.int64)
        sources: list[str] = []
        roles: list = []
        attrs = AttributeReader()
        row = t = 0
        for i in range(n_episodes):
            gid = h5g.open(f.id, f"episode_{i}".encode())
            source = attrs.get(gid, b"source")
            if source is None:  # no uges attributes (minari combine): the labels kept in its infos
                labels = info_labels(gid)
                sources.append(labels.get("source", default_source))
                roles.append(labels.get("role"))
            else:
                sources.append(str(source))
                roles.append(attrs.get(gid, b"role"))
            datasets = [h5d.open(gid, key) for key in fields]
            T = datasets[1].shape[0] if datasets[1].shape else -1  # steps: the length of actions
            if T < 0 or row + T + 1 > rows or t + T > n:
                return None
            lengths[i] = T
            dests = (observations[row : row + T + 1], actions[t : t + T], rewards[t : t + T], terminations[t : t + T])
            for ds, dest, mtype in zip(datasets, dests, mtypes):
                if ds.shape != dest.shape:
                    return None
                if dest.size:
                    ds.read(h5s.ALL, h5s.ALL, dest, mtype=mtype)
            row += T + 1
            t += T
    if row != rows or t != n:
        return None
    return FlatDataset(_assemble(observations, actions, rewards, terminations.astype(np.float32), lengths, sources),
                       lengths, sources, roles)


def _assemble(observations, actions, rewards, terminated, lengths: np.ndarray, sources: list[str]) -> Transitions:
    """The index arrays of :class:`Transitions` around arrays read in episode order, vectorised."""
    n_eps, n = len(lengths), len(actions)
    starts = np.cumsum(lengths) - lengths  # first transition of each episode
    episode = np.repeat(np.arange(n_eps, dtype=np.int32), lengths)
    # each episode's observation rows are shifted by one per earlier episode (its extra T+1-th row)
    obs_index = np.arange(n, dtype=np.int64) + episode
    source_names = list(dict.fromkeys(sources))
    code = {name: k for k, name in enumerate(source_names)}
    source = np.repeat(np.array([code[s] for s in sources], dtype=np.int16), lengths)
    # The flag ``flatten`` sets: the last step of an episode that did not terminate.
    truncated = np.zeros(n, dtype=np.float32)
    ends = (starts + lengths - 1)[lengths > 0]
    truncated[ends[terminated[ends] == 0]] = 1.0
    return Transitions(observations=observations, obs_index=obs_index, actions=actions, rewards=rewards,
                       terminated=terminated, truncated=truncated, episode=episode, source=source,
                       source_names=source_names)


def read_transitions(h5_path: Path, episode_meta: list[dict]) -> Transitions | None:
    """:class:`Transitions` read straight from a Minari ``main_data.hdf5`` (:func:`read_flat`), or None.

    Args:
        h5_path: the dataset's ``data/main_data.hdf5``.
        episode_meta: per-episode attributes in order (``DatasetReader.episode_metadata()``),
            whose ``total_steps`` the file must match and whose ``source`` labels are used.
    """
    if not episode_meta:
        raise ValueError("no episodes to flatten")
    try:
        lengths = np.array([int(m["total_steps"]) for m in episode_meta], dtype=np.int64)
    except (KeyError, TypeError, ValueError):
        return None
    flat = read_flat(h5_path, len(episode_meta), int(lengths.sum()), "unknown")
    if flat is None or not np.array_equal(flat.lengths, lengths):
        return None
    t = flat.transitions
    return _assemble(t.observations, t.actions, t.rewards, t.terminated, lengths,
                     [str(m.get("source", "unknown")) for m in episode_meta])


def first_nonfinite(t: Transitions, chunk: int = 1 << 16) -> tuple[int, str] | None:
    """``(episode, field)`` of the first episode whose observations, actions or rewards hold
    NaN or inf (in that order of fields within the episode), or None; scans in chunks of rows,
    so a large float dataset needs no second full-size array."""
    n_eps = int(t.episode[-1]) + 1 if len(t) else 0
    lengths = np.bincount(t.episode, minlength=n_eps)
    row_starts = np.cumsum(lengths + 1) - (lengths + 1)
    best: tuple[int, int] | None = None  # (episode, field order)
    for order, (name, arr, per_row) in enumerate((("observations", t.observations, True),
                                                  ("actions", t.actions, False),
                                                  ("rewards", t.rewards, False))):
        if not np.issubdtype(arr.dtype, np.floating):
            continue
        for start in range(0, len(arr), chunk):
            part = arr[start : start + chunk]
            bad = ~np.isfinite(part.reshape(len(part), -1)).all(axis=1)
            if bad.any():
                pos = start + int(np.argmax(bad))
                ep = int(np.searchsorted(row_starts, pos, side="right") - 1) if per_row else int(t.episode[pos])
                if best is None or (ep, order) < best:
                    best = (ep, order)
                break
    if best is None:
        return None
    return best[0], ("observations", "actions", "rewards")[best[1]]
