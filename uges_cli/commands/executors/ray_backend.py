"""Cells as Ray tasks: on a local Ray instance, or on an existing Ray cluster (``--address``).

Ray is an optional extra (``pip install "uges[ray]"``), imported only here. Each
cell is one task that declares what it uses (CPUs = its torch threads, one GPU
when it trains on cuda), so Ray packs as many cells on each node as fit. Without
an address, the command starts a private Ray instance sized ``jobs x threads``
CPUs (no dashboard, no usage statistics) and shuts it down at the end; with one,
it connects to that cluster and leaves it running.

Every node's workers must see the run directory at the same path: before the
first cell, one probe task per node reads the driver's token (see
:mod:`uges_cli.commands.executors.storage`), and each cell checks it again when it starts.
A cell whose worker dies (a node lost) is retried by Ray, resuming from its last
checkpoint, to the same result.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from uges_cli.errors import UgesError
from uges_cli.commands.executors.base import Executor, OnMessage
from uges_cli.commands.executors.cell import CellMessage, CellOutcome, CellTask, one_line, run_cell
from uges_cli.commands.executors.storage import check_token

MISSING = 'the ray executor needs Ray, an optional extra: pip install "uges[ray]"'
#: Ray re-runs a cell whose worker process or node died this many times.
RETRIES_ON_WORKER_DEATH = 2
#: Seconds to wait for the storage probes (a busy cluster may take a while to schedule them).
PROBE_TIMEOUT_S = 120
POLL_S = 0.2
#: Bytes of object store for a local instance (Ray's minimum is 75 MiB).
LOCAL_OBJECT_STORE = 128 * 1024**2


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
        self.startup_s = 0.0
        self.cpus = 0

    def __enter__(self) -> "RayExecutor":
        import time

        ray = self.ray = import_ray()
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # Ray runs its workers at nice 15 by default; the cells are this command's work, and serial
        # or --jobs cells run at normal priority, so a local instance's workers do too.
        os.environ.setdefault("RAY_worker_niceness", "0")
        t0 = time.perf_counter()
        if not ray.is_initialized():
            quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
            try:
                if self.address:
                    ray.init(address=self.address, **quiet)
                else:  # the cells exchange only small messages: a small object store is enough
                    ray.init(num_cpus=self.jobs * self.threads, object_store_memory=LOCAL_OBJECT_STORE, **quiet)
            except Exception as exc:
                where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
                why = one_line(exc).removeprefix("unexpected ")
                raise UgesError(f"could not start or reach {where} ({why})") from None
            self._owns_connection = True
        self.startup_s = time.perf_counter() - t0
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        return self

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
        return True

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

    def run(self, tasks: list[CellTask], on_message: OnMessage) -> list[CellOutcome]:
        ray = self.ray
        from ray.util.queue import Empty, Queue

        inbox = Queue(actor_options={"num_cpus": 0})
        remote_cell = ray.remote(_ray_cell)
        refs = {
            remote_cell.options(num_cpus=t.threads, num_gpus=t.gpus, max_retries=RETRIES_ON_WORKER_DEATH,
                                name=f"uges-cell-{t.name}").remote(t, inbox): t
            for t in tasks
        }
        outcomes: dict[int, CellOutcome] = {}
        last_step = {t.index: "train" for t in tasks}

        def drain() -> None:
            while True:
                try:
                    msg = inbox.get_nowait()
                except Empty:
                    return
                if msg.kind == "step":
                    last_step[msg.cell] = msg.step
                on_message(msg)

        try:
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
                drain()
                for ref in ready:
                    task = refs[ref]
                    try:
                        outcomes[task.index] = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker or its node died, retries spent
                        error = f"the Ray task failed ({_ray_error(exc)}); rerun to resume the cell"
                        msg = CellMessage(task.index, "step", last_step[task.index], "failed", error)
                        outcomes[task.index] = CellOutcome(task.index, error, msg.step, [msg])
                        on_message(msg)
            drain()
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
        finally:
            ray.kill(inbox.actor)
        return [outcomes[t.index] for t in tasks]


def _ray_error(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _probe(path: str, value: str) -> str | None:
    """On one node: whether it sees the driver's token."""
    return check_token(path, value)


def _ray_cell(task: CellTask, inbox: Any) -> CellOutcome:
    """One cell inside a Ray worker; messages go to the driver through a queue actor."""
    return run_cell(task, inbox.put)


__all__ = ["RayExecutor", "import_ray"]
