"""Atomic file-system writes: build under a temporary name, then rename.

Every output uges makes goes through these helpers, so an interrupted command
leaves either the complete result or nothing, and a refused overwrite leaves
the existing result untouched. A write that fails on a full disk, a quota, a
read-only or forbidden folder raises :class:`~uges_cli.errors.DiskError` in one
line after the partial output has been removed (the errno rules are in
:mod:`uges_cli.storage.space`); temporary names carry their writer and its lock
(:mod:`uges_cli.storage.temps`), so the leftovers of a dead writer can be told
from a live one's.

What they make gets the modes any other program's files get under the user's
umask (0644 files and 0755 folders under umask 022), not the 0600 / 0700 that
``tempfile`` gives its temporary names: a dataset or an exported policy is meant to
be read by others (:func:`current_umask`).

Also here: the lock that keeps two processes from writing one folder
(:func:`exclusive_folder`), the ``--force`` removal that never leaves the run
directory (:func:`safe_rmtree`), and a file's sha256.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

from uges_cli.errors import DiskError, UgesError
from uges_cli.storage.space import WRITE_FAILURES, disk_error, free_bytes
from uges_cli.storage.temps import WRITER_LOCK, hold_lock, is_locked, temp_prefix

# --------------------------------------------------------------------------- atomic writes


def current_umask() -> int:
    """The process's umask, read without changing it where Linux reports it (``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    # Elsewhere: set and restore it (another thread creating a file in between would get 022).
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _make_parents(folder: Path) -> list[Path]:
    """``mkdir -p folder``; returns the folders it created, deepest first."""
    created = []
    p = Path(folder)
    while not p.exists() and p != p.parent:
        created.append(p)
        p = p.parent
    folder.mkdir(parents=True, exist_ok=True)
    return created


def _remove_empty(folders: list[Path]) -> None:
    for p in folders:
        try:
            p.rmdir()
        except OSError:
            break  # not empty (someone else wrote there) or gone: leave the rest


#: Below this many free bytes, a writer's unexplained RuntimeError is taken for a full disk
#: (torch's C++ writer says only "unexpected pos" or "iostream error").
NEARLY_FULL = 2**20


def _explain(exc: BaseException, folder: Path, what: str) -> DiskError | None:
    err = disk_error(exc, what)
    if err is None and isinstance(exc, RuntimeError):
        with contextlib.suppress(OSError):
            if free_bytes(folder) < NEARLY_FULL:
                err = DiskError(f"no space left on device while writing {what}; nothing was kept")
                err.reason = WRITE_FAILURES[errno.ENOSPC]  # type: ignore[attr-defined]
    return err


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item"):  # numpy scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def to_json(data: Any) -> str:
    """Serialise ``data`` as indented JSON, converting numpy values and sets."""
    return json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n"


@contextlib.contextmanager
def _temp_file(path: Path, what: str | None) -> Iterator[tuple[int, str]]:
    """A locked temporary sibling of ``path`` that replaces it when the block succeeds."""
    path = Path(path)
    tmp = None
    fd = -1
    created: list[Path] = []
    try:
        created = _make_parents(path.parent)
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=".tmp", dir=path.parent)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 is for the temporary name only
        hold_lock(fd)
        yield fd, tmp
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        _remove_empty(created)
        err = _explain(exc, path.parent, what or str(path)) if isinstance(exc, Exception) else None
        if err is not None and err is not exc:
            raise err from None
        raise
    finally:
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)


def atomic_write_text(path: Path, text: str, what: str | None = None) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename.

    Raises:
        DiskError: the folder is full, read-only or forbidden (``path`` is as it was).
    """
    with _temp_file(path, what) as (fd, _tmp):
        with os.fdopen(os.dup(fd), "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


def atomic_save(path: Path, write: Callable[[str], None], what: str | None = None) -> None:
    """Call ``write(tmp_path)`` to write a file, then move it to ``path`` atomically.

    For writers that want a file name rather than a stream, such as ``torch.save``.

    Raises:
        DiskError: the folder is full, read-only or forbidden (``path`` is as it was).
    """
    with _temp_file(path, what) as (_fd, tmp):
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())


def atomic_write_json(path: Path, data: Any, what: str | None = None) -> None:
    """Write ``data`` as JSON to ``path`` atomically."""
    atomic_write_text(path, to_json(data), what)


def refuse_existing(path: Path, force: bool, what: str = "output") -> None:
    """Raise a clear error if ``path`` exists and ``force`` is not set."""
    if Path(path).exists() and not force:
        raise UgesError(f"{what} {path} already exists (use --force to replace it)")


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_libc: Any = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2``); False where that is not available."""
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL(None, use_errno=True)
        fn = _libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(a))


