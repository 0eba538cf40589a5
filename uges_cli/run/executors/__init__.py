"""Where the tasks of a recipe run (``uges run --jobs N --executor local|ray``).

A recipe's tasks are its datasets (each collect entry, each mix output) and its
grid's cells (a training run with its final evaluation): what each is and how
it runs is :mod:`uges_cli.run.tasks`. ``uges run`` puts them in one graph
(:class:`uges_cli.run.graph.TaskGraph`) and hands it to an executor:

- :class:`InProcessExecutor`: one after another in the driver (``--jobs 1``);
- :class:`ProcessExecutor`: ``--jobs N`` at a time in a pool of worker processes on this machine
  (:mod:`.local`);
- :class:`RayExecutor`: Ray tasks on a local instance or a cluster (``--executor ray``: :mod:`.ray_tasks`).

Every task seeds what it draws from and sets its own torch threads, so the
results are the same bit for bit whichever executor runs it, in which process,
and however many run at a time.
"""

from __future__ import annotations

import os

from uges_cli.errors import UsageError
from uges_cli.run.executors.base import Executor, InProcessExecutor, OnMessage
from uges_cli.run.executors.local import ProcessExecutor

EXECUTORS = ("local", "ray")


def available_cores() -> int:
    """CPU cores this process may use (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def auto_jobs(threads: int) -> int:
    """``--jobs 0``: as many cells at a time as the cores hold at ``threads`` each."""
    return max(1, available_cores() // max(1, threads))


def make_executor(kind: str = "local", jobs: int = 0, threads: int = 1, address: str | None = None) -> Executor:
    """The executor for ``--executor kind --jobs jobs [--address address]``.

    Args:
        kind: ``local`` or ``ray``.
        jobs: cells at a time (0: :func:`auto_jobs`); with ray and no address, the
            local instance gets ``jobs x threads`` CPUs.
        threads: torch threads per cell (resolved: never 0).
        address: a Ray cluster (``auto`` or ``HOST:PORT``); ray only.

    Raises:
        UsageError: an unknown kind, a negative job count, an address without ray.
    """
    if kind not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")
    if jobs < 0:
        raise UsageError(f"--jobs must be 0 (one per free core) or more, got {jobs}")
    if threads < 1:
        raise UsageError(f"threads per cell must be 1 or more, got {threads}")
    if address is not None and kind != "ray":
        raise UsageError("--address is the Ray cluster to run on: use it with --executor ray")
    if address is not None and not address.strip():
        raise UsageError("--address must be auto or HOST:PORT")
    if address is not None and jobs:
        raise UsageError("--jobs sizes the local Ray instance; on a cluster (--address) Ray runs as many "
                         "cells at a time as its nodes' CPUs and GPUs hold")
    jobs = jobs or auto_jobs(threads)
    if kind == "ray":
        from uges_cli.run.executors.ray_tasks import RayExecutor, require_ray

        require_ray()  # a missing extra is refused before anything starts
        return RayExecutor(jobs, threads, address)
    return InProcessExecutor(threads) if jobs == 1 else ProcessExecutor(jobs, threads)


__all__ = ["Executor", "OnMessage", "InProcessExecutor", "ProcessExecutor", "make_executor", "auto_jobs", "available_cores", "EXECUTORS"]
