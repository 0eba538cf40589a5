"""Writing a Minari dataset: :func:`write_dataset`, streaming and atomic.

Datasets are written in Minari's HDF5 format through ``MinariStorage`` (the
storage layer under ``minari.create_dataset_from_buffers``), one chunk of
episodes at a time, so writing streams and never needs jax (Minari's
``DataCollector`` does). Images are stored lossless (``jpeg_encoding=False``):
Minari JPEG-encodes image spaces by default, which changes pixels.

Per-episode facts that uges needs later (the source label, the success flag,
the return) are HDF5 attributes of each ``episode_N`` group, which Minari
exposes as episode metadata. Minari's own tools (``minari combine``) drop those
attributes but keep the arrays and the per-step ``infos``, so every episode
also carries ``infos/is_success`` (T+1 entries, True at the last step of a
successful episode, as Gymnasium envs report it); :mod:`uges_cli.data.minari_read`
recovers a missing return from the rewards and a missing success flag from the infos.
Dataset-level facts go in ``metadata.json`` under the key ``uges``, beside
Minari's provenance fields (``requirements``, ``code_permalink``,
``author_email``, ``eval_env_spec``).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Any, Iterable

import gymnasium as gym
import h5py
import numpy as np

from uges_cli.data.dataset_facts import provenance, step_infos
from uges_cli.data.dataset_stats import DatasetStats
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_ids import minari_modules
from uges_cli.errors import UgesError
from uges_cli.fsutil import atomic_dir, hdf5_room, release_reserve, reserve_space

#: Version of the ``uges`` block in metadata.json; bump when its meaning changes.
METADATA_FORMAT = 1
#: Episodes handed to Minari per write call, and the bytes they may hold: bounds memory
#: while keeping HDF5 file opens and metadata rewrites few.
WRITE_CHUNK = 256
WRITE_CHUNK_BYTES = 32 * 2**20


class _ContentHash:
    """sha256 over the episodes' arrays and labels, independent of HDF5 layout and timestamps."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()

    def add(self, ep: Episode) -> None:
        for arr in (ep.observations, ep.actions, ep.rewards, ep.terminations, ep.truncations):
            a = np.ascontiguousarray(arr)
            self._h.update(f"{a.dtype.str}{a.shape}".encode())
            self._h.update(a.tobytes())
        # Undefined success hashes as its own label; True/False hash as they always have.
        self._h.update(f"{ep.source}|{'undefined' if ep.success is None else bool(ep.success)}".encode())

    def hexdigest(self) -> str:
        return "sha256:" + self._h.hexdigest()


def _check_episode(ep: Episode, observation_space: gym.Space, action_space: gym.Space) -> None:
    obs_shape = getattr(observation_space, "shape", None)
    if obs_shape is not None and tuple(ep.observations.shape[1:]) != tuple(obs_shape):
        raise UgesError(
            f"episode observations have shape {ep.observations.shape[1:]}, the dataset's space has {obs_shape}"
        )


