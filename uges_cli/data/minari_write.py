"""Writing a Minari dataset: :func:`write_dataset`, streaming and atomic.

Datasets are created through ``MinariStorage`` (the storage layer under
``minari.create_dataset_from_buffers``) and their episodes written in Minari's
HDF5 layout by :class:`_DirectWriter` (Minari's own ``update_episodes`` for
what that does not handle), one chunk of episodes at a time, so writing
streams and never needs jax (Minari's ``DataCollector`` does). Images are
stored lossless (``jpeg_encoding=False``): Minari JPEG-encodes image spaces by
default, which changes pixels.

Per-episode facts that uges needs later (the source label, a mix's role, the
operator, the success flag, the return) are HDF5 attributes of each
``episode_N`` group, which Minari exposes as episode metadata. Minari's own
tools (``minari combine``) drop those attributes but keep the arrays and the
per-step ``infos``, so every episode also carries ``infos/is_success`` (T+1
entries, True at the last step of a successful episode, as Gymnasium envs
report it) and its labels as ``infos/uges_source``, ``uges_role`` and
``uges_operator`` (:data:`~uges_cli.data.dataset_facts.LABEL_INFO_KEYS`);
:mod:`uges_cli.data.minari_read` recovers a missing return from the rewards and
missing labels and success flag from the infos.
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
from uges_cli.storage.atomic import atomic_dir
from uges_cli.storage.space import hdf5_room, release_reserve, reserve_space

#: Version of the ``uges`` block in metadata.json; bump when its meaning changes.
METADATA_FORMAT = 1
#: Episodes handed to Minari per write call, and the bytes they may hold: bounds memory
#: while keeping HDF5 file opens and metadata rewrites few.
WRITE_CHUNK = 256
WRITE_CHUNK_BYTES = 32 * 2**20
#: Largest episode array stored as a single HDF5 chunk (larger ones get h5py's guessed chunks).
WHOLE_CHUNK_BYTES = 2**20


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


def _fast_writable(ep: Episode) -> bool:
    """Whether :class:`_DirectWriter` writes ``ep`` (numeric arrays and the labels' bytes, at least
    one step); else Minari does."""
    arrays = [ep.observations, ep.actions, *step_infos(ep).values()]
    return ep.length > 0 and all(isinstance(a, np.ndarray) and a.dtype.kind in "biufS" for a in arrays)


def _buffers(EpisodeBuffer, first: int, chunk: list[Episode]) -> list:
    """Minari's ``EpisodeBuffer``s of a chunk, for its own writer."""
    return [
        EpisodeBuffer(id=first + i, seed=ep.seed, observations=ep.observations, actions=ep.actions,
                      rewards=np.asarray(ep.rewards, dtype=np.float64),
                      terminations=np.asarray(ep.terminations, dtype=bool),
                      truncations=np.asarray(ep.truncations, dtype=bool), infos=step_infos(ep))
        for i, ep in enumerate(chunk)
    ]


