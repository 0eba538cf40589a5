"""Every Minari call in uges lives here.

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
successful episode, as Gymnasium envs report it), and a reader recovers a
missing return from the rewards and a missing success flag from the infos.
Dataset-level facts go in ``metadata.json`` under the key ``uges``, beside
Minari's provenance fields (``requirements``, ``code_permalink``,
``author_email``, ``eval_env_spec``).

Reading also takes Minari's arrow format (``data_format: arrow``), with the
``[arrow]`` extra (pyarrow); uges writes HDF5.

A dataset folder is what Minari calls the dataset's main directory: it holds
``data/metadata.json`` and ``data/main_data.hdf5``. Its name is the dataset id
(``scripted-v0``), so a run's ``datasets/`` folder is a valid
``MINARI_DATASETS_PATH`` for ``minari list local`` and ``minari show``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import gymnasium as gym
import h5py
import numpy as np

from uges_cli.data.dataset_facts import SUCCESS_INFO_KEYS, fill_derived, provenance, step_infos, stored_infos
from uges_cli.data.episodes import Episode, InvalidEpisode
from uges_cli.errors import UgesError
from uges_cli.fsutil import atomic_dir, hdf5_room, release_reserve, reserve_space

#: Version of the ``uges`` block in metadata.json; bump when its meaning changes.
METADATA_FORMAT = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][-\w]*$")
_VERSION_RE = re.compile(r"-v(\d+)$")
#: What reading a damaged or foreign dataset raises (h5py: OSError; JSON, spaces and
#: Minari's checks: ValueError, KeyError, TypeError). Anything else is a bug and surfaces.
_READ_ERRORS = (OSError, ValueError, KeyError, TypeError)
#: Episodes handed to Minari per write call, and the bytes they may hold: bounds memory
#: while keeping HDF5 file opens and metadata rewrites few.
WRITE_CHUNK = 256
WRITE_CHUNK_BYTES = 32 * 2**20


def _minari():
    # Imported lazily: minari pulls in a lot and most commands (e.g. --help) don't need it.
    import minari  # noqa: F401
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    return minari, MinariStorage, EpisodeBuffer


def dataset_id_for(name: str) -> str:
    """The Minari id for a dataset name: ``scripted`` -> ``scripted-v0``; ``mix-v2`` stays.

    A Minari namespace may precede the name (``monolith/expert`` -> ``monolith/expert-v0``,
    stored at ``datasets/monolith/expert-v0``); each ``/``-separated part is checked.

    Raises:
        UgesError: the name has characters Minari ids do not allow.
    """
    if not all(_NAME_RE.match(part) for part in name.split("/")):
        raise UgesError(
            f"invalid dataset name {name!r}: use letters, digits, '-' and '_' (starting with a letter or digit), "
            f"optionally after a namespace, as in 'namespace/name'"
        )
    return name if _VERSION_RE.search(name) else f"{name}-v0"


def base_name(dataset_id: str) -> str:
    """The name without its version: ``scripted-v0`` -> ``scripted``."""
    return _VERSION_RE.sub("", dataset_id)


def version_of(dataset_id: str) -> int:
    """The version number of a dataset id (0 when it has none)."""
    m = _VERSION_RE.search(dataset_id)
    return int(m.group(1)) if m else 0


def is_dataset_dir(path: Path) -> bool:
    """Whether ``path`` is a Minari dataset main directory (holds data/metadata.json)."""
    return (Path(path) / "data" / "metadata.json").is_file()


# --------------------------------------------------------------------------- writing


@dataclass
class SourceCount:
    """How much one source label contributes to a dataset."""

    episodes: int = 0
    successful: int = 0
    steps: int = 0


@dataclass
class DatasetStats:
    """Counts over a dataset's episodes, kept while writing and recomputed when reading."""

    episodes: int = 0
    steps: int = 0
    successful: int = 0
    returns_sum: float = 0.0
    sources: dict[str, SourceCount] = field(default_factory=dict)
    #: Episodes whose success is not defined (no label, no ``is_success`` info): counted as
    #: not successful. In :meth:`to_dict` (what is written into metadata.json) only when nonzero.
    success_undefined: int = 0

    def add(self, source: str, success: bool | None, steps: int, episode_return: float) -> None:
        """Count one episode (``success`` None: not defined, counted in :attr:`success_undefined`)."""
        self.success_undefined += int(success is None)
        self.episodes += 1
        self.steps += steps
        self.successful += int(bool(success))
        self.returns_sum += episode_return
        s = self.sources.setdefault(source, SourceCount())
        s.episodes += 1
        s.successful += int(bool(success))
        s.steps += steps

    @property
    def success_rate(self) -> float:
        return self.successful / self.episodes if self.episodes else 0.0

    @property
    def success_defined(self) -> bool:
        """False when no episode has a defined success (a dense task without a threshold)."""
        return self.success_undefined < self.episodes

    @property
    def success_text(self) -> str:
        """The success rate as printed: a percentage, or why there is none."""
        if self.success_defined:
            return f"{self.success_rate:.1%}"
        return "not defined (dense task; set --success-return)"

    @property
    def mean_return(self) -> float:
        return self.returns_sum / self.episodes if self.episodes else 0.0

    @property
    def mean_length(self) -> float:
        return self.steps / self.episodes if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "steps": self.steps,
            "successful": self.successful,
            "success_rate": self.success_rate if self.success_defined else None,
            "mean_return": self.mean_return,
            "sources": {k: vars(v) for k, v in sorted(self.sources.items())},
            **({"success_undefined": self.success_undefined} if self.success_undefined else {}),
        }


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
    _, MinariStorage, EpisodeBuffer = _minari()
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


