"""Reading a Minari dataset: :func:`open_dataset` and :class:`DatasetReader`, with one-line errors.

Reads what :mod:`uges_cli.data.minari_write` writes, and datasets made elsewhere:
what a dataset does not carry as episode attributes (after ``minari combine``,
say) is recovered from its arrays and per-step infos (the return, the success
flag, and the labels uges writes there too). Minari's arrow format
(``data_format: arrow``) is read too, with the ``[arrow]`` extra (pyarrow).
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path
from typing import Any, Iterator, Sequence

import gymnasium as gym
import h5py
import numpy as np

from uges_cli.data.dataset_facts import (
    LABEL_INFO_KEYS,
    SUCCESS_INFO_KEYS,
    fill_derived,
    fill_labels,
    stored_infos,
)
from uges_cli.data.dataset_stats import DatasetStats
from uges_cli.data.episodes import Episode, InvalidEpisode
from uges_cli.data.minari_ids import is_dataset_dir, minari_modules
from uges_cli.errors import UgesError
from uges_cli.storage.textfiles import check_fields, read_json_object

#: What reading a damaged or foreign dataset raises (h5py: OSError; JSON, spaces and
#: Minari's checks: ValueError, KeyError, TypeError). Anything else is a bug and surfaces.
_READ_ERRORS = (OSError, ValueError, KeyError, TypeError)


class DatasetReader:
    """Read access to one Minari dataset folder, with friendly errors.

    Use :func:`open_dataset` to make one.
    """

    def __init__(self, path: Path):
        minari, MinariStorage, _ = minari_modules()
        self.path = Path(path)
        self._metadata_cache: list[dict[str, Any]] | None = None
        try:
            path = self.path.absolute()  # MinariStorage mishandles relative paths
            try:  # its encoding and types, before Minari reads it
                read_metadata_file(path / "data" / "metadata.json")
            except UgesError as exc:
                raise UgesError(f"{self.path} is not a readable Minari dataset: {exc}") from None
            self.metadata: dict[str, Any] = MinariStorage.read_raw_metadata(path / "data")
            self.data_format = str(self.metadata.get("data_format", "hdf5"))
            if self.data_format == "arrow" and importlib.util.find_spec("pyarrow") is None:
                raise UgesError(f"{self.path} is an arrow-format Minari dataset; reading it needs pyarrow: "
                                "pip install 'uges[arrow]'")
            if self.data_format not in ("hdf5", "arrow"):
                raise UgesError(f"{self.path}: Minari data format {self.data_format!r} is not supported "
                                "(uges reads hdf5 and arrow)")
            if self.data_format == "hdf5":
                check_hdf5_file(path / "data" / "main_data.hdf5", self.path)  # named in the error, before Minari opens it
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._storage = MinariStorage.read(path / "data")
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

    @property
    def combined_from(self) -> list[str]:
        """The ids ``minari combine`` made this dataset from (Minari's ``combined_datasets``); else empty."""
        ids = self.metadata.get("combined_datasets")
        return [str(i) for i in ids] if isinstance(ids, list) else []

    def lost_labels_hint(self) -> str | None:
        """One line on how to relabel a dataset that ``minari combine`` made from datasets
        without uges' labels in their infos (an older uges's, or others'); None where no
        episode lost them."""
        if not self.combined_from:
            return None
        lost = sum("source" not in m for m in self.episode_metadata())
        if not lost:
            return None
        return (f"{lost} of {self.total_episodes} episodes have no source or role: `minari combine` made "
                f"{self.dataset_id} from {', '.join(self.combined_from)}, whose episodes carry no uges labels "
                f"in their infos (an older uges wrote them, or another tool); make those again with this uges (`uges mix` for a mix, `uges collect --import ID "
                f"--label soa|human` otherwise) and combine them again")

    def episode_metadata(self) -> list[dict[str, Any]]:
        """Per-episode attributes (``source``, ``success``, ``return``, ``total_steps``, ``seed``...).

        What a dataset does not carry as attributes (one that went through Minari's own
        tools, e.g. ``minari combine``, keeps only ``id`` and ``total_steps``) is
        recovered from the episode's arrays: ``return`` is the sum of its rewards,
        ``success`` is ``is_success`` (or ``success``) of its last step's infos, and
        ``source``, ``role`` and ``operator`` are the ``uges_*`` infos uges writes
        beside them. Where neither exists, ``success`` stays absent: not defined for
        that episode.
        """
        try:
            if self.data_format == "hdf5":
                return self._hdf5_episode_metadata()
            metas = [{k: _plain(v) for k, v in m.items()}
                     for m in self._storage.get_episode_metadata(range(self.total_episodes))]
            missing = [i for i, m in enumerate(metas) if "return" not in m or "success" not in m or "source" not in m]
            for start in range(0, len(missing), 64):  # arrow: whole episodes are the unit of reading
                part = missing[start : start + 64]
                for i, ep in zip(part, self._storage.get_episodes(part)):
                    fill_derived(metas[i], np.asarray(ep["rewards"]), ep.get("infos") or {})
            return metas
        except _READ_ERRORS as exc:
            raise UgesError(f"{self.path}: cannot read episode metadata ({_short(exc)})") from None

    def _hdf5_episode_metadata(self) -> list[dict[str, Any]]:
        if self._metadata_cache is not None:  # one pass per reader: mix asks twice
            return [dict(m) for m in self._metadata_cache]
        with open_h5(self._storage.data_path / "main_data.hdf5") as f:
            out = []
            attrs_of = AttributeReader()
            for i in range(self.total_episodes):
                gid = h5py.h5g.open(f.id, f"episode_{i}".encode())
                attrs = attrs_of.all(gid)
                # uges writes a source attribute on every episode: without one, the episode
                # went through Minari's own tools and its labels are in its infos.
                if "return" not in attrs or "success" not in attrs or "source" not in attrs:
                    group = h5py.Group(gid)  # read only the arrays needed
                    infos = group.get("infos")
                    wanted = (*SUCCESS_INFO_KEYS, *LABEL_INFO_KEYS.values())
                    flags = {k: infos[k][()] for k in wanted
                             if isinstance(infos, h5py.Group) and isinstance(infos.get(k), h5py.Dataset)}
                    fill_derived(attrs, group["rewards"][()], flags)
                out.append(attrs)
        self._metadata_cache = out
        return [dict(m) for m in out]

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
                str(m["operator"]) if m.get("operator") is not None else None,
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
                raw = self._read_raw(part)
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

    def _read_raw(self, indices: list[int]) -> list[dict[str, Any]]:
        """Episodes as Minari's ``get_episodes`` gives them; plain HDF5 arrays read directly."""
        from minari.dataset.minari_storage import is_image_space

        plain = (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)
        direct = self.data_format == "hdf5" and all(
            isinstance(space, plain) and not (self._storage.jpeg_encoding and is_image_space(space))
            for space in (self.observation_space, self.action_space))
        if not direct:  # JPEG frames, dict or tuple spaces, arrow: Minari decodes them
            return list(self._storage.get_episodes(indices))
        with open_h5(self._storage.data_path / "main_data.hdf5") as f:
            return [read_episode_arrays(h5py.h5g.open(f.id, f"episode_{i}".encode())) for i in indices]

    @property
    def main_data_file(self) -> Path | None:
        """The dataset's ``main_data.hdf5`` (None for other storage formats), for one-pass readers
        such as :func:`uges_cli.data.transitions.read_flat_of`."""
        if self.data_format != "hdf5":
            return None
        return Path(self._storage.data_path) / "main_data.hdf5"

    def load_with_minari(self):
        """The dataset as a ``minari.MinariDataset`` (for users who want Minari's own API)."""
        minari, _, _ = minari_modules()
        return minari.MinariDataset(self.path / "data")


#: Bytes libhdf5's metadata cache may hold while uges reads a file. Its default (32 MiB of
#: object headers, several times that in the process) grows with every episode group read
#: and would outweigh a state dataset's arrays; one pass in file order gains nothing from it.
READ_METADATA_CACHE = 2**18


def open_h5(path: Path) -> h5py.File:
    """``main_data.hdf5`` opened for reading, with the metadata cache held to ``READ_METADATA_CACHE``."""
    f = h5py.File(path, "r")
    config = f.id.get_mdc_config()
    config.set_initial_size = True
    config.initial_size = config.min_size = READ_METADATA_CACHE // 2
    config.max_size = READ_METADATA_CACHE
    f.id.set_mdc_config(config)
    return f


class AttributeReader:
    """Attributes of HDF5 objects through h5py's low-level calls, as ``_plain(obj.attrs[name])``.

    h5py's ``obj.attrs`` builds types and arrays anew for every attribute, which is most
    of the time of reading ten thousand episode groups; here each attribute name's
    file type is looked up once and checked (``H5Tequal``) on the next ones.
    """

    def __init__(self) -> None:
        self._types: dict[bytes, tuple] = {}  # name -> (file type, numpy dtype, memory type)

    def all(self, gid) -> dict[str, Any]:
        """Every attribute of the object ``gid``, in h5py's order (by name)."""
        out = {}
        for k in range(h5py.h5a.get_num_attrs(gid)):
            attr = h5py.h5a.open(gid, index=k)
            name = attr.name
            out[_name(name)] = self._value(gid, attr, name)
        return out

    def get(self, gid, name: bytes, default: Any = None) -> Any:
        """The attribute ``name`` of ``gid``, or ``default`` where it has none."""
        if not h5py.h5a.exists(gid, name):
            return default
        return self._value(gid, h5py.h5a.open(gid, name), name)

    def _value(self, gid, attr, name: bytes) -> Any:
        tid = attr.get_type()
        known = self._types.get(name)
        if known is None or not known[0].equal(tid):
            dtype = attr.dtype
            string = h5py.h5t.check_string_dtype(dtype)
            known = self._types[name] = (tid, dtype, h5py.h5t.py_create(dtype),
                                         string is not None and string.length is None)
        _, dtype, mtype, vlen_string = known
        if attr.shape != () or dtype.subdtype is not None or (dtype.kind not in "biufS" and not vlen_string):
            # arrays, empty ones, compounds, references, vlen sequences: h5py's own reading
            return _plain(h5py.AttributeManager(h5py.Group(gid))[_name(name)])
        arr = np.zeros((), dtype=dtype)
        attr.read(arr, mtype=mtype)
        value = arr[()]
        if vlen_string and isinstance(value, bytes):
            return value.decode("utf-8", "surrogateescape")  # as h5py decodes them
        return _plain(value)


def read_dataset(gid, name: bytes) -> Any:
    """``group[name][()]`` for a dataset of the group ``gid``, read with h5py's low-level calls."""
    dsid = h5py.h5d.open(gid, name)
    shape, dtype = dsid.shape, dsid.dtype
    if not shape or dtype.kind not in "biuf":  # scalars, strings, compounds: h5py's own reading
        return h5py.Dataset(dsid)[()]
    if dtype.isnative:
        dtype = dtype.newbyteorder("=")  # h5py's low-level dtype says "<": the same type, spelt as h5py's Dataset does
    out = np.empty(shape, dtype=dtype)
    if out.size:
        dsid.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


def _read_infos(gid) -> dict[str, Any]:
    out = {}
    for idx in range(gid.get_num_objs()):  # by name, as h5py's items() (and Minari's reader) go
        name, kind = gid.get_objname_by_idx(idx), gid.get_objtype_by_idx(idx)
        if kind == h5py.h5g.GROUP:
            out[_name(name)] = _read_infos(h5py.h5g.open(gid, name))
        elif kind == h5py.h5g.DATASET:
            out[_name(name)] = read_dataset(gid, name)
        else:
            raise ValueError("infos are in an unsupported format")
    return out


def info_labels(gid) -> dict[str, str]:
    """The labels (``source``, ``role``, ``operator``) an episode group ``gid`` holds in its ``uges_*``
    infos, each from its first entry: what is left of them after ``minari combine``."""
    infos = h5py.Group(gid).get("infos")
    found: dict[str, Any] = {}
    if isinstance(infos, h5py.Group):
        found = {key: infos[key][:1] for key in LABEL_INFO_KEYS.values()
                 if isinstance(infos.get(key), h5py.Dataset) and infos[key].ndim == 1}
    out: dict[str, Any] = {}
    fill_labels(out, found)
    return out


def read_episode_arrays(gid) -> dict[str, Any]:
    """One episode group as Minari's ``HDF5Storage.get_episodes`` gives it (plain array spaces)."""
    ep: dict[str, Any] = {key: read_dataset(gid, key.encode())
                          for key in ("observations", "actions", "rewards", "terminations", "truncations")}
    ep["infos"] = _read_infos(h5py.h5g.open(gid, b"infos")) if b"infos" in gid else None
    return ep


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


def _name(name: bytes) -> str | bytes:
    try:
        return name.decode("utf-8")
    except UnicodeDecodeError:  # h5py's keys keep such names as bytes
        return name


def check_hdf5_file(file: Path, dataset: Path | None = None) -> None:
    """Raise a one-line UgesError naming ``file`` unless it is a readable HDF5 file."""
    head = f"{dataset} is not a readable Minari dataset: " if dataset is not None else ""
    if not file.is_file():
        raise UgesError(f"{head}its data file {file} is missing")
    if file.stat().st_size == 0:
        raise UgesError(f"{head}its data file {file} is empty (the file is damaged)")
    try:
        with h5py.File(file, "r"):
            pass
    except OSError as exc:
        raise UgesError(f"{head}its data file {file} is not HDF5 ({_short(exc)}; the file is damaged)") from None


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
    return read_metadata_file(meta)


def read_metadata_file(meta: Path) -> dict[str, Any]:
    """A dataset's ``metadata.json``: a JSON object in UTF-8 whose ``uges`` block is an object.

    Raises:
        UgesError: one line naming the file and what is wrong (binary, empty, not JSON,
            a list or string or number instead of an object...).
    """
    data = read_json_object(meta, "dataset metadata")
    check_fields(data, meta, "dataset metadata", **METADATA_FIELDS)
    uges = data.get("uges") or {}
    check_fields(uges, meta, "dataset metadata (uges block)", composition=dict, content_hash=str, stats=dict,
                 source_policy=str, env_options=dict)
    comp = uges.get("composition") or {}
    check_fields(comp, meta, "dataset metadata (uges.composition)", sources=dict)
    for role, src in (comp.get("sources") or {}).items():
        if not isinstance(src, dict):
            raise UgesError(f"dataset metadata {meta}: uges.composition.sources.{role} is not a JSON object "
                            f"(the file is damaged)")
        check_fields(src, meta, f"dataset metadata (uges.composition.sources.{role})", path=str, dataset_id=str,
                     successful=int, trajectories=int, unsuccessful=int, steps=int)
    return data


#: The keys of a dataset's metadata.json that uges reads, and the JSON types they hold.
METADATA_FIELDS: dict[str, Any] = {
    "uges": dict, "data_format": str, "dataset_id": str, "total_episodes": int, "total_steps": int,
    "observation_space": (str, dict), "action_space": (str, dict), "env_spec": (str, dict),
    "eval_env_spec": (str, dict), "algorithm_name": str, "description": str, "author": (str, list),
    "ref_min_score": (int, float), "ref_max_score": (int, float), "minari_version": str,
}


def episodes_with_infos(reader: "DatasetReader") -> Iterator[Any]:
    """Minari's own ``EpisodeData`` (with ``infos``), lazily, one HDF5 open for the whole pass."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return iter(reader.load_with_minari().iterate_episodes())
    except _READ_ERRORS as exc:
        raise UgesError(f"{reader.path}: Minari cannot open it ({_short(exc)})") from None
