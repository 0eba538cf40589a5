"""Minari dataset ids and where datasets live: naming, versions, the local Minari root, the lazy ``minari`` import.

A dataset folder is what Minari calls the dataset's main directory: it holds
``data/metadata.json`` and ``data/main_data.hdf5``. Its name is the dataset id
(``scripted-v0``), so a run's ``datasets/`` folder is a valid
``MINARI_DATASETS_PATH`` for ``minari list local`` and ``minari show``.
Writing is :mod:`uges_cli.data.minari_write`, reading :mod:`uges_cli.data.minari_read`.
"""

from __future__ import annotations

import re
from pathlib import Path

from uges_cli.errors import UgesError

_NAME_RE = re.compile(r"^[A-Za-z0-9][-\w]*$")
_VERSION_RE = re.compile(r"-v(\d+)$")


def minari_modules():
    """``(minari, MinariStorage, EpisodeBuffer)``, imported on first use."""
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


# --------------------------------------------------------------------------- the local Minari root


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
