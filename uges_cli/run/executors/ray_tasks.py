"""Tasks (datasets and cells) as plain Ray tasks, on a local Ray instance or a Ray cluster (``--executor ray``).

Ray is an optional extra (``pip install "uges[ray]"``), imported only here,
through its public API. Each task is one ``ray.remote`` call that declares what
it uses (CPUs = its torch threads, one GPU when it trains on cuda), so Ray packs
as many on each node as fit, and retries it on a fresh worker when its worker
dies (a cell resumes from its last checkpoint, to the same bits). Tasks report
on a :class:`ray.util.queue.Queue`: a task's messages are put, one round trip
each, before it returns, so the driver passes them on before its outcome.

Without ``--address`` the command starts a local Ray instance of ``jobs x
threads`` CPUs (no dashboard, no worker output, a small object store), hands it
at most ``jobs`` tasks at a time (the graph's priorities decide what runs
next), and shuts it down at the end. With one, it connects to that cluster,
hands it every ready task (an autoscaler sees the demand), and leaves it
running. Every node must see the run directory at the same path: before the
first task, one probe per node reads the driver's token
(:mod:`uges_cli.storage.shared`), and each task checks it again when it starts.

Ctrl-C, or a dataset that fails, cancels the tasks in flight: each gets a
KeyboardInterrupt, so its atomic writers remove their temporary files (a
training run keeps its last checkpoint); a task still running after a grace
period is ended by force.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

from uges_cli.errors import UgesError
from uges_cli.run.executors.base import Executor, OnMessage, again, failed
from uges_cli.run.tasks import CellOutcome, one_line, run_task
from uges_cli.storage.shared import check_token

MISSING = 'the ray executor needs Ray, an optional extra: pip install "uges[ray]"'
#: Seconds to wait for the storage probes. A probe needs a fresh worker process that imports uges
#: (torch included); on a busy cluster, or a small machine under load, that took over 120 s.
PROBE_TIMEOUT_S = 300
#: Seconds between the driver's looks at the queue while tasks run (a task that ends wakes it at once).
POLL_S = 0.5
#: Seconds a cancelled task gets to unwind before it is ended by force.
STOP_GRACE_S = 10.0
#: A task whose worker dies (its process or node lost) runs again this many times, resuming.
RETRIES = 2
#: Bytes of object store for a local instance (Ray's minimum is 75 MiB): tasks exchange only small messages.
OBJECT_STORE_BYTES = 128 * 1024**2
#: Seconds Ray waits for its GCS server to start (its default, 30 s, was too short on a loaded 2-core machine).
GCS_WAIT_S = 120
#: Tries to start a local instance: Ray's raylet must register within a fixed 30 s, which load can exceed.
LOCAL_STARTS = 3
#: How this process connects to Ray: no dashboard, no worker output, warnings only.
QUIET = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}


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
    """Tasks as Ray tasks (see the module docstring)."""

    name = "ray"

    def __init__(self, jobs: int, threads: int, address: str | None = None):
        self.jobs = jobs
        self.threads = threads
        self.address = address
        self.ray: Any = None
        self._owns_connection = False
        self._local = False  # this command's own instance: its size is all there is
        self.startup_s = 0.0
        self.cpus = 0
        self._total: dict[str, float] = {}

    def __enter__(self) -> "RayExecutor":
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # Ray runs its workers at nice 15 by default; the tasks are this command's work, and serial
        # or --jobs tasks run at normal priority, so a local instance's workers do too.
        os.environ.setdefault("RAY_worker_niceness", "0")
        # Ray waits 30 s for its GCS server to publish its port; on a loaded machine that start took longer.
        os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(GCS_WAIT_S))
        t0 = time.perf_counter()
        ray = self.ray = import_ray()
        if not ray.is_initialized():
            self._connect(ray)
            self._owns_connection = True
            self._local = not self.address
        self.startup_s = time.perf_counter() - t0
        self._total = ray.cluster_resources()
        self.cpus = int(self._total.get("CPU", 0))
        return self

    def _connect(self, ray: Any) -> None:
        """``ray.init``: a cluster once; a local instance up to :data:`LOCAL_STARTS` times (a start can time out under load)."""
        where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
        for _ in range(1 if self.address else LOCAL_STARTS):
            try:
                if self.address:
                    ray.init(address=self.address, **QUIET)
                else:
                    ray.init(num_cpus=self.jobs * self.threads, object_store_memory=OBJECT_STORE_BYTES, **QUIET)
                return
            except Exception as exc:
                why = one_line(exc).removeprefix("unexpected ")
                ray.shutdown()  # what the failed start left running
        raise UgesError(f"could not start or reach {where} ({why})")

    def __exit__(self, *exc: object) -> None:
        if self._owns_connection and self.ray is not None:
            self.ray.shutdown()  # a local instance this command started ends; a cluster is only disconnected
        self._owns_connection = False

    def describe_plan(self) -> str:
        where = (f"the Ray cluster at {self.address}" if self.address
                 else f"a local Ray instance of {self.jobs * self.threads} CPUs")
        return f"Ray tasks of {self.threads} CPU(s) each on {where}"

    def describe(self) -> str:
        return f"ray: {self.describe_plan()} ({self.cpus} CPUs seen, started in {self.startup_s:.1f}s)"

    def storage_token_needed(self) -> bool:
        # This command's own instance runs on this machine: its workers see the run directory by construction.
        return not self._local

    def check_storage(self, token: tuple[str, str]) -> None:
        ray = self.ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(check_token)
        nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]
        refs = [probe.options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(*token) for n in nodes]
        try:
            problems = ray.get(refs, timeout=PROBE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise UgesError(f"the Ray workers did not answer the run-directory check within {PROBE_TIMEOUT_S}s") from None
        for problem in problems:
            if problem:
                raise UgesError(problem)

    def run(self, graph: Any, on_message: OnMessage) -> None:
        ray = self.ray
        from ray.util.queue import Queue

        queue = Queue(actor_options={"num_cpus": 0})
        remote = ray.remote(_run_on_ray)
        flight: dict[Any, Any] = {}  # ref -> task
        steps: dict[int, str] = {}  # the step each task in flight is in

        def drain() -> None:
            n = queue.qsize()
            for msg in queue.get_nowait_batch(n) if n else ():
                if msg.kind == "step":
                    steps[msg.cell] = msg.step
                on_message(msg)

        try:
            while not graph.stopped:
                while (not self._local or len(flight) < self.jobs) and (task := graph.next_ready()) is not None:
                    steps[task.index] = getattr(task, "kind", "train")
                    why = self._never_fits(task)
                    if why is not None:
                        graph.finish(task.index, failed(task, steps[task.index], f"{task.name} cannot run on Ray: "
                                                                                 f"{why}", on_message))
                        continue
                    ref = remote.options(num_cpus=task.threads, num_gpus=task.gpus, max_retries=RETRIES,
                                         name=f"uges-{task.name}").remote(task, queue)
                    flight[ref] = task
                if not flight:
                    break
                ready, _ = ray.wait(list(flight), num_returns=1, timeout=POLL_S)
                if ready:  # everything else that is ready too, in one pass
                    ready, _ = ray.wait(list(flight), num_returns=len(flight), timeout=0)
                drain()
                for ref in ready:
                    task = flight.pop(ref)
                    graph.finish(task.index, self._outcome(ref, task, steps.get(task.index, "train"), on_message))
            if flight:  # a dataset failed: what still runs is stopped
                self._cancel(list(flight))
        except BaseException:  # Ctrl-C, or the driver's own failure: the tasks on Ray unwind first
            self._cancel(list(flight))
            raise
        finally:
            try:
                queue.shutdown(force=True)
            except Exception:  # the instance is going down already
                pass

    def _outcome(self, ref: Any, task: Any, step: str, on_message: OnMessage) -> CellOutcome:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # its worker died (after the retries), or it could not start
            text = str(exc).strip().splitlines()
            why = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
            return failed(task, step, f"the Ray worker running it died ({why}); rerun to {again(step)}", on_message)

    def _cancel(self, refs: list[Any]) -> None:
        """KeyboardInterrupt in each task (it cleans up), then force for those still running after the grace."""
        ray = self.ray
        for ref in refs:
            try:
                ray.cancel(ref)
            except Exception:  # finished meanwhile
                pass
        try:
            _, left = ray.wait(refs, num_returns=len(refs), timeout=STOP_GRACE_S)
        except Exception:
            left = refs
        for ref in left:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass

    def _never_fits(self, task: Any) -> str | None:
        """On this command's own instance: why ``task`` can never start there (None if it can; a cluster may grow)."""
        if not self._local:
            return None
        cpus, gpus = self._total.get("CPU", 0), self._total.get("GPU", 0)
        if task.threads <= cpus and task.gpus <= gpus:
            return None
        return (f"it needs {task.threads} CPU(s) and {task.gpus} GPU(s), and the local Ray instance has "
                f"{cpus:g} CPU(s) and {gpus:g} GPU(s)")


def _run_on_ray(task: Any, queue: Any) -> CellOutcome:
    """A task on a Ray worker: its messages on ``queue``, each put before the task goes on (and before its outcome)."""
    return run_task(task, queue.put)


__all__ = ["RayExecutor", "import_ray", "require_ray"]
