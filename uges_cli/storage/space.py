"""Writes that meet a full disk, a quota or a read-only folder: say so in one line.

* :func:`guard_writes` / :func:`disk_error` turn ENOSPC, EDQUOT, EROFS, EACCES...
  (as OSError, or inside the RuntimeError of torch's and HDF5's C writers) into a
  :class:`~uges_cli.errors.DiskError`: "no space left on device while writing
  dataset mix-v0; nothing was kept".
* libhdf5 cannot recover from a failed write: its next flush or close crashes
  the process (h5py issue #914, still true with HDF5 2.0). :func:`reserve_space`
  allocates the disk blocks a write will need before HDF5 touches the file, so a
  full disk is an ordinary, catchable error.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
from pathlib import Path
from typing import Any, Iterator

from uges_cli.errors import DiskError

#: errno values that mean "this folder cannot take the write", and how to say it.
WRITE_FAILURES = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large for the file system",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}


# --------------------------------------------------------------------------- failures


def write_failure(exc: BaseException) -> str | None:
    """How to say ``exc`` if it is a full, read-only or forbidden destination, else None.

    Recognises OSError by errno and the RuntimeError that torch's and HDF5's C
    writers raise, which carry the errno only in their text.
    """
    seen = 0
    while exc is not None and seen < 8:  # torch chains the OSError of a file object as __context__
        if isinstance(exc, OSError) and exc.errno in WRITE_FAILURES:
            return WRITE_FAILURES[exc.errno]
        if isinstance(exc, RuntimeError):
            text = str(exc)
            for code, reason in WRITE_FAILURES.items():
                if os.strerror(code) in text or f"errno = {code}," in text:
                    return reason
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def disk_error(exc: BaseException, what: str) -> DiskError | None:
    """The one-line :class:`DiskError` for ``exc`` while writing ``what``, or None for other errors."""
    if isinstance(exc, DiskError):
        return exc
    reason = write_failure(exc)
    if reason is None:
        return None
    where = ""
    if reason not in (WRITE_FAILURES[errno.ENOSPC], WRITE_FAILURES[errno.EDQUOT]):
        filename = getattr(exc, "filename", None)
        if filename:
            where = f" ({Path(filename).parent if Path(filename).name.startswith('.') else filename})"
    err = DiskError(f"{reason}{where} while writing {what}; nothing was kept")
    err.reason = reason  # type: ignore[attr-defined]  (callers that rephrase the message)
    return err


@contextlib.contextmanager
def guard_writes(what: str) -> Iterator[None]:
    """Turn a full disk, quota or read-only folder raised in the block into a :class:`DiskError`.

    Use it outside the code that removes the partial output, so the message's
    "nothing was kept" is true when it is printed.
    """
    try:
        yield
    except (OSError, RuntimeError) as exc:
        err = disk_error(exc, what)
        if err is None or err is exc:
            raise
        raise err from None


# --------------------------------------------------------------------------- space


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the file system holding ``path``."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


_FALLOC_FL_KEEP_SIZE = 0x01
_FALLOC_FL_PUNCH_HOLE = 0x02
_libc: Any = None


def _fallocate(fd: int, mode: int, offset: int, length: int) -> None:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
        _libc.fallocate.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_longlong, ctypes.c_longlong]
    if _libc.fallocate(fd, mode, offset, length) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))


def reserve_space(file: Path, nbytes: int, what: str) -> None:
    """Give ``file`` disk blocks for ``nbytes`` more than it holds, without changing its size.

    Call before handing ``file`` to a writer that cannot survive a failed write
    (libhdf5). On Linux the blocks are allocated for real (``fallocate`` with
    ``KEEP_SIZE``, which also charges quotas), so the writer's appends cannot run
    out of room; elsewhere the free space is checked instead. Blocks left over
    when the file is complete are given back by :func:`release_reserve`.

    Raises:
        DiskError: the file system (or the quota) cannot take ``nbytes`` more.
    """
    file = Path(file)
    size = file.stat().st_size if file.exists() else 0
    try:
        fd = os.open(file, os.O_WRONLY | os.O_CREAT, 0o644)
    except OSError as exc:
        raise disk_error(exc, what) or exc from None
    try:
        # From the end of the file: HDF5 appends, and any hole it leaves (ftruncate
        # past its last write) lies in blocks an earlier reservation allocated.
        _fallocate(fd, _FALLOC_FL_KEEP_SIZE, size, nbytes)
        return
    except (OSError, AttributeError) as exc:
        if isinstance(exc, OSError) and exc.errno in WRITE_FAILURES:
            release_reserve(file)  # some file systems keep the blocks of a failed fallocate
            raise _no_space(
                f"no space left on device while writing {what} (it needs about {_mib(nbytes)} more, "
                f"{_mib(free_bytes(file))} free); nothing was kept"
            ) from None
    finally:
        os.close(fd)
    # fallocate unsupported (not Linux, or a file system without it): check instead.
    if free_bytes(file) < nbytes:
        raise _no_space(
            f"no space left on device while writing {what} (it needs about {_mib(nbytes)}, "
            f"{_mib(free_bytes(file))} free); nothing was kept"
        )


def _no_space(message: str) -> DiskError:
    err = DiskError(message)
    err.reason = WRITE_FAILURES[errno.ENOSPC]  # type: ignore[attr-defined]
    return err


def release_reserve(file: Path) -> None:
    """Give back the blocks :func:`reserve_space` allocated past the end of ``file``."""
    file = Path(file)
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(file, os.O_WRONLY)
        try:
            size = os.fstat(fd).st_size
            _fallocate(fd, _FALLOC_FL_PUNCH_HOLE | _FALLOC_FL_KEEP_SIZE, size, 2**62 - size)
        finally:
            os.close(fd)


def hdf5_room(raw_bytes: int, episodes: int) -> int:
    """Bytes to reserve before HDF5 writes ``episodes`` episodes of ``raw_bytes`` array data.

    Minari's layout costs about 20 KiB of HDF5 headers per episode (groups, five
    datasets, attributes, the ``is_success`` and env infos) and about 2.6 KiB more
    for each label uges keeps in infos (up to three: 31 KiB measured for a mix's
    human episode of 60 steps), more with chunked image datasets; the margins below
    keep a reservation above what HDF5 really appends.
    """
    return int(raw_bytes * 1.25) + 40 * 2**10 * episodes + 2**20


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"
