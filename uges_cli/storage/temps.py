"""Temporary outputs named after their writer, and the removal of those whose writer died.

Temporary names carry the writer's host, PID and process start time
(``.NAME.HOST-PID-START.XXXXXXXX.tmp``), and the writer holds an ``flock`` on
them (a temporary folder: on its ``.uges-writer.lock``); :func:`clean_stale_temps`
removes those whose writer is gone and never one that a live process holds.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
import shutil
import socket
from pathlib import Path

#: Suffixes of temporary outputs: ``.tmp`` is being built, ``.old`` is a replaced output being removed.
TEMP_KINDS = ("tmp", "old")
#: Inside a temporary folder: the file whose flock says its writer is alive.
WRITER_LOCK = ".uges-writer.lock"


# --------------------------------------------------------------------------- temporary names


def _process_start(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot), None if it is gone or a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        if not Path("/proc/self/stat").exists():  # no procfs: fall back to signal 0
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return None
            except PermissionError:
                return 0
            return 0
        return None
    fields = stat.rsplit(")", 1)[1].split()
    if fields[0] == "Z":
        return None
    return int(fields[19])


def _host_tag() -> str:
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:6]


def writer_token() -> str:
    """``HOST-PID-START`` of this process, as it appears in its temporary names."""
    pid = os.getpid()
    return f"{_host_tag()}-{pid}-{_process_start(pid) or 0}"


_TEMP_RE = re.compile(
    r"^\.(?P<name>.+)\.(?P<host>[0-9a-f]{6})-(?P<pid>\d+)-(?P<start>\d+)\.[A-Za-z0-9_]+\.(?P<kind>tmp|old)$"
)


def temp_prefix(final: Path) -> str:
    """The prefix of a temporary sibling of ``final``: ``.NAME.HOST-PID-START.``."""
    return f".{Path(final).name}.{writer_token()}."


def hold_lock(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def is_locked(path: Path) -> bool:
    """Whether a live process holds the flock of temporary output ``path``."""
    target = path / WRITER_LOCK if path.is_dir() else path
    try:
        fd = os.open(target, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops a lock we took
    return False


def writer_is_alive(token_host: str, pid: int, start: int) -> bool:
    """Whether the process that wrote a temporary name may still be running.

    A name from another host counts as alive: its PID means nothing here.
    """
    if token_host != _host_tag():
        return True
    now = _process_start(pid)
    return now is not None and (start == 0 or now == 0 or now == start)


def clean_stale_temps(root: Path, max_depth: int = 4) -> list[Path]:
    """Remove temporary outputs under ``root`` left by processes that are gone.

    A temporary output (``.NAME.HOST-PID-START.XXXX.tmp`` or ``.old``) is removed
    only when its writer's process is dead (or its PID now belongs to a process
    started later) and nobody holds its flock; one from another host is left
    alone. When a process died while swapping a replaced output out (``dest``
    gone, the old one parked in ``.old``), the old one is put back, so the
    interrupted command changed nothing.

    Returns:
        The paths removed or restored.
    """
    root = Path(root)
    done: list[Path] = []
    if not root.is_dir():
        return done
    base_depth = len(root.parts)
    for folder, dirs, files in os.walk(root):
        here = Path(folder)
        depth = len(here.parts) - base_depth
        for name in list(dirs) + files:
            m = _TEMP_RE.match(name)
            if m is None:
                continue
            if name in dirs:
                dirs.remove(name)  # never walk into a temporary folder
            path = here / name
            if writer_is_alive(m["host"], int(m["pid"]), int(m["start"])) or is_locked(path):
                continue
            dest = here / m["name"]
            if m["kind"] == "old" and not dest.exists() and (path / m["name"]).exists():
                os.replace(path / m["name"], dest)
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
            done.append(path)
        # Datasets' data/ folders and checkpoints hold no temporary folders of ours deeper down.
        if depth >= max_depth:
            dirs[:] = []
        else:
            dirs[:] = [d for d in dirs if not d.startswith(".")]
    return done