# --------------------------------------------------------------------------- reading


class DatasetReader:
    """Read access to one Minari dataset folder, with friendly errors.

    Use :func:`open_dataset` to make one.
    """

    def __init__(self, path: Path):
        minari, MinariStorage, _ = _minari()
        self.path = Path(path)
        try:
            path = self.path.absolute()  # MinariStorage mishandles relative paths
            self.metadata: dict[str, Any] = MinariStorage.read_raw_metadata(path / "data")
            self.data_format = str(self.metadata.get("data_format", "hdf5"))
            if self.data_format == "arrow" and importlib.util.find_spec("pyarrow") is None:
                raise UgesError(f"{self.path} is an arrow-format Minari dataset; reading it needs pyarrow: "
                                "pip install 'uges[arrow]'")
            if self.data_format not in ("hdf5", "arrow"):
                raise UgesError(f"{self.path}: Minari data format {self.data_format!r} is not supported "
                                "(uges reads hdf5 and arrow)")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._storage = MinariStorage.read(path / "data")
            if self.data_format == "hdf5":
                with h5py.File(self._storage.data_path / "main_data.hdf5", "r"):
                    pass
        except UgesError:
            raise
        except _READ_ERRORS as exc:  # corrupt JSON, truncated HDF5, unknown space...
            raise UgesError(f"{self.path} is not a readable Minari dataset ({_short(exc)})") from None

    @property
    def dataset_id(self) -> str:
        return str(self.metadata.get("dataset_id", self.path.name))

    @property
    def observation_space(self) -> gym.Space:
        return self._storage.observation_space

    @property
    def action_space(self) -> gym.Space:
        return self._storage.action_space

    @property
    def env_spec(self) -> gym.envs.registration.EnvSpec | None:
        spec = self._storage.metadata.get("env_spec")
        if isinstance(spec, str):  # stored as JSON
            spec = gym.envs.registration.EnvSpec.from_json(spec)
        return spec

    @property
    def env_id(self) -> str | None:
        spec = self.env_spec
        return spec.id if spec is not None else None

    @property
    def total_episodes(self) -> int:
        return int(self._storage.total_episodes)

    @property
    def total_steps(self) -> int:
        return int(self._storage.total_steps)

    @property
    def uges(self) -> dict[str, Any]:
        """The ``uges`` block of metadata.json (empty for datasets made elsewhere)."""
        return dict(self.metadata.get("uges", {}))

    @property
    def content_hash(self) -> str:
        return str(self.uges.get("content_hash", ""))

    def episode_metadata(self) -> list[dict[str, Any]]:
        """Per-episode attributes (``source``, ``success``, ``return``, ``total_steps``, ``seed``...).

        What a dataset does not carry as attributes (one that went through Minari's own
        tools, e.g. ``minari combine``, keeps only ``id`` and ``total_steps``) is
        recovered from the episode's arrays: ``return`` is the sum of its rewards, and
        ``success`` is ``is_success`` (or ``success``) of its last step's infos. Where
        neither exists, ``success`` stays absent: not defined for that episode.
        """
        try:
            if self.data_format == "hdf5":
                return self._hdf5_episode_metadata()
            metas = [{k: _plain(v) for k, v in m.items()}
                     for m in self._storage.get_episode_metadata(range(self.total_episodes))]
            missing = [i for i, m in enumerate(metas) if "return" not in m or "success" not in m]
            for start in range(0, len(missing), 64):  # arrow: whole episodes are the unit of reading
                part = missing[start : start + 64]
                for i, ep in zip(part, self._storage.get_episodes(part)):
                    fill_derived(metas[i], np.asarray(ep["rewards"]), ep.get("infos") or {})
            return metas
        except _READ_ERRORS as exc:
            raise UgesError(f"{self.path}: cannot read episode metadata ({_short(exc)})") from None

    def _hdf5_episode_metadata(self) -> list[dict[str, Any]]:
        with h5py.File(self._storage.data_path / "main_data.hdf5", "r") as f:
            out = []
            for i in range(self.total_episodes):
                group = f[f"episode_{i}"]
                attrs = {k: _plain(v) for k, v in group.attrs.items()}
                if "return" not in attrs or "success" not in attrs:  # read only the arrays needed
                    infos = group.get("infos")
                    flags = {k: infos[k][()] for k in SUCCESS_INFO_KEYS
                             if isinstance(infos, h5py.Group) and isinstance(infos.get(k), h5py.Dataset)}
                    fill_derived(attrs, group["rewards"][()], flags)
                out.append(attrs)
            return out

    def stats(self) -> DatasetStats:
        """Counts recomputed from the episodes' attributes (source defaults to the algorithm name)."""
        default_source = str(self.metadata.get("algorithm_name", "unknown"))
        stats = DatasetStats()
        for m in self.episode_metadata():
            stats.add(
                str(m.get("source", default_source)),
                bool(m["success"]) if "success" in m else None,
                int(m.get("total_steps", 0)),
                float(m.get("return", 0.0)),
            )
        return stats

    def iter_episodes(self, indices: Sequence[int] | None = None, chunk: int = 64) -> Iterator[Episode]:
        """Yield episodes one at a time, reading ``chunk`` episodes per HDF5 open.

        Memory is bounded by one chunk, whatever the dataset's size.
        """
        idx = list(range(self.total_episodes)) if indices is None else [int(i) for i in indices]
        metas = self.episode_metadata()
        default_source = str(self.metadata.get("algorithm_name", "unknown"))
        for start in range(0, len(idx), chunk):
            part = idx[start : start + chunk]
            try:
                raw = list(self._storage.get_episodes(part))
            except _READ_ERRORS as exc:
                raise UgesError(f"{self.path}: cannot read episodes ({_short(exc)})") from None
            for i, ep in zip(part, raw):
                m = metas[i]
                extra = {
                    k: v
                    for k, v in m.items()
                    if k not in {"id", "seed", "total_steps", "source", "success", "return"}
                }
                try:
                    episode = Episode(
                        observations=np.asarray(ep["observations"]),
                        actions=np.asarray(ep["actions"]),
                        rewards=np.asarray(ep["rewards"]),
                        terminations=np.asarray(ep["terminations"], dtype=bool),
                        truncations=np.asarray(ep["truncations"], dtype=bool),
                        source=str(m.get("source", default_source)),
                        success=bool(m["success"]) if "success" in m else None,
                        seed=int(m["seed"]) if m.get("seed") is not None else None,
                        extra=extra,
                        infos=stored_infos(ep.get("infos"), len(ep["actions"])),
                    )
                except InvalidEpisode as exc:  # e.g. as many observations as actions
                    raise UgesError(f"dataset {self.dataset_id}: episode {i} {exc.problem}") from None
                yield episode

    def load_with_minari(self):
        """The dataset as a ``minari.MinariDataset`` (for users who want Minari's own API)."""
        minari, _, _ = _minari()
        return minari.MinariDataset(self.path / "data")


