"""The run directory that every uges command shares.

Layout (created on demand, one folder per run)::

    RUN/
      manifest.json            what was done here: one entry per command, with the
                               command line, seeds, package versions, git commit,
                               and the datasets read and written with content hashes
      datasets/<name>-vN/      Minari datasets (data/metadata.json, data/main_data.hdf5);
                               the folder name is the Minari dataset id, so
                               MINARI_DATASETS_PATH=RUN/datasets makes `minari show` work
      agents/<name>/           trained data-collection agents (collect --policy soa)
      train/<name>/            a training run: config.json, metrics.jsonl,
                               checkpoints/NNNNNNN.pt, last.pt
      eval/<name>.json         evaluations

A dataset is addressed by its name inside the run (``scripted`` means the highest
version of ``scripted-vN``), by its id (``scripted-v0``), or by a path.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import functools
import os
import platform
import shlex
import subprocess
import sys
import threading
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Iterator

from uges_cli.data.minari_ids import (
    base_name,
    dataset_id_for,
    find_in_minari_root,
    is_dataset_dir,
    minari_local_path,
    version_of,
)
from uges_cli.errors import UgesError
from uges_cli.storage.atomic import atomic_write_json
from uges_cli.storage.names import check_name, safe_child
from uges_cli.storage.temps import clean_stale_temps
from uges_cli.storage.textfiles import check_fields, json_type, read_json_object

MANIFEST = "manifest.json"
DATASETS = "datasets"
AGENTS = "agents"
TRAIN = "train"
EVAL = "eval"
#: Held with the lock file: one manifest writer at a time among this process's threads.
_THREAD_LOCK = threading.Lock()


def _fresh_thread_lock() -> None:
    global _THREAD_LOCK
    _THREAD_LOCK = threading.Lock()  # a child forked while another thread held it must not inherit it held


os.register_at_fork(after_in_child=_fresh_thread_lock)

#: Packages whose versions go in every manifest entry.
TRACKED_PACKAGES = ("uges", "torch", "numpy", "gymnasium", "mujoco", "minari", "h5py", "typer", "rich")


class RunDir:
    """A run directory (see the module docstring for its layout)."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise UgesError(f"run directory {self.path} exists and is not a folder")

    # ---- places
    @property
    def datasets_dir(self) -> Path:
        return self.path / DATASETS

    def dataset_path(self, name: str) -> Path:
        """Where the dataset called ``name`` is (or would be) stored.

        Raises:
            UsageError: ``name`` could lead outside ``datasets/`` (see :mod:`uges_cli.storage.names`).
        """
        checked = check_name(name, "dataset name", namespaced=True)  # 'monolith/expert': Minari's namespaces
        return safe_child(self.datasets_dir, dataset_id_for(checked), "dataset name", namespaced=True)

    def dataset_id_of(self, path: Path) -> str:
        """The Minari id of a dataset folder of this run: its path under ``datasets/`` (``ns/name-v0``)."""
        return Path(path).relative_to(self.datasets_dir).as_posix()

    def agent_dir(self, name: str) -> Path:
        """``RUN/agents/<name>``; raises UsageError for a name that could lead outside it."""
        return safe_child(self.path / AGENTS, name, "agent name")

    def train_dir(self, name: str) -> Path:
        """``RUN/train/<name>``; raises UsageError for a name that could lead outside it."""
        return safe_child(self.path / TRAIN, name, "training run name")

    def prepare_to_write(self) -> list[Path]:
        """What every command does before it writes here.

        Refuses a damaged manifest first, so nothing is written that could not be
        recorded, then removes the temporary outputs of uges processes that died
        (see :func:`uges_cli.storage.atomic.clean_stale_temps`).

        Returns:
            The temporary outputs removed.

        Raises:
            UgesError: ``manifest.json`` is not a readable uges manifest.
        """
        m = self.manifest()
        if not isinstance(m, dict) or not isinstance(m.get("entries", []), list):
            raise UgesError(f"{self.path / MANIFEST} is not a uges manifest (no list of entries); "
                            f"move it away to start a fresh record")
        return self.clean_dead_writers()

    def clean_dead_writers(self) -> list[Path]:
        """Remove the temporary outputs here whose writer process is gone (a live writer's are kept)."""
        return clean_stale_temps(self.path)

    def eval_dir(self) -> Path:
        return self.path / EVAL

    def dataset_ids(self) -> list[str]:
        """Ids of the datasets stored in this run, sorted by name then version."""
        if not self.datasets_dir.is_dir():
            return []
        ids = []
        for p in self.datasets_dir.iterdir():
            if p.name.startswith("."):
                continue
            if is_dataset_dir(p):
                ids.append(p.name)
            elif p.is_dir():  # a namespace folder: datasets/monolith/expert-v0 is 'monolith/expert-v0'
                ids += [f"{p.name}/{q.name}" for q in p.iterdir() if not q.name.startswith(".") and is_dataset_dir(q)]
        return sorted(ids, key=lambda i: (base_name(i), version_of(i)))

    def find_dataset(self, name: str) -> Path | None:
        """The folder of dataset ``name`` (highest version when unversioned), or None."""
        if not self.datasets_dir.is_dir():
            return None
        exact = self.datasets_dir / name
        if is_dataset_dir(exact):
            return exact
        versions = [i for i in self.dataset_ids() if base_name(i) == name]
        if versions:
            return self.datasets_dir / max(versions, key=version_of)
        return None

    def is_run(self) -> bool:
        """Whether this folder looks like a uges run directory."""
        return (self.path / MANIFEST).is_file() or self.datasets_dir.is_dir()

    # ---- manifest
    def manifest(self) -> dict[str, Any]:
        """The manifest, or a fresh one when there is none yet."""
        p = self.path / MANIFEST
        if not p.exists():
            return {"uges_manifest": 1, "entries": []}
        return read_manifest(p)

    @contextlib.contextmanager
    def _lock(self) -> Iterator[None]:
        """Exclusive use of the manifest: across processes and machines (a lock on ``RUN/.lock``)
        and across this process's threads (where a shared file system's locks are per process)."""
        self.path.mkdir(parents=True, exist_ok=True)
        with _THREAD_LOCK, open(self.path / ".lock", "a") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX)
            except OSError as exc:
                raise UgesError(f"cannot lock {self.path / '.lock'} ({exc.strerror}): the run directory must be "
                                f"on a file system with file locks") from None
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def record(self, command: str, **facts: Any) -> dict[str, Any]:
        """Append one entry to the manifest (atomically, under a lock) and return it.

        Every entry carries the command line, the time, the uges and dependency
        versions, the git commit when the code runs from a checkout, the Python and
        platform; ``facts`` adds what the command knows (seeds, datasets with hashes...).
        Paths inside the run directory are recorded relative to it
        (:mod:`uges_cli.storage.run_paths`); the command line is recorded as typed.
        """
        from uges_cli.storage.run_paths import relativize

        entry = {
            "command": command,
            "argv": shlex.join(sys.argv),
            "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "versions": package_versions(),
            "git_commit": git_commit(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            **relativize(facts, self.path),
        }
        with self._lock():
            m = self.manifest()
            m.setdefault("entries", []).append(entry)
            atomic_write_json(self.path / MANIFEST, m)
        return entry


def resolve_dataset(ref: str, run: RunDir | None = None) -> Path:
    """Find a dataset by name or id in ``run``, or by path.

    Raises:
        UgesError: nothing matches; the message lists what the run holds.
    """
    p = Path(ref)
    if p.name == "data" and (p / "metadata.json").is_file():
        return p.parent
    if is_dataset_dir(p):
        return p
    if run is not None:
        found = run.find_dataset(ref)
        if found is not None:
            return found
    # a path without its version: runs/m/datasets/soa -> the highest runs/m/datasets/soa-vN
    if p.parent.is_dir():
        versions = [q for q in p.parent.glob(f"{p.name}-v*") if base_name(q.name) == p.name and is_dataset_dir(q)]
        if versions:
            return max(versions, key=lambda q: version_of(q.name))
    if p.exists():
        raise UgesError(f"{ref} is not a Minari dataset (no data/metadata.json)")
    shared = find_in_minari_root(ref)  # last: the run's own datasets come first
    if shared is not None:
        return shared
    where = f" in {run.path}" if run is not None else ""
    have = ", ".join(run.dataset_ids()) if run is not None and run.dataset_ids() else "none"
    raise UgesError(f"no dataset {ref!r}{where} (datasets there: {have}), nor in the Minari root "
                    f"{minari_local_path()} (MINARI_DATASETS_PATH)")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that decide a run's results."""
    out = {}
    for name in TRACKED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            continue
    return out


@functools.lru_cache(maxsize=None)  # the code a process runs is the code it started with
def git_commit() -> str | None:
    """The commit of the checkout uges runs from, with ``-dirty`` when it has changes; None outside git."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def default_author() -> str:
    """Who made a dataset when nobody says: the login name."""
    try:
        return os.getlogin()
    except OSError:
        import getpass

        return getpass.getuser()


def read_manifest(path: Path) -> dict[str, Any]:
    """``manifest.json``: a JSON object in UTF-8 whose ``entries`` is a list of objects.

    Raises:
        UgesError: one line naming the file and what is wrong.
    """
    m = read_json_object(path, "manifest")
    check_fields(m, path, "manifest", entries=list)
    for i, e in enumerate(m.get("entries") or []):
        if not isinstance(e, dict):
            raise UgesError(f"manifest {path}: entry {i + 1} holds {json_type(e)}, not a JSON object "
                            f"(the file is damaged; move it away to start a fresh record)")
        check_fields(e, path, f"manifest (entry {i + 1})", command=str, outputs=dict, config=dict, stats=dict)
    return m
