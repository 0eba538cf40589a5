"""LeRobot datasets (the v3.0 layout of Hugging Face's ``lerobot``) in and out of uges.

A LeRobot v3 dataset is a folder::

    meta/info.json                          codebase_version "v3.0", fps, features
    meta/stats.json                         min/max/mean/std/count/quantiles per feature
    meta/tasks.parquet                      task strings (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet one row per episode: length, tasks, where its frames are
    data/chunk-000/file-000.parquet         one row per frame: observation.state, action, next.reward...
    videos/<key>/chunk-000/file-000.mp4     camera streams (not read nor written here)

A frame is one step: ``observation.state`` at t, the ``action`` taken, then
``next.reward`` / ``next.done`` / ``next.success`` after it. A uges episode of T
steps holds T+1 observations: reading, the observation after the last frame is
not in the dataset, so it repeats the last one (the step that ends the episode
bootstraps from nothing when it terminates); writing, it goes to the uges
sidecar ``meta/uges.json`` with the per-episode labels (source, operator,
success, seed), the episode's end (terminated or truncated) and the spaces and
env spec, which LeRobot ignores and a later import reads back, so that a
dataset goes out and comes back in as it was.

What is supported: state observations (a 1-D ``observation.state``); actions as
a 1-D ``action`` (a float Box, or integer actions for a Discrete env with shape
``(1,)``); camera streams (``observation.images.*``) are left out with a note.
Reading and writing need pyarrow (``pip install 'uges[lerobot]'``); the
``lerobot`` package itself is not needed (its tests load what is written here
with ``lerobot.datasets.lerobot_dataset.LeRobotDataset``).
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import gymnasium as gym
import numpy as np

from uges_cli.data.episodes import Episode, InvalidEpisode
from uges_cli.data.space_cast import lossless_dtype
from uges_cli.errors import UgesError
from uges_cli.storage.atomic import atomic_dir

__all__ = [
    "CODEBASE_VERSION",
    "REWARD_RULES",
    "SIDECAR",
    "LeRobotSource",
    "is_lerobot_dir",
    "open_lerobot",
    "write_lerobot",
]

CODEBASE_VERSION = "v3.0"
INFO = "meta/info.json"
SIDECAR = "meta/uges.json"
SIDECAR_FORMAT = "uges-lerobot/1"
STATE, ACTION = "observation.state", "action"
REWARD, DONE, SUCCESS = "next.reward", "next.done", "next.success"
#: The columns LeRobot adds to every frame.
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: ``--reward`` rules for a dataset without ``next.reward``.
REWARD_RULES = {
    "success-at-end": "reward 1 at the last frame of each successful episode (next.success where the dataset "
                      "has it, else every episode: recorded demonstrations of the task), 0 elsewhere",
    "zero": "reward 0 everywhere (the episodes end unsuccessful unless next.success says otherwise)",
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def _pa():
    """pyarrow and pyarrow.parquet, or a one-line error saying how to install them."""
    try:
        return importlib.import_module("pyarrow"), importlib.import_module("pyarrow.parquet")
    except ImportError:
        raise UgesError("LeRobot datasets are parquet files; reading and writing them needs pyarrow: "
                        "pip install 'uges[lerobot]'") from None


def is_lerobot_dir(path: Path) -> bool:
    """Whether ``path`` looks like a LeRobot dataset folder (it has ``meta/info.json``)."""
    return (Path(path) / INFO).is_file()


# --------------------------------------------------------------------------- reading


@dataclass
class LeRobotSource:
    """A LeRobot dataset opened for import: its facts and its frames grouped by episode.

    Attributes:
        path: the dataset folder.
        info: ``meta/info.json``.
        episodes: per episode, the frame columns (``{feature: array}``), in episode order.
        tasks: task_index -> task string.
        sidecar: ``meta/uges.json`` when uges wrote the dataset, else None.
        ignored: features left out (camera streams...), for a note.
    """

    path: Path
    info: dict[str, Any]
    episodes: list[dict[str, np.ndarray]]
    tasks: dict[int, str]
    sidecar: dict[str, Any] | None
    ignored: list[str] = field(default_factory=list)

    @property
    def fps(self) -> float:
        return float(self.info.get("fps", 0))

    @property
    def total_episodes(self) -> int:
        return len(self.episodes)

    @property
    def dataset_id(self) -> str:
        return self.path.name

    def has(self, feature: str) -> bool:
        return feature in self.info["features"]

    def data_space(self, key: str) -> tuple[tuple[int, ...], np.dtype]:
        ft = self.info["features"][key]
        return tuple(int(s) for s in ft["shape"]), np.dtype(ft["dtype"])

    def recorded_env_spec(self) -> gym.envs.registration.EnvSpec | None:
        spec = (self.sidecar or {}).get("env_spec")
        if not spec:
            return None
        try:
            return gym.envs.registration.EnvSpec.from_json(spec)
        except (ValueError, KeyError, TypeError, gym.error.Error):
            return None

    def recorded_spaces(self) -> tuple[gym.Space, gym.Space] | None:
        """The observation and action spaces uges recorded in its sidecar, or None."""
        from minari.serialization import deserialize_space

        side = self.sidecar or {}
        try:
            return deserialize_space(side["observation_space"]), deserialize_space(side["action_space"])
        except (KeyError, ValueError, TypeError):
            return None

    def describe(self) -> dict[str, Any]:
        return {"format": f"lerobot {self.info.get('codebase_version')}", "path": str(self.path.absolute()),
                "fps": self.info.get("fps"), "robot_type": self.info.get("robot_type"),
                "features": sorted(self.info["features"]), **({"left_out": self.ignored} if self.ignored else {}),
                "written_by_uges": self.sidecar is not None}


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UgesError(f"{path}: cannot read the LeRobot {what} ({type(exc).__name__}: {exc})") from None


def open_lerobot(path: Path) -> LeRobotSource:
    """Read the LeRobot dataset at ``path`` (every frame's state, action, reward and done flags).

    Raises:
        UgesError: not a v3 dataset, no ``observation.state`` or ``action``, features of
            shapes uges cannot hold, or parquet files that cannot be read (one line each).
    """
    path = Path(path)
    info = _read_json(path / INFO, "info")
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise UgesError(f"{path / INFO} is not a LeRobot info.json (no features)")
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise UgesError(f"{path} is a LeRobot {version} dataset; uges reads the v3 layout "
                        "(convert it with lerobot's convert_dataset_v21_to_v30 first)")
    feats = info["features"]
    for key in (STATE, ACTION):
        if key not in feats:
            have = ", ".join(sorted(k for k in feats if k not in INDEX_FEATURES)) or "none"
            what = "state observations (observation.state)" if key == STATE else "actions (action)"
            raise UgesError(f"{path} has no {key}: uges imports {what}; its features are {have}")
    for key in (STATE, ACTION):
        shape = feats[key].get("shape")
        if not isinstance(shape, list) or len(shape) != 1 or feats[key].get("dtype") in ("image", "video", "string"):
            raise UgesError(f"{path}: {key} is {feats[key].get('dtype')} of shape {shape}; uges imports a 1-D "
                            f"numeric {key}")
    ignored = sorted(k for k in feats if k.startswith("observation.") and k != STATE)
    wanted = [STATE, ACTION, "episode_index", "frame_index", *(k for k in (REWARD, DONE, SUCCESS) if k in feats),
              *(["task_index"] if "task_index" in feats else [])]
    pa, pq = _pa()
    files = sorted((path / "data").glob("*/*.parquet"))
    if not files:
        raise UgesError(f"{path} has no frames (no data/chunk-*/file-*.parquet)")
    try:
        tables = [pq.read_table(f, columns=wanted) for f in files]
        table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    except (OSError, ValueError, KeyError, pa.ArrowException) as exc:
        raise UgesError(f"{path}: cannot read its frames ({type(exc).__name__}: {exc})") from None
    try:
        cols = {k: _column(pa, table, k) for k in wanted}
        for key in (STATE, ACTION):  # a shape-(1,) feature is a plain column: one value per frame
            cols[key] = cols[key].reshape(len(cols[key]), *[int(d) for d in feats[key]["shape"]])
    except (UgesError, ValueError) as exc:
        raise UgesError(f"{path}: cannot read its frames ({exc})") from None
    ep_index, frame_index = cols.pop("episode_index").astype(np.int64), cols.pop("frame_index").astype(np.int64)
    order = np.lexsort((frame_index, ep_index))
    ep_sorted = ep_index[order]
    starts = np.flatnonzero(np.r_[True, ep_sorted[1:] != ep_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    episodes = [{k: v[order[s:e]] for k, v in cols.items()} for s, e in zip(starts, ends)]
    if not episodes:
        raise UgesError(f"{path} holds no frames; nothing to import")
    sidecar = None
    if (path / SIDECAR).is_file():
        sidecar = _read_json(path / SIDECAR, "uges sidecar")
        _check_sidecar(path, sidecar, [len(ep[ACTION]) for ep in episodes])
    return LeRobotSource(path, info, episodes, _read_tasks(path, pa, pq), sidecar, ignored)


def _column(pa: Any, table: Any, key: str) -> np.ndarray:
    """One frame column as an array: frames first, then the feature's values."""
    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        return np.asarray(col.to_pylist())
    if col.null_count:
        raise UgesError(f"column {key} has {col.null_count} empty values")
    return col.to_numpy(zero_copy_only=False)


def _read_tasks(path: Path, pa: Any, pq: Any) -> dict[int, str]:
    f = path / "meta" / "tasks.parquet"
    if not f.is_file():
        return {}
    try:
        t = pq.read_table(f).to_pydict()
    except (OSError, ValueError, pa.ArrowException):
        return {}
    names = t.get("task") or t.get("__index_level_0__") or []
    return {int(i): str(n) for i, n in zip(t.get("task_index", []), names)}


def _check_sidecar(path: Path, side: Any, lengths: list[int]) -> None:
    eps = side.get("episodes") if isinstance(side, dict) else None
    if not isinstance(side, dict) or side.get("format") != SIDECAR_FORMAT or not isinstance(eps, list):
        raise UgesError(f"{path / SIDECAR} is not a uges sidecar ({SIDECAR_FORMAT}); remove it to import the "
                        "dataset as LeRobot wrote it")
    got = [int(e.get("length", -1)) if isinstance(e, dict) else -1 for e in eps]
    if got != lengths:
        raise UgesError(f"{path / SIDECAR} does not match the dataset (episodes of {got[:5]}... steps against "
                        f"{lengths[:5]}...): the frames were changed after uges wrote it; remove {SIDECAR} to "
                        "import them as plain LeRobot data")


def _to_space(values: np.ndarray, space: gym.Space, what: str, where: str) -> np.ndarray:
    """``values`` (frames x dims) as arrays of ``space`` (one-line error when they do not fit)."""
    if isinstance(space, gym.spaces.Discrete):
        flat = values.reshape(len(values), -1)
        if flat.shape[1] != 1:
            raise UgesError(f"{where}: its {what} has {flat.shape[1]} values per frame; the env's actions are "
                            f"{space} (one integer)")
        v = flat[:, 0]
        if v.dtype.kind == "f" and not np.all(np.isfinite(v) & (v == np.round(v))):
            raise UgesError(f"{where}: its {what} values are not whole numbers; the env's actions are {space}")
        return v.astype(space.dtype)
    shape = tuple(space.shape or ())
    if tuple(values.shape[1:]) != shape:
        raise UgesError(f"{where}: its {what} has shape {tuple(values.shape[1:])} per frame; the env's is {shape}")
    if not lossless_dtype(values.dtype, space.dtype):
        raise UgesError(f"{where}: its {what} is {values.dtype}, the env's is {np.dtype(space.dtype)} "
                        f"({values.dtype} -> {np.dtype(space.dtype)} would lose information)")
    return values.astype(space.dtype, copy=False)


def data_spaces(src: LeRobotSource) -> tuple[gym.Space, gym.Space]:
    """The spaces the frames themselves give (no env to say more): unbounded float Boxes.

    Raises:
        UgesError: integer actions, whose space (Discrete n) only an env can give.
    """
    (obs_shape, obs_dtype), (act_shape, act_dtype) = src.data_space(STATE), src.data_space(ACTION)
    if act_dtype.kind in "iub":
        raise UgesError(f"{src.path}: its actions are integers ({act_dtype}); pass --env so uges knows the "
                        "action space (e.g. --env uges/Monolith-v0)")
    obs_dtype = obs_dtype if obs_dtype.kind == "f" else np.dtype(np.float32)
    return (gym.spaces.Box(-np.inf, np.inf, obs_shape, obs_dtype),
            gym.spaces.Box(-np.inf, np.inf, act_shape, act_dtype))


def lerobot_episodes(src: LeRobotSource, obs_space: gym.Space, act_space: gym.Space, *, label: str,
                     operator: str | None, reward_rule: str | None, success_return: float | None,
                     tally: Any = None, on_episode: Any = None) -> Iterator[Episode]:
    """The source's episodes as uges episodes, labelled ``source=label`` (and ``operator``).

    Rewards: ``next.reward``, or ``reward_rule`` (:data:`REWARD_RULES`), which also
    replaces them where given. Success: the uges sidecar's label, else
    ``next.success`` at the last frame, else the rule (``success-at-end``: every
    episode), else ``--success-return``, else not defined. The last step terminates
    when ``next.done`` (or success) says the episode ended, else it is truncated;
    the sidecar's own flags and last observation win where uges wrote the dataset.
    """
    side_eps = (src.sidecar or {}).get("episodes") or [None] * src.total_episodes
    where = str(src.path)
    for i, (frames, side) in enumerate(zip(src.episodes, side_eps)):
        side = side if isinstance(side, dict) else {}
        n = len(frames[ACTION])
        obs = _to_space(frames[STATE], obs_space, STATE, where)
        act = _to_space(frames[ACTION], act_space, ACTION, where)
        final = side.get("final_observation")
        last = (_to_space(np.asarray([final], dtype=frames[STATE].dtype), obs_space, STATE, where)
                if final is not None else obs[-1:])
        success: bool | None
        if "success" in side:
            success, why = (None if side["success"] is None else bool(side["success"])), "uges label"
        elif SUCCESS in frames:
            success, why = bool(np.asarray(frames[SUCCESS]).reshape(n, -1)[-1].all()), "next.success"
        elif reward_rule == "success-at-end":
            success, why = True, "--reward success-at-end"
        else:
            success, why = None, "not defined"
        if reward_rule is not None:
            rewards = np.zeros(n)
            if reward_rule == "success-at-end" and success:
                rewards[-1] = 1.0
        else:
            rewards = np.asarray(frames[REWARD], dtype=np.float64).reshape(n)
        if success_return is not None and "success" not in side:
            success, why = bool(rewards.sum() >= success_return), "return threshold"
        done = bool(np.asarray(frames[DONE]).reshape(n, -1)[-1].all()) if DONE in frames else bool(success)
        terms, truncs = np.zeros(n, bool), np.zeros(n, bool)
        if "terminated" in side or "truncated" in side:
            terms[-1], truncs[-1] = bool(side.get("terminated")), bool(side.get("truncated"))
        else:
            terms[-1], truncs[-1] = done, not done
        extra: dict[str, Any] = {}
        if side.get("source") is not None and str(side["source"]) != label:
            extra["original_source"] = str(side["source"])
        op = operator if operator is not None else side.get("operator")
        if op is not None:
            extra["operator"] = str(op)
        if "task_index" in frames and src.tasks:
            task = src.tasks.get(int(np.asarray(frames["task_index"]).reshape(-1)[0]))
            if task:
                extra["task"] = task
        try:
            ep = Episode(observations=np.concatenate([obs, last]), actions=act, rewards=rewards, terminations=terms,
                         truncations=truncs, source=label, success=success,
                         seed=int(side["seed"]) if side.get("seed") is not None else None, extra=extra)
        except InvalidEpisode as exc:
            raise UgesError(f"{where}: episode {i} {exc.problem}") from None
        if tally is not None:
            tally.by_rule[why] += 1
        if on_episode is not None:
            on_episode(ep)
        yield ep


# --------------------------------------------------------------------------- writing


def _dtype_name(space: gym.Space) -> str:
    return "int64" if isinstance(space, gym.spaces.Discrete) else str(np.dtype(space.dtype))


def _shape(space: gym.Space) -> list[int]:
    return [1] if isinstance(space, gym.spaces.Discrete) else [int(s) for s in space.shape]


def writable_spaces(observation_space: gym.Space, action_space: gym.Space, where: str) -> None:
    """Raise a one-line UgesError unless uges can write these spaces as LeRobot features."""
    if not (isinstance(observation_space, gym.spaces.Box) and len(observation_space.shape) == 1):
        raise UgesError(f"{where}: its observations are {' '.join(str(observation_space).split())}; the LeRobot "
                        "export writes 1-D state observations (observation.state), not images")
    if not (isinstance(action_space, gym.spaces.Discrete)
            or (isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1)):
        raise UgesError(f"{where}: its actions are {' '.join(str(action_space).split())}; the LeRobot export "
                        "writes Discrete or 1-D Box actions")


def _stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of ``values`` (frames x dims): min, max, mean, std, count, quantiles."""
    v = values.reshape(len(values), -1)
    f = v.astype(np.float64)
    out: dict[str, list] = {"min": v.min(axis=0).tolist(), "max": v.max(axis=0).tolist(),
                            "mean": f.mean(axis=0).tolist(), "std": f.std(axis=0).tolist(), "count": [len(v)]}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(f, q, axis=0).tolist()
    return out


@dataclass
class WriteResult:
    """What :func:`write_lerobot` wrote."""

    path: Path
    episodes: int
    frames: int
    features: list[str]


def write_lerobot(
    dest: Path,
    episodes: Iterable[Episode],
    *,
    observation_space: gym.Space,
    action_space: gym.Space,
    fps: int,
    task: str,
    env_spec: gym.envs.registration.EnvSpec | None,
    source: dict[str, Any],
    force: bool = False,
) -> WriteResult:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``dest`` (one data file, one episodes file).

    Each step is a frame (``observation.state``, ``action``, ``next.reward``,
    ``next.done``, ``next.success`` at the last frame of a successful episode),
    with LeRobot's index columns, statistics and task; ``meta/uges.json`` keeps what
    LeRobot has no column for (labels, the final observation, terminated or
    truncated). The folder appears only when complete.

    Raises:
        UgesError: spaces the export cannot write, no episodes, or ``dest`` exists (without force).
    """
    from minari.serialization import serialize_space

    pa, pq = _pa()
    writable_spaces(observation_space, action_space, str(source.get("path", "the dataset")))
    obs_dtype, act_dtype = np.dtype(_dtype_name(observation_space)), np.dtype(_dtype_name(action_space))
    act_shape = _shape(action_space)
    features = {
        STATE: {"dtype": obs_dtype.name, "shape": _shape(observation_space), "names": None},
        ACTION: {"dtype": act_dtype.name, "shape": act_shape, "names": None},
        REWARD: {"dtype": "float32", "shape": [1], "names": None},
        DONE: {"dtype": "bool", "shape": [1], "names": None},
        SUCCESS: {"dtype": "bool", "shape": [1], "names": None},
        **INDEX_FEATURES,
    }

    def column(values: np.ndarray, ft: dict) -> Any:
        arr = np.ascontiguousarray(values, dtype=np.dtype(ft["dtype"]))
        if ft["shape"] == [1]:  # LeRobot stores a shape-(1,) feature as a plain column
            return pa.array(arr.reshape(-1))
        width = int(ft["shape"][0])
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), width)

    schema = pa.schema([(k, column(np.zeros((0, *ft["shape"])), ft).type) for k, ft in features.items()])
    hf_features = {k: ({"dtype": ft["dtype"], "_type": "Value"} if ft["shape"] == [1] else
                       {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0],
                        "_type": "List"}) for k, ft in features.items()}
    schema = schema.with_metadata({"huggingface": json.dumps({"info": {"features": hf_features}})})
    side_eps: list[dict[str, Any]] = []
    ep_rows: list[dict[str, Any]] = []
    all_cols: dict[str, list[np.ndarray]] = {k: [] for k in features}
    total = 0
    with atomic_dir(Path(dest), force=force, what="LeRobot dataset") as tmp:
        (tmp / "data" / "chunk-000").mkdir(parents=True)
        (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        writer = pq.ParquetWriter(tmp / "data" / "chunk-000" / "file-000.parquet", schema)
        try:
            for e, ep in enumerate(episodes):
                n = ep.length
                done = np.zeros(n, bool)
                done[-1] = bool(ep.terminations[-1] or ep.truncations[-1])
                succ = np.zeros(n, bool)
                succ[-1] = bool(ep.success)
                frame = np.arange(n)
                cols = {STATE: ep.observations[:-1], ACTION: np.asarray(ep.actions).reshape(n, *act_shape),
                        REWARD: ep.rewards, DONE: done, SUCCESS: succ, "timestamp": frame / float(fps),
                        "frame_index": frame, "episode_index": np.full(n, e), "index": total + frame,
                        "task_index": np.zeros(n, np.int64)}
                arrays = {k: np.ascontiguousarray(v, dtype=np.dtype(features[k]["dtype"])) for k, v in cols.items()}
                writer.write_table(pa.table({k: column(arrays[k], features[k]) for k in features}, schema=schema))
                row: dict[str, Any] = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0,
                                       "data/file_index": 0, "dataset_from_index": total,
                                       "dataset_to_index": total + n}
                for k in features:
                    all_cols[k].append(arrays[k])
                    for stat, value in _stats(arrays[k]).items():
                        row[f"stats/{k}/{stat}"] = value
                row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
                ep_rows.append(row)
                side_eps.append({"length": n, "source": ep.source, "success": ep.success, "seed": ep.seed,
                                 "terminated": bool(ep.terminations[-1]), "truncated": bool(ep.truncations[-1]),
                                 "final_observation": np.asarray(ep.observations[-1]).tolist(),
                                 **{k: v for k, v in (ep.extra or {}).items() if k in ("operator", "role")}})
                total += n
        finally:
            writer.close()
        if not ep_rows:
            raise UgesError(f"{source.get('path', 'the dataset')} holds no episodes; nothing to export")
        pq.write_table(pa.Table.from_pylist(ep_rows), tmp / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        _write_tasks(pa, pq, tmp / "meta" / "tasks.parquet", [task])
        stats = {k: _stats(np.concatenate(v)) for k, v in all_cols.items()}
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4), encoding="utf-8")
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": len(ep_rows),
                "total_frames": total, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": int(fps), "splits": {"train": f"0:{len(ep_rows)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
                "features": features}
        (tmp / INFO).write_text(json.dumps(info, indent=4), encoding="utf-8")
        sidecar = {"format": SIDECAR_FORMAT, "note": "written by uges; LeRobot ignores this file",
                   "source": source, "env_spec": env_spec.to_json() if env_spec is not None else None,
                   "observation_space": serialize_space(observation_space),
                   "action_space": serialize_space(action_space), "episodes": side_eps}
        (tmp / SIDECAR).write_text(json.dumps(sidecar, indent=1, default=_plain), encoding="utf-8")
    return WriteResult(Path(dest), len(ep_rows), total, list(features))


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON")


def _write_tasks(pa: Any, pq: Any, path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes LeRobot's DataFrame: task strings as the index, then task_index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)