def write_dataset(
    dest: Path,
    episodes: Iterable[Episode],
    *,
    observation_space: gym.Space,
    action_space: gym.Space,
    env_spec: gym.envs.registration.EnvSpec | None,
    algorithm_name: str,
    description: str,
    author: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    uges_metadata: dict[str, Any] | None = None,
    force: bool = False,
    dataset_id: str | None = None,
) -> tuple[str, DatasetStats]:
    """Write ``episodes`` as a Minari dataset at ``dest`` (its name is the dataset id).

    Streams: episodes are consumed lazily and written ``WRITE_CHUNK`` at a time.
    The dataset appears at ``dest`` only when complete; an existing ``dest``
    is an error unless ``force``.

    Args:
        dest: the dataset folder to create, e.g. ``RUN/datasets/scripted-v0``.
        episodes: the episodes, in order.
        observation_space, action_space: the env's spaces.
        env_spec: the spec the data was collected with (kwargs included), or None.
        algorithm_name: the policy that made the data (``scripted``, ``soa``...).
        description: one paragraph for people.
        author: who made it (for human data, the operator).
        ref_min_score, ref_max_score: reference returns for normalised scores.
        uges_metadata: extra facts stored under metadata.json's ``uges`` key.
        force: replace an existing dataset.
        dataset_id: the Minari id, for a namespaced one (``monolith/expert-v0``); default ``dest``'s name.

    Returns:
        The content hash and the counts of what was written.

    Raises:
        UgesError: ``dest`` exists without ``force``, no episodes, or shapes off.
    """
    _, MinariStorage, EpisodeBuffer = minari_modules()
    dest = Path(dest).absolute()  # MinariStorage mishandles relative paths
    dataset_id = dataset_id or dest.name
    stats = DatasetStats()
    digest = _ContentHash()
    with atomic_dir(dest, force=force, what="dataset") as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # minari warns about optional metadata we do set below
            storage = MinariStorage.new(
                tmp / "data",
                observation_space=observation_space,
                action_space=action_space,
                env_spec=env_spec,
                jpeg_encoding=False,
            )
        chunk: list[Episode] = []
        chunk_bytes = 0

        def flush() -> None:
            if not chunk:
                return
            first = stats.episodes - len(chunk)
            buffers = [
                EpisodeBuffer(
                    id=first + i,
                    seed=ep.seed,
                    observations=ep.observations,
                    actions=ep.actions,
                    rewards=np.asarray(ep.rewards, dtype=np.float64),
                    terminations=np.asarray(ep.terminations, dtype=bool),
                    truncations=np.asarray(ep.truncations, dtype=bool),
                    infos=step_infos(ep),
                )
                for i, ep in enumerate(chunk)
            ]
            # libhdf5 crashes the process at its next flush after a failed write (a full
            # disk): reserve the blocks first, so running out of room is a clean DiskError.
            data_file = tmp / "data" / "main_data.hdf5"
            raw = sum(ep.observations.nbytes + np.asarray(ep.actions).nbytes + 10 * ep.length for ep in chunk)
            reserve_space(data_file, hdf5_room(raw, len(chunk)), f"dataset {dataset_id}")
            storage.update_episodes(buffers)
            reserve_space(data_file, 2**20 + 4096 * len(chunk), f"dataset {dataset_id}")  # the attributes
            # Per-episode labels as HDF5 attributes: Minari reads them back as episode metadata.
            with h5py.File(data_file, "a") as f:
                for i, ep in enumerate(chunk):
                    attrs = f[f"episode_{first + i}"].attrs
                    attrs["source"] = ep.source
                    if ep.success is not None:  # absent: not defined (a dense task without a threshold)
                        attrs["success"] = bool(ep.success)
                    attrs["return"] = ep.episode_return
                    for k, v in ep.extra.items():
                        attrs[k] = v
            release_reserve(data_file)
            chunk.clear()

        for ep in episodes:
            _check_episode(ep, observation_space, action_space)
            stats.add(ep.source, ep.success, ep.length, ep.episode_return)
            digest.add(ep)
            chunk.append(ep)
            chunk_bytes += ep.observations.nbytes
            if len(chunk) >= WRITE_CHUNK or chunk_bytes >= WRITE_CHUNK_BYTES:
                flush()
                chunk_bytes = 0
        flush()
        if stats.episodes == 0:
            raise UgesError("no episodes to write")

        from minari import __version__ as minari_version

        meta: dict[str, Any] = {
            "dataset_id": dataset_id,
            "algorithm_name": algorithm_name,
            "description": description,
            "minari_version": minari_version,
            "uges": {
                "format": METADATA_FORMAT,
                "content_hash": digest.hexdigest(),
                "stats": stats.to_dict(),
                **(uges_metadata or {}),
            },
        }
        meta.update(provenance(env_spec))
        if author:
            meta["author"] = {author}
        if ref_max_score is not None and ref_min_score is not None:
            meta["ref_min_score"] = float(ref_min_score)
            meta["ref_max_score"] = float(ref_max_score)
        storage.update_metadata(meta)
    return digest.hexdigest(), stats
