"""Atomic file-system writes: build under a temporary name, then rename.

Every output uges makes goes through these helpers, so an interrupted command
leaves either the complete result or nothing, and a refused overwrite leaves
the existing result untouched.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

from uges_cli.errors import UgesError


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


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_save(path: Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)`` to write a file, then move it to ``path`` atomically.

    For writers that want a file name rather than a stream, such as ``torch.save``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` atomically."""
    atomic_write_text(path, to_json(data))


def refuse_existing(path: Path, force: bool, what: str = "output") -> None:
    """Raise a clear error if ``path`` exists and ``force`` is not set."""
    if Path(path).exists() and not force:
        raise UgesError(f"{what} {path} already exists (use --force to replace it)")


@contextlib.contextmanager
def atomic_dir(dest: Path, force: bool = False, what: str = "output") -> Iterator[Path]:
    """Yield a fresh temporary folder that replaces ``dest`` when the block succeeds.

    Without ``force`` an existing ``dest`` is an error, raised before anything is
    written. With ``force`` the old folder is swapped out only after the new one
    is complete. On any exception (including Ctrl-C) the temporary folder is
    removed and ``dest`` is as it was.
    """
    dest = Path(dest)
    refuse_existing(dest, force, what)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".old", dir=dest.parent))
            os.replace(dest, trash / dest.name)
            os.replace(tmp, dest)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