def open_dataset(path: Path) -> DatasetReader:
    """Open the dataset folder at ``path`` (the folder holding ``data/``, or ``data/`` itself).

    Raises:
        UgesError: nothing there, or not a readable Minari dataset.
    """
    path = Path(path)
    if path.name == "data" and (path / "metadata.json").is_file():
        path = path.parent
    if not path.exists():
        raise UgesError(f"no dataset at {path}")
    if not is_dataset_dir(path):
        raise UgesError(f"{path} is not a Minari dataset (no data/metadata.json)")
    return DatasetReader(path)


def _plain(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _short(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {msg[0]}" if msg else type(exc).__name__


def read_raw_metadata(path: Path) -> dict[str, Any]:
    """metadata.json of a dataset folder; an empty dict when the dataset is gone.

    Raises:
        UgesError: the file exists but is not readable JSON.
    """
    meta = Path(path) / "data" / "metadata.json"
    if not meta.is_file():
        return {}
    try:
        return json.loads(meta.read_text())
    except (OSError, ValueError) as exc:  # ValueError covers JSON and UTF-8 decoding errors
        raise UgesError(f"{meta} is not readable JSON ({_short(exc)})") from None


# --------------------------------------------------------------------------- lookups for imports


def minari_local_path(dataset_id: str | None = None) -> Path | None:
    """Where Minari keeps ``dataset_id`` locally (the root without an id); None for a malformed id."""
    from minari.dataset.minari_dataset import parse_dataset_id

    if dataset_id is not None:
        try:
            parse_dataset_id(dataset_id)
        except (ValueError, TypeError):  # TypeError: Minari's answer to an id without -vN
            return None
    # MINARI_DATASETS_PATH, else ~/.minari/datasets, as Minari's get_dataset_path
    # computes it, but without creating the root: a lookup must write nothing.
    import os

    root = os.environ.get("MINARI_DATASETS_PATH") or os.path.join(os.path.expanduser("~"), ".minari", "datasets")
    return Path(root) / (dataset_id or "")


def find_in_minari_root(ref: str) -> Path | None:
    """The dataset ``ref`` names in Minari's local root (``MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``): an id (``mujoco/halfcheetah/medium-v0``), or a name without
    its version (the highest ``-vN``); None when there is none."""
    root = minari_local_path()
    if root is None or not root.is_dir() or not ref or ref.startswith(("/", ".")) or ".." in ref.split("/"):
        return None
    direct = root / ref
    if is_dataset_dir(direct):
        return direct
    parent, name = direct.parent, direct.name
    if parent.is_dir() and not _VERSION_RE.search(name):
        versions = [q for q in parent.glob(f"{name}-v*") if base_name(q.name) == name and is_dataset_dir(q)]
        if versions:
            return max(versions, key=lambda q: version_of(q.name))
    return None


def episodes_with_infos(reader: "DatasetReader") -> Iterator[Any]:
    """Minari's own ``EpisodeData`` (with ``infos``), lazily, one HDF5 open for the whole pass."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return iter(reader.load_with_minari().iterate_episodes())
    except _READ_ERRORS as exc:
        raise UgesError(f"{reader.path}: Minari cannot open it ({_short(exc)})") from None
