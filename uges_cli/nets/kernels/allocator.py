"""glibc malloc settings for training processes: keep freed memory instead of returning it each step.

A gradient step allocates and frees the same temporaries (activations,
gradients, the quantile loss's pairwise terms) every time. With glibc's
defaults, freed blocks at the top of the heap beyond the trim threshold go
back to the kernel, and blocks above the (dynamic) mmap threshold are mapped
and unmapped per allocation, so the next step faults every page in again
(``bench/bench_allocator.py`` counts them).
Fixing both thresholds keeps that memory in the process for the next step.
Only where the allocation happens changes, never what is computed: torch
aligns its CPU buffers to 64 bytes whatever malloc returns, so results are
identical bit for bit.

Training on vector observations (discrete CQL on state, CQL-SAC, the online
QR-DQN agent) applies them when it builds its learner; image critics do not,
as their steps measured slower with them (the benchmark shows both). The
settings hold for the rest of the process.

Large arrays (a dataset's observations) are above the fixed mmap threshold
and still go straight back to the kernel when freed. The settings are left
alone where the user tuned malloc (``MALLOC_TRIM_THRESHOLD_`` and the like, or
``GLIBC_TUNABLES``) and on C libraries other than glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Mapping

#: Blocks of at least this many bytes are mapped on their own (and unmapped when freed).
MMAP_THRESHOLD = 64 * 1024**2
#: Free memory at the top of the heap kept for reuse, up to this many bytes.
TRIM_THRESHOLD = 512 * 1024**2

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3

_applied: bool | None = None


#: glibc's environment variables for the settings uges would change.
USER_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")


def user_tuned_malloc(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether the environment sets glibc's trim or mmap behaviour itself (then uges leaves it)."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    # MALLOC_TRIM_THRESHOLD_ is glibc.malloc.trim_threshold in GLIBC_TUNABLES, and so on.
    return any(k in environ or f"glibc.malloc.{k[len('MALLOC_'):-1].lower()}" in tunables for k in USER_SETTINGS)


def keep_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (once); True if they are set.

    A no-op returning False off Linux, on another C library, or where
    the user tuned malloc.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or user_tuned_malloc():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: musl has mallopt as a stub that ignores everything
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied


__all__ = ["keep_freed_memory", "user_tuned_malloc", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]
