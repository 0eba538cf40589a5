"""Tasks (datasets and cells) as Ray tasks: on a local Ray instance, or on an existing Ray cluster (``--address``).

Ray is an optional extra (``pip install "uges[ray]"``), imported only here. Each
task declares what it uses (CPUs = its torch threads, one GPU when it trains on
cuda), so Ray packs as many on each node as fit; the driver submits a task as
soon as what it reads is complete (:class:`uges_cli.grid_order.TaskGraph`).
Without an address, the command starts a private Ray instance sized ``jobs x
threads`` CPUs (no dashboard, no usage statistics, a small object store) and
shuts it down at the end; with one, it connects to that cluster and leaves it
running.

A task sends its messages to a small inbox actor without waiting for them:
a Ray task that blocks in ``ray.get`` lends its CPU back to Ray, which then
starts another task (and a fresh worker process for it) on the same core. The
driver collects the messages in one call per poll, and counts them, so that no
message of a finished task is lost.

Every node's workers must see the run directory at the same path: before the
first cell, one probe task per node reads the driver's token (see
:mod:`uges_cli.commands.executors.storage`), and each cell checks it again when it starts.
A cell whose worker dies (a node lost) is retried by Ray, resuming from its last
checkpoint, to the same result.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import time
import uuid
from collections import defaultdict
from typing import Any

from uges_cli.errors import UgesError
from uges_cli.commands.executors.base import Executor, HeadStart, OnMessage
from uges_cli.commands.executors.cell import CellMessage, CellOutcome, one_line
from uges_cli.commands.executors.storage import check_token
from uges_cli.commands.executors.tasks import WARM_MODULES, run_task

MISSING = 'the ray executor needs Ray, an optional extra: pip install "uges[ray]"'
#: Ray re-runs a cell whose worker process or node died this many times.
RETRIES_ON_WORKER_DEATH = 2
#: Seconds to wait for the storage probes. A probe needs a fresh worker process that imports uges
#: (torch included); on a busy cluster, or a small machine under load, that took over 120 s.
PROBE_TIMEOUT_S = 300
#: Seconds between the driver's looks at the inbox (a finished task wakes it at once).
POLL_S = 0.5
#: The same while a task runs in the driver's thread (its messages wait in a queue there).
HEAD_POLL_S = 0.2
#: Seconds the driver waits for the last messages of a finished task before it goes on without them.
LATE_MESSAGES_S = 30
#: Bytes of object store for a local instance (Ray's minimum is 75 MiB).
LOCAL_OBJECT_STORE = 128 * 1024**2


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
    """Cells as Ray tasks (see the module docstring)."""

    name = "ray"

    def __init__(self, jobs: int, threads: int, address: str | None = None):
        self.jobs = jobs
        self.threads = threads
        self.address = address
        self.ray: Any = None
        self._owns_connection = False
        self._local = False
        self.startup_s = 0.0
        self.cpus = 0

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
            quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
            try:
                if self.address:
                    ray.init(address=self.address, **quiet)
                else:  # the tasks exchange only small messages: a small object store is enough
                    ray.init(num_cpus=self.jobs * self.threads, object_store_memory=LOCAL_OBJECT_STORE, **quiet)
            except Exception as exc:
                where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
                why = one_line(exc).removeprefix("unexpected ")
                raise UgesError(f"could not start or reach {where} ({why})") from None
            self._owns_connection = True
        self.startup_s = time.perf_counter() - t0
        self.cpus = int(ray.cluster_resources().get("CPU", 0))

    def __exit__(self, *exc: object) -> None:
        if self._owns_connection and self.ray is not None:
            self.ray.shutdown()  # stops the instance this command started; only disconnects from a cluster
        self._owns_connection = False

    def describe_plan(self) -> str:
        where = (f"the Ray cluster at {self.address}" if self.address
                 else f"a local Ray instance of {self.jobs * self.threads} CPUs")
        return f"Ray tasks of {self.threads} CPU(s) each on {where}"

    def describe(self) -> str:
        return f"ray: {self.describe_plan()} ({self.cpus} CPUs seen, started in {self.startup_s:.1f}s)"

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
        head = HeadStart.begin(graph) if self._local else None  # works while the local instance starts
        try:
            self._connect()
            self._run(graph, on_message, head)
        except KeyboardInterrupt:
            raise
        except BaseException:
            if head is not None:
                head.thread.join()  # the driver's own task ends (complete, or failed cleanly) before the error goes up
            raise

    def _run(self, graph: Any, on_message: OnMessage, head: HeadStart | None) -> None:
        ray = self.ray
        inbox = ray.remote(_inbox_class()).options(num_cpus=0, name=f"uges-inbox-{uuid.uuid4().hex[:8]}").remote()
        remote_task = ray.remote(_ray_task)
        refs: dict[Any, Any] = {}  # submitted, not yet returned: ref -> task
        got: dict[str, int] = defaultdict(int)  # messages received per attempt
        returned: dict[int, tuple[CellOutcome, str, int, float]] = {}  # waiting for their last messages
        last_step: dict[int, str] = {}

        def submit_ready() -> None:
            # A private instance gets a task per free slot, so the graph's priorities hold; a cluster
            # gets every ready task and packs them onto its nodes itself.
            cap = self.jobs - (head is not None) if self._local else None
            while cap is None or len(refs) < cap:
                t = graph.next_ready()
                if t is None:
                    return
                ref = remote_task.options(num_cpus=t.threads, num_gpus=t.gpus, max_retries=RETRIES_ON_WORKER_DEATH,
                                          name=f"uges-{t.name}").remote(t, inbox)
                refs[ref] = t
                last_step[t.index] = getattr(t, "kind", "train")

        try:
            while not graph.done and not graph.stopped:
                if head is not None and head.pump(graph, on_message):
                    head = None
                submit_ready()
                if refs:
                    ready, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S if head is None else HEAD_POLL_S)
                elif head is not None or returned:
                    ready = []
                    time.sleep(HEAD_POLL_S)
                else:
                    break  # nothing runs and nothing is ready: the graph is done
                for attempt, fields in ray.get(inbox.drain.remote()):
                    got[attempt] += 1
                    msg = CellMessage(**fields)
                    if msg.kind == "step":
                        last_step[msg.cell] = msg.step
                    on_message(msg)
                for ref in ready:
                    task = refs.pop(ref)
                    try:
                        out, attempt, sent = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker or its node died, retries spent
                        error = f"the Ray task failed ({_ray_error(exc)}); rerun to resume it"
                        msg = CellMessage(task.index, "step", last_step[task.index], "failed", error)
                        on_message(msg)
                        graph.finish(task.index, CellOutcome(task.index, error, msg.step, [msg]))
                        continue
                    returned[task.index] = (out, attempt, sent, time.monotonic())
                for index, (out, attempt, sent, at) in list(returned.items()):
                    if got[attempt] >= sent or time.monotonic() - at > LATE_MESSAGES_S:
                        del returned[index]
                        graph.finish(index, out)
            if graph.stopped:  # a dataset failed: stop what runs on Ray; the driver's own task ends first
                for ref in refs:
                    ray.cancel(ref, force=True)
                if head is not None:
                    head.thread.join()
                    head.pump(graph, on_message)
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
        finally:
            ray.kill(inbox)


def _inbox_class() -> type:
    """The driver's mailbox, a Ray actor: tasks put messages without waiting, the driver drains them.

    Made here so that Ray ships the class by value: the actor's process then
    imports neither uges nor torch (the messages reach it as plain dicts).
    """

    class Inbox:
        def __init__(self) -> None:
            self.items: list = []

        def put(self, attempt: str, fields: dict) -> None:
            self.items.append((attempt, fields))

        def drain(self) -> list:
            items, self.items = self.items, []
            return items

    return Inbox


def _ray_error(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _probe(path: str, value: str) -> str | None:
    """On one node: whether it sees the driver's token."""
    return check_token(path, value)


def _ray_task(task: Any, inbox: Any) -> tuple[CellOutcome, str, int]:
    """One task inside a Ray worker: ``(outcome, attempt id, messages sent)``.

    Messages go to the inbox without ``ray.get`` (see the module docstring); the
    count lets the driver wait for the last of them, and the attempt id keeps a
    retried task's count apart from its first attempt's.
    """
    for name in WARM_MODULES:  # a worker's first task imports what later tasks use (cells load torch's compiler)
        try:
            importlib.import_module(name)
        except Exception:
            pass
    attempt = uuid.uuid4().hex
    sent = [0]

    def emit(msg: CellMessage) -> None:
        sent[0] += 1
        inbox.put.remote(attempt, dict(vars(msg)))

    return run_task(task, emit), attempt, sent[0]


__all__ = ["RayExecutor", "import_ray", "require_ray"]