class _DirectWriter:
    """Minari's HDF5 layout written with h5py's low-level calls, object for object.

    ``HDF5Storage.update_episodes`` spends most of its time in Python around libhdf5:
    ``len(file)`` before every episode (quadratic in the episodes written), and per
    dataset h5py's property-list, chunk-shape and type set-up. This writer makes the
    same libhdf5 calls in the same order (groups, then the ``id``/``seed``/``total_steps``
    attributes, then the datasets, chunked with an unlimited first axis, then ``infos``;
    the labels in a second open, as before), so the file holds the same objects, arrays
    and attributes. Only the chunks of arrays over about 12 KiB differ (one chunk per
    array, see ``WHOLE_CHUNK_BYTES``); state data, where every array is smaller, comes
    out the same byte for byte up to some thousand episodes. (Beyond that libhdf5 places
    a few blocks of the root group's link heap elsewhere: Minari's ``len(file)`` before
    every episode reads the whole link index into the metadata cache, which changes when
    blocks are flushed.) Property lists, types and dataspaces are made once per shape.
    """

    def __init__(self) -> None:
        # h5py's own chunk guess, so chunks match create_dataset's
        from h5py._hl import filters

        self._filters = filters
        self._dcpl: dict[tuple, tuple] = {}
        self._types: dict[tuple, tuple] = {}
        self._scalar = h5py.h5s.create_simple(())
        self._group_lcpl = h5py.h5p.create(h5py.h5p.LINK_CREATE)
        self._group_lcpl.set_create_intermediate_group(True)
        self._group_lcpl.set_char_encoding(h5py.h5t.CSET_ASCII)
        self._gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
        self._gcpl.set_obj_track_times(False)

    def write_arrays(self, data_file: Path, first: int, chunk: list[Episode]) -> None:
        """Episode groups ``first...`` with their arrays and Minari's attributes (what ``update_episodes`` writes)."""
        with h5py.File(data_file, "a", track_order=True) as f:
            for i, ep in enumerate(chunk):
                gid = h5py.h5g.create(f.id, f"episode_{first + i}".encode(), lcpl=self._group_lcpl, gcpl=self._gcpl)
                self._attr(gid, b"id", first + i)
                if ep.seed is not None:
                    self._attr(gid, b"seed", ep.seed)
                self._attr(gid, b"total_steps", ep.length)
                for key, data in (("observations", ep.observations), ("actions", ep.actions),
                                  ("rewards", np.asarray(ep.rewards, dtype=np.float64)),
                                  ("terminations", np.asarray(ep.terminations, dtype=bool)),
                                  ("truncations", np.asarray(ep.truncations, dtype=bool))):
                    self._dataset(gid, key, data)
                infos = h5py.h5g.create(gid, b"infos", lcpl=self._group_lcpl, gcpl=self._gcpl)
                for key, data in step_infos(ep).items():
                    self._dataset(infos, key, data)

    def write_labels(self, data_file: Path, first: int, chunk: list[Episode]) -> None:
        """uges' per-episode attributes: ``source``, ``success`` (where defined), ``return``, the extras."""
        with h5py.File(data_file, "a") as f:
            for i, ep in enumerate(chunk):
                gid = h5py.h5g.open(f.id, f"episode_{first + i}".encode())
                labels = [("source", ep.source), *([] if ep.success is None else [("success", bool(ep.success))]),
                          ("return", ep.episode_return), *ep.extra.items()]
                written = {"id", "seed", "total_steps"}
                for k, v in labels:  # an extra may repeat an attribute: replaced, as h5py does
                    self._attr(gid, k.encode(), v, replace=k in written)
                    written.add(k)

    def _attr(self, gid, name: bytes, value: Any, replace: bool = False) -> None:
        from h5py._hl.base import array_for_new_object

        data = array_for_new_object(value)
        if data.shape != ():  # not one of uges' scalar labels: h5py's own path
            h5py.AttributeManager(h5py.Group(gid))[name.decode()] = value
            return
        key = (data.dtype, str(data.dtype.metadata))  # h5py tags vlen strings in the metadata
        types = self._types.get(key)
        if types is None:
            types = self._types[key] = (h5py.h5t.py_create(data.dtype, logical=True),
                                               h5py.h5t.py_create(data.dtype))
        if replace and h5py.h5a.exists(gid, name):
            h5py.h5a.delete(gid, name)
        attr = h5py.h5a.create(gid, name, types[0], self._scalar)
        attr.write(data, mtype=types[1])
        attr.close()

    def _dataset(self, gid, key: str, data: np.ndarray) -> None:
        data = np.ascontiguousarray(data)
        made = self._dcpl.get((data.shape, data.dtype))
        if made is None:
            maxshape = (None, *data.shape[1:])
            # One chunk per episode array up to WHOLE_CHUNK_BYTES: h5py's guess (what Minari
            # asks for) cuts an episode of 48x48 frames into 16 tiles of 12x24x24, and a
            # reader then pays libhdf5's per-chunk cost sixteen times. Arrays under about
            # 12 KiB (state vectors, actions, rewards, flags) are one chunk either way.
            chunks = data.shape if data.nbytes <= WHOLE_CHUNK_BYTES else True
            dcpl = self._filters.fill_dcpl(h5py.h5p.create(h5py.h5p.DATASET_CREATE), data.shape, data.dtype, chunks,
                                           None, None, None, None, maxshape, None, None)
            dcpl.set_obj_track_times(False)
            dcpl.set_attr_creation_order(0)
            space = h5py.h5s.create_simple(data.shape, (h5py.h5s.UNLIMITED, *data.shape[1:]))
            made = self._dcpl[(data.shape, data.dtype)] = (dcpl, space, h5py.h5t.py_create(data.dtype, logical=1))
        dcpl, space, tid = made
        h5py.h5d.create(gid, key.encode(), tid, space, dcpl=dcpl).write(h5py.h5s.ALL, h5py.h5s.ALL, data)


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
        h5 = _DirectWriter()

        def flush() -> None:
            if not chunk:
                return
            first = stats.episodes - len(chunk)
            # libhdf5 crashes the process at its next flush after a failed write (a full
            # disk): reserve the blocks first, so running out of room is a clean DiskError.
            data_file = tmp / "data" / "main_data.hdf5"
            raw = sum(ep.observations.nbytes + np.asarray(ep.actions).nbytes + 10 * ep.length for ep in chunk)
            reserve_space(data_file, hdf5_room(raw, len(chunk)), f"dataset {dataset_id}")
            if all(_fast_writable(ep) for ep in chunk):
                h5.write_arrays(data_file, first, chunk)
                storage.update_metadata({"total_steps": storage.total_steps + sum(ep.length for ep in chunk),
                                         "total_episodes": first + len(chunk), "dataset_size": storage.get_size()})
            else:  # what the direct writer does not handle: Minari's own writer
                storage.update_episodes(_buffers(EpisodeBuffer, first, chunk))
            reserve_space(data_file, 2**20 + 4096 * len(chunk), f"dataset {dataset_id}")  # the attributes
            # Per-episode labels as HDF5 attributes: Minari reads them back as episode metadata.
            h5.write_labels(data_file, first, chunk)
            release_reserve(data_file)
            chunk.clear()

        for ep in episodes:
            _check_episode(ep, observation_space, action_space)
            stats.add(ep.source, ep.success, ep.length, ep.episode_return, (ep.extra or {}).get("operator"))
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