def _swap_into(tmp: Path, dest: Path) -> None:
    """Put the complete ``tmp`` at ``dest``, replacing an existing ``dest`` folder."""
    if not dest.exists():
        os.replace(tmp, dest)
        return
    if _exchange(tmp, dest):  # tmp now holds the old output
        shutil.rmtree(tmp, ignore_errors=True)
        return
    # Two renames: a process killed between them leaves the old output parked
    # in .old, where clean_stale_temps puts it back.
    trash = Path(tempfile.mkdtemp(prefix=temp_prefix(dest), suffix=".old", dir=dest.parent))
    os.replace(dest, trash / dest.name)
    os.replace(tmp, dest)
    shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def atomic_dir(dest: Path, force: bool = False, what: str = "output") -> Iterator[Path]:
    """Yield a fresh temporary folder that replaces ``dest`` when the block succeeds.

    Without ``force`` an existing ``dest`` is an error, raised before anything is
    written. With ``force`` the old folder is swapped out only after the new one
    is complete. On any exception (including Ctrl-C) the temporary folder is
    removed and ``dest`` is as it was; a full or read-only disk then raises
    :class:`DiskError` naming ``what``.
    """
    dest = Path(dest)
    refuse_existing(dest, force, what)
    tmp = None
    lock_fd = -1
    created: list[Path] = []
    try:
        created = _make_parents(dest.parent)
        tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(dest), suffix=".tmp", dir=dest.parent))
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700 is for the temporary name only
        lock_fd = os.open(tmp / WRITER_LOCK, os.O_WRONLY | os.O_CREAT, 0o644)
        hold_lock(lock_fd)
        yield tmp
        # The lock file must not travel into the output; the PID in the name
        # still marks the folder as ours until the rename.
        os.unlink(tmp / WRITER_LOCK)
        _swap_into(tmp, dest)
    except BaseException as exc:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        err = _explain(exc, dest.parent, f"{what} {dest.name}") if isinstance(exc, Exception) else None
        if err is not None and err is not exc:
            raise err from None
        raise
    finally:
        if lock_fd >= 0:
            os.close(lock_fd)


#: Name of the lock file a long-running writer holds inside its output folder.
FOLDER_LOCK = ".lock"


@contextlib.contextmanager
def exclusive_folder(folder: Path, what: str) -> Iterator[None]:
    """Hold the flock of ``folder/.lock`` for the block (the folder must exist).

    Two uges processes writing one training run would interleave checkpoints and
    metrics; the second one is refused instead. The lock dies with its process,
    so a killed writer never blocks a rerun.

    Raises:
        UgesError: another live process holds the folder.
    """
    fd = os.open(Path(folder) / FOLDER_LOCK, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        try:
            hold_lock(fd)
        except BlockingIOError:
            raise UgesError(f"{what} {folder} is being written by another uges process; "
                            f"wait for it to finish") from None
        yield
    finally:
        os.close(fd)


def folder_in_use(folder: Path) -> bool:
    """Whether a live process holds ``folder/.lock`` (see :func:`exclusive_folder`)."""
    return (Path(folder) / FOLDER_LOCK).exists() and is_locked(Path(folder) / FOLDER_LOCK)


def safe_rmtree(path: Path, root: Path) -> None:
    """Remove the folder ``path``, refusing anything that is not strictly inside ``root``.

    ``--force`` uses this, so no spelling of a name can make uges delete a folder
    outside the run directory; a symlink is removed as a link, never followed.

    Raises:
        UgesError: ``path`` resolves outside ``root`` (or is ``root`` itself).
    """
    path, root = Path(path), Path(root)
    real_parent = path.parent.resolve()
    real_root = root.resolve()
    if real_parent != real_root and real_root not in real_parent.parents:
        raise UgesError(f"refusing to remove {path}: it is not inside {root}")
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


def file_sha256(path: Path) -> str:
    """``sha256:<hex>`` of a file's bytes (recorded with datasets collected by an agent)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()
