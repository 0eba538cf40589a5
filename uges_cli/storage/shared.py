"""The run directory must be storage every worker sees: a token file proves it.

The driver writes a token (a random value in a hidden file of the run
directory) before any cell starts; a worker that cannot read the same value at
the same path is on another file system, and its cell would train into a
folder nobody else sees. The token is removed when the command ends.
"""

from __future__ import annotations

import contextlib
import os
import socket
import uuid
from pathlib import Path
from typing import Iterator

from uges_cli.storage.atomic import atomic_write_text

TOKEN_PREFIX = ".uges-storage-check-"


@contextlib.contextmanager
def storage_token(run_path: Path) -> Iterator[tuple[str, str]]:
    """Write a token into ``run_path`` for the block; yields ``(path, value)``."""
    value = uuid.uuid4().hex
    path = Path(run_path) / f"{TOKEN_PREFIX}{value[:12]}"
    atomic_write_text(path, value)
    try:
        yield str(path), value
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


def check_token(path: str, value: str) -> str | None:
    """None when this process sees the driver's token, else the one-line problem."""
    try:
        with open(path, encoding="utf-8") as f:
            seen = "a different one" if f.read().strip() != value else None
    except FileNotFoundError:
        seen = "missing"
    except OSError as exc:
        seen = f"unreadable ({exc.strerror or type(exc).__name__})"
    if seen is None:
        return None
    return (f"the run directory {os.path.dirname(path)} is not shared with the worker on {socket.gethostname()} "
            f"(the driver's check file is {seen} there); put --run-dir on storage that every worker "
            f"mounts at the same path (NFS or another shared file system)")
