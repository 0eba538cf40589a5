"""Bringing an existing Minari dataset into a run: find it, check it fits the env, relabel it.

This is how D4RL-style datasets (``mujoco/halfcheetah/medium-v0``...) or
demonstrations recorded elsewhere become uges datasets: every episode gets a
``source`` label and a ``success`` flag, and the copy is written with
:func:`uges_cli.data.minari_write.write_dataset` (streaming, atomic).

Finding the source: a path that exists is a dataset folder (the folder holding
``data/``, or ``data/`` itself); anything else must be a Minari dataset id, looked
up where Minari itself looks (``MINARI_DATASETS_PATH``, else
``~/.minari/datasets``). Nothing is downloaded.

Success of an imported episode, first rule that applies:

1. ``--success-return X``: the episode's return reaches X;
2. the episode's infos have ``is_success`` or ``success`` (Gymnasium-Robotics
   and the D4RL ports store ``infos/success``): its value at the last step;
3. the source is a uges dataset: its own ``success`` label;
4. otherwise success is not defined (a dense task: set ``--success-return``); a
   complete episode is not counted as a success just for ending.

Reading goes through :class:`~uges_cli.data.minari_read.DatasetReader` (spaces,
metadata, per-episode attributes) and, for the infos that it does not expose,
through Minari's own ``MinariDataset.iterate_episodes``.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym
import numpy as np

from uges_cli.data.dataset_facts import SUCCESS_INFO_KEYS, stored_infos  # success info keys, in order
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_ids import is_dataset_dir, minari_local_path
from uges_cli.data.minari_read import DatasetReader, episodes_with_infos, open_dataset
from uges_cli.data.space_cast import cast_reason, cast_to, needs_cast
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.core import SuccessRule

__all__ = [
    "SUCCESS_INFO_KEYS",
    "ImportSource",
    "SuccessTally",
    "resolve_source",
    "source_fingerprint",
    "env_for_check",
    "recorded_env_spec",
    "check_fits_env",
    "casts",
    "cast_episodes",
    "relabelled_episodes",
    "describe_success",
    "space_str",
]

#: Per-episode attributes not carried over: ids and labels that the copy rewrites,
#: and a mix's role assignment, which belongs to that mix.
_DROPPED_ATTRS = frozenset({"id", "seed", "total_steps", "source", "success", "return", "role"})
_SUPPORTED_SPACES = (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)


def space_str(space: gym.Space) -> str:
    """A space on one line (numpy wraps long bounds over several)."""
    return " ".join(str(space).split())


@dataclass
class ImportSource:
    """A dataset to import, and how it was found.

    Attributes:
        ref: what the user gave (a path or a Minari id).
        path: the dataset's main folder (holding ``data/``).
        found_as: ``"path"`` or ``"minari id"``.
        reader: the opened dataset.
    """

    ref: str
    path: Path
    found_as: str
    reader: DatasetReader

    def describe(self) -> dict[str, Any]:
        """Where it came from, for the metadata."""
        return {"ref": self.ref, "found_as": self.found_as, "path": str(self.path.absolute()),
                "dataset_id": self.reader.dataset_id}


# ---- finding, checking, relabelling


def resolve_source(ref: str) -> ImportSource:
    """Find the dataset ``ref``: an existing path, else a Minari id under the local Minari root.

    Raises:
        UgesError: neither a dataset path nor a local Minari dataset id.
    """
    p = Path(ref).expanduser()
    if p.exists():
        return ImportSource(ref, _main_dir(p), "path", open_dataset(p))
    path = minari_local_path(ref)
    if path is None:
        raise UgesError(
            f"no dataset at {ref!r}: not an existing path, nor a Minari dataset id (namespace/name-vN)"
        )
    if not is_dataset_dir(path):
        raise UgesError(
            f"no dataset at {ref!r}: not an existing path, and no Minari dataset with that id under "
            f"{minari_local_path()} (set MINARI_DATASETS_PATH, or fetch it first with `minari download {ref}`; "
            f"uges does not download)"
        )
    return ImportSource(ref, path, "minari id", open_dataset(path))


def _main_dir(p: Path) -> Path:
    return p.parent if p.name == "data" and (p / "metadata.json").is_file() else p


def source_fingerprint(src: ImportSource) -> dict[str, str]:
    """What identifies the source's contents: its uges content hash, else a sha256 of its files.

    The file hash covers every file under ``data/`` (names and bytes, in sorted
    order), read in 1 MiB blocks so large datasets need no memory.
    """
    if src.reader.content_hash:
        return {"content_hash": src.reader.content_hash}
    h = hashlib.sha256()
    data = src.path / "data"
    for f in sorted(q for q in data.rglob("*") if q.is_file()):
        h.update(str(f.relative_to(data)).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return {"files_sha256": "sha256:" + h.hexdigest()}


def env_for_check(
    reader: DatasetReader, env_id: str | None, env_options: dict[str, Any]
) -> tuple[gym.Env | None, str]:
    """The env the dataset must fit, and where its id came from.

    ``env_id`` (``--env``) wins; else the env spec recorded in the dataset. The
    recorded spec's kwargs are used when the ids agree, with ``env_options``
    (``--obs``, ``--image-size``) on top. ``(None, "none")`` when there is no env
    to check against.

    Raises:
        UsageError: the env cannot be made (unknown id, bad options).
    """
    spec = recorded_env_spec(reader)
    chosen = env_id or (spec.id if spec is not None else None)
    if chosen is None:
        return None, "none"
    kwargs = dict(spec.kwargs) if spec is not None and spec.id == chosen else {}
    kwargs.update(env_options)
    if env_id:
        return make_env(chosen, **kwargs), "--env"
    try:
        return make_env(chosen, **kwargs), "the dataset's env spec"
    except UsageError as exc:
        raise UsageError(f"{reader.path} records the env {chosen}, which cannot be made here ({exc}); "
                         f"pass --env to check it against an env that exists") from None


def recorded_env_spec(reader: DatasetReader) -> gym.envs.registration.EnvSpec | None:
    """The env spec the dataset records, or None (also when Gymnasium cannot parse it)."""
    try:
        return reader.env_spec
    except (ValueError, KeyError, TypeError, gym.error.Error):  # a spec Gymnasium cannot parse
        return None


def check_fits_env(reader: DatasetReader, env: gym.Env | None) -> tuple[gym.Space, gym.Space]:
    """Check the dataset's spaces: arrays uges can hold, that fit ``env``'s when given.

    A space fits when it is the env's, or differs only by a dtype that widens without
    losing a value (float32 data for a float64 env, uint8 for int16 or float32:
    :mod:`uges_cli.data.space_cast`); then the copy is written in the env's space.

    Returns:
        The observation and action spaces of the copy: the env's where a cast makes the
        dataset fit, else the dataset's own.

    Raises:
        UgesError: a space uges cannot hold, or a mismatch a lossless cast does not
            mend (the message names both spaces and why: float64 -> float32 would lose
            information...).
    """
    for what, space in (("observation", reader.observation_space), ("action", reader.action_space)):
        if not isinstance(space, _SUPPORTED_SPACES):
            raise UgesError(
                f"{reader.path}: its {what} space {space_str(space)} is not an array space; "
                f"uges imports Box, Discrete, MultiDiscrete and MultiBinary spaces"
            )
    if env is None:
        return reader.observation_space, reader.action_space
    name = env.spec.id if env.spec is not None else "the env"
    pairs = (("observation", reader.observation_space, env.observation_space),
             ("action", reader.action_space, env.action_space))
    # Every mismatch in one line, so one run shows all that is wrong.
    mismatches = [f"its {what} space is {space_str(mine)}, the env's is {space_str(theirs)} ({why})"
                  for what, mine, theirs in pairs if (why := cast_reason(mine, theirs)) is not None]
    if mismatches:
        raise UgesError(f"{reader.path} does not fit {name}: " + "; ".join(mismatches))
    return env.observation_space, env.action_space


def casts(reader: DatasetReader, obs_space: gym.Space, act_space: gym.Space) -> dict[str, str]:
    """The lossless casts the copy makes (``{"observation": "float32 -> float64"}``), for its metadata."""
    out = {}
    for what, mine, theirs in (("observation", reader.observation_space, obs_space),
                               ("action", reader.action_space, act_space)):
        if needs_cast(mine, theirs):
            out[what] = f"{np.dtype(mine.dtype)} -> {np.dtype(theirs.dtype)}"
    return out


def cast_episodes(episodes: Iterator[Episode], obs_space: gym.Space, act_space: gym.Space,
                  cast: dict[str, str]) -> Iterator[Episode]:
    """``episodes`` with observations and actions in the copy's dtypes (where ``cast`` says so)."""
    for ep in episodes:
        if "observation" in cast:
            ep.observations = cast_to(ep.observations, obs_space)
        if "action" in cast:
            ep.actions = cast_to(ep.actions, act_space)
        yield ep


