"""Tasks (datasets and cells) on warm Ray actors: on a local Ray instance, or on an existing Ray cluster (``--address``).

Ray is an optional extra (``pip install "uges[ray]"``), imported only here. The
tasks run on long-lived actors, *slots* (:mod:`.ray_slots`), that import uges
and torch once and then run one task after another, as the ``--jobs`` pool's
workers do. A slot declares what its tasks use (CPUs = their torch threads, one
GPU when they train on cuda), so Ray packs as many on each node as fit; the
driver hands a task to an idle slot of its shape as soon as what it reads is
complete (:class:`uges_cli.run.graph.TaskGraph`), and collects the slots'
messages. Without an address, the command starts a private Ray instance sized
``jobs x threads`` CPUs (no dashboard, no usage statistics, no monitors, a
small object store: :mod:`.ray_local`) while the first dataset is made in a
process forked from this one (:class:`.base.ForkedHeadStart`), starts its
slots as soon as it is up (they warm up one after another; a dataset that is
ready before a slot is warm for it is made in a thread of this process) and
shuts it all down at the end. With one, it connects
to that cluster, asks for slots as the ready tasks need them (an autoscaler
sees the demand), gives them back when no task left needs their shape, and
leaves the cluster running.

Every node's workers must see the run directory at the same path: before the
first cell, one probe task per node reads the driver's token (see
:mod:`uges_cli.run.executors.storage`), and each task checks it again when it starts.
A task whose slot dies (its process or node lost) goes to a fresh slot,
resuming from its last checkpoint, to the same result.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from typing import Any

from uges_cli.errors import UgesError
from uges_cli.run.executors.base import Executor, ForkedHeadStart, HeadStart, OnMessage
from uges_cli.run.executors.cell import one_line
from uges_cli.run.executors.ray_local import QUIET, LocalInstance
from uges_cli.run.executors.ray_slots import STOP_GRACE_S, SlotPool, shape_of
from uges_cli.run.executors.storage import check_token
from uges_cli.run.executors.tasks import DatasetTask

MISSING = 'the ray executor needs Ray, an optional extra: pip install "uges[ray]"'
#: Seconds to wait for the storage probes. A probe needs a fresh worker process that imports uges
#: (torch included); on a busy cluster, or a small machine under load, that took over 120 s.
PROBE_TIMEOUT_S = 300
#: Seconds between the driver's looks at the slots' messages (a task that ends wakes it at once).
POLL_S = 0.5
#: The same while a task runs in the driver's thread (its messages wait in a queue there).
HEAD_POLL_S = 0.2


def require_ray() -> None:
    """A one-line error naming the extra when Ray is not installed (without importing it: a second or so)."""
    import importlib.util

    try:
        found = importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise UgesError(MISSING)


def import_ray() -> Any:
    """Ray, or a one-line error naming the extra."""
    try:
        import ray
    except ImportError:
        raise UgesError(MISSING) from None
    return ray


class RayExecutor(Executor):
    """Tasks on warm Ray actors (see the module docstring)."""

    name = "ray"

    def __init__(self, jobs: int, threads: int, address: str | None = None):
        self.jobs = jobs
        self.threads = threads
        self.address = address
        self.ray: Any = None
        self._owns_connection = False
        self._instance: LocalInstance | None = None
        self._local = False
        self.startup_s = 0.0
        self.cpus = 0
        self.pool: SlotPool | None = None

    def __enter__(self) -> "RayExecutor":
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # Ray runs its workers at nice 15 by default; the cells are this command's work, and serial
        # or --jobs cells run at normal priority, so a local instance's workers do too.
        os.environ.setdefault("RAY_worker_niceness", "0")
        # A private local instance starts in run(), while the first dataset starts in this process;
        # a cluster is reached here, before anything is written (its storage is checked next).
        # Importing Ray takes a second: for a private instance that happens in run() too.
        connected = "ray" in sys.modules and import_ray().is_initialized()
        self._local = not connected and not self.address
        if not self._local:
            self._connect()
        return self

    def _connect(self) -> None:
        """Start the local instance or reach the cluster (nothing when this process is connected already)."""
        t0 = time.perf_counter()
        ray = self.ray = import_ray()
        if not ray.is_initialized():
            try:
                if self.address:
                    ray.init(address=self.address, include_dashboard=False, **QUIET)
                else:
                    self._instance = LocalInstance(ray, self.jobs * self.threads)
                    self._instance.start()
            except Exception as exc:
                where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
                why = one_line(exc).removeprefix("unexpected ")
                raise UgesError(f"could not start or reach {where} ({why})") from None
            self._owns_connection = True
        self.startup_s = time.perf_counter() - t0
        self.cpus = int(ray.cluster_resources().get("CPU", 0))

    def __exit__(self, *exc: object) -> None:
        if self._owns_connection and self.ray is not None:
            if self._instance is not None:  # the instance this command started: ended
                self._instance.stop()
            else:  # a cluster: only disconnected
                self.ray.shutdown()
        self._owns_connection = False
        self._instance = None

    def describe_plan(self) -> str:
        where = (f"the Ray cluster at {self.address}" if self.address
                 else f"a local Ray instance of {self.jobs * self.threads} CPUs")
        return f"warm Ray actors of {self.threads} CPU(s) each on {where}"

    def describe(self) -> str:
        warm = self.pool.warm_s if self.pool is not None else []
        slots = f"; {len(warm)} actor(s) warmed up in {max(warm):.1f}s at most" if warm else ""
        return f"ray: {self.describe_plan()} ({self.cpus} CPUs seen, started in {self.startup_s:.1f}s{slots})"

    def storage_token_needed(self) -> bool:
        # A private instance's workers run on this machine: they see the run directory by construction.
        return not self._local

    def check_storage(self, token: tuple[str, str]) -> None:
        ray = self.ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(_probe)
        nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]
        on = [NodeAffinitySchedulingStrategy(n["NodeID"], soft=False) for n in nodes]
        refs = [probe.options(num_cpus=0, scheduling_strategy=node).remote(*token) for node in on]
        try:
            problems = ray.get(refs, timeout=PROBE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise UgesError(f"the Ray workers did not answer the run-directory check within {PROBE_TIMEOUT_S}s") from None
        for problem in problems:
            if problem:
                raise UgesError(problem)

    def run(self, graph: Any, on_message: OnMessage) -> None:
        # The first dataset works while the local instance starts, in a fork (Ray's start would share this
        # process's Python lock with it) where this process has never imported Ray (as a `uges` command has
        # not): a fork of a process that has run Ray before can crash (seen as SIGSEGV). Else in a thread.
        head = None
        if self._local:
            head = (HeadStart if "ray" in sys.modules else ForkedHeadStart).begin(graph)
        try:
            self._connect()
        except BaseException:
            if head is not None:  # the driver's own task ends (complete, failed, or interrupted) before the error goes up
                head.stop()
            raise
        self._run(graph, on_message, head)

    def _run(self, graph: Any, on_message: OnMessage, head: HeadStart | ForkedHeadStart | None) -> None:
        ray = self.ray
        pool = self.pool = SlotPool(ray, self._local, on_message)
        try:
            while not graph.done and not graph.stopped:
                if head is not None and head.pump(graph, on_message):
                    head = None
                self._take(graph, pool, head)
                if head is None and self._local:
                    head = self._head_while_cold(pool)
                pool.size(*self._demand(graph, pool, head))
                pool.assign()
                refs = pool.refs()
                if not refs and head is None:
                    break  # nothing runs, nothing warms up and nothing is ready: the graph is done
                if refs:
                    ready, _ = ray.wait(refs, num_returns=1, timeout=POLL_S if head is None else HEAD_POLL_S)
                    if ready:  # everything else that is ready too, in one pass
                        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
                else:
                    ready = []
                    head.wait(HEAD_POLL_S)
                pool.drain()
                pool.collect(ready, graph.finish)
            if graph.stopped:  # a dataset failed: stop what runs on Ray; the driver's own task ends first
                pool.stop_all(STOP_GRACE_S)
                if head is not None:
                    head.wait()
                    head.pump(graph, on_message)
        except BaseException:  # Ctrl-C, or the driver's own failure: the tasks on Ray unwind, then their slots end
            if head is not None:
                head.stop()
            pool.stop_all(STOP_GRACE_S)
            raise
        finally:
            pool.stop_all()

    @staticmethod
    def _head_while_cold(pool: SlotPool) -> HeadStart | None:
        """The oldest waiting dataset task, started in the driver, when no warm slot is free for it.

        On this command's own instance the slots warm up one after another for
        seconds; a collection or mix that is ready meanwhile runs here, as the
        first dataset did, instead of waiting (the driver holds one of the
        instance's task places while it does: see :meth:`_take`). Cells always
        run on Ray. It runs in a thread: a fork of a process connected to Ray
        can crash when it frees one of Ray's objects (seen as SIGSEGV), and
        the driver's own thread only polls by then.
        """
        for task in pool.waiting:
            if isinstance(task, DatasetTask) and pool.warm_idle(shape_of(task)) is None:
                pool.waiting.remove(task)
                return HeadStart.start(task)
        return None

    def _take(self, graph: Any, pool: SlotPool, head: HeadStart | ForkedHeadStart | None) -> None:
        """Take ready tasks from the graph for the slots.

        A private instance takes one per free slot, when it is free, so the
        graph's priorities hold (the driver's own task holds a slot); a cluster
        takes every ready task and asks for slots for them.
        """
        free = self.jobs - (head is not None) - pool.busy() - len(pool.waiting) if self._local else None
        while free is None or free > 0:
            task = graph.next_ready()
            if task is None:
                return
            why = pool.never_fits(shape_of(task))
            if why is not None:
                pool.fail(task, getattr(task, "kind", "train"), f"{task.name} cannot run on Ray: {why}", graph.finish)
                continue
            pool.waiting.append(task)
            if free is not None:
                free -= 1

    def _demand(self, graph: Any, pool: SlotPool, head: HeadStart | ForkedHeadStart | None) -> tuple[Counter, Counter]:
        """Slots of each shape the run needs now (for tasks waiting and running), and wants (warm, ahead).

        A private instance wants one per task left (as many as it holds: they
        start at once and warm up while the first dataset is made here); a
        cluster is asked only for what the tasks taken from the graph need.
        """
        need = Counter([shape_of(t) for t in pool.waiting] + [s.shape for s in pool.slots if s.task is not None])
        if not self._local:
            return need, need
        mine = None if head is None else head.task.index
        return need, Counter(shape_of(t) for i, t in graph.tasks.items() if i not in graph.outcomes and i != mine)


def _probe(path: str, value: str) -> str | None:
    """On one node: whether it sees the driver's token."""
    return check_token(path, value)


__all__ = ["RayExecutor", "import_ray", "require_ray"]