@dataclass
class SuccessTally:
    """How many imported episodes each success rule decided (filled in while importing)."""

    by_rule: Counter = field(default_factory=Counter)

    def to_dict(self) -> dict[str, int]:
        return dict(self.by_rule)


def describe_success(rule: SuccessRule) -> str:
    """The import's success rule, in words (see the module docstring)."""
    if rule.min_return is not None:
        return f"return >= {rule.min_return:g}"
    keys = " or ".join(f"infos['{k}']" for k in SUCCESS_INFO_KEYS)
    return f"{keys} at the last step where present, else the source's success label, else not defined (dense task; set --success-return)"


def _info_success(infos: Any) -> bool | None:
    if not isinstance(infos, dict):
        return None
    for key in SUCCESS_INFO_KEYS:
        if key in infos:
            values = np.asarray(infos[key])
            if values.ndim == 0 or len(values) == 0:
                continue
            # Minari stores T+1 infos (reset, then each step): the last is the final step's.
            return bool(np.all(values[-1]))
    return None


def relabelled_episodes(
    reader: DatasetReader,
    label: str,
    rule: SuccessRule,
    *,
    tally: SuccessTally | None = None,
    on_episode: Callable[[Episode], None] | None = None,
) -> Iterator[Episode]:
    """Yield the source's episodes, one at a time, as ``source=label`` with success decided by ``rule``.

    Per-episode attributes of the source (an operator, reset options...) are
    kept, except the ones the copy rewrites; a different earlier ``source``
    label is kept as ``original_source``.

    Raises:
        UgesError: the source cannot be read, or an episode is malformed.
    """
    metas = reader.episode_metadata()
    episodes = episodes_with_infos(reader)
    default_source = reader.metadata.get("algorithm_name")
    for i, (meta, raw) in enumerate(zip(metas, episodes)):
        rewards = np.asarray(raw.rewards, dtype=np.float64)
        terms = np.asarray(raw.terminations, dtype=bool)
        truncs = np.asarray(raw.truncations, dtype=bool)
        ep_return = float(rewards.sum())
        complete = bool(len(terms) and (terms[-1] or truncs[-1]))
        # SuccessRule orders the rules (threshold, is_success, else undefined); the
        # infos or the source's own label stand in as the episode's last info.
        known = _info_success(raw.infos)
        why = "infos"
        if known is None and "success" in meta:
            known, why = bool(meta["success"]), "source label"
        last_info = {} if known is None else {"is_success": known}
        if rule.min_return is not None:
            why = "return threshold"
        elif known is None:
            why = "not defined"
        extra = {k: v for k, v in meta.items() if k not in _DROPPED_ATTRS}
        old = meta.get("source", default_source)
        if old is not None and str(old) != label:
            extra["original_source"] = str(old)
        try:
            ep = Episode(
                observations=np.asarray(raw.observations),
                actions=np.asarray(raw.actions),
                rewards=rewards,
                terminations=terms,
                truncations=truncs,
                source=label,
                success=rule(ep_return, last_info, complete),
                seed=int(meta["seed"]) if meta.get("seed") is not None else None,
                extra=extra,
                infos=stored_infos(raw.infos, len(raw.actions)),
            )
        except ValueError as exc:
            raise UgesError(f"{reader.path}: episode {i} is malformed ({exc})") from None
        if tally is not None:
            tally.by_rule[why] += 1
        if on_episode is not None:
            on_episode(ep)
        yield ep
