"""Up to ``--jobs`` tasks at a time in a pool of worker processes on this machine: :class:`ProcessExecutor`.

The pool is the standard library's :class:`~concurrent.futures.ProcessPoolExecutor`
on a fork server that has imported what tasks use (:data:`uges_cli.run.tasks.WARM_MODULES`)
and computed nothing (so torch has no thread pool to lose), so that each worker
starts warm, in milliseconds. Running several tasks in one worker gives the same
bits as fresh processes: every task seeds what it draws from and sets its own
torch threads.

- Progress: the tasks of a pool report on one queue, each message put at once
  (no feeder thread), and return their outcome through the pool; so when the
  driver sees an outcome, the task's messages are already on the queue, and it
  passes them on first.
- Order: the driver hands out at most ``jobs`` tasks at a time, so the graph's
  priorities (:class:`uges_cli.run.graph.TaskGraph`) decide what runs next.
- A worker that dies abruptly (killed, out of memory) breaks the pool, which
  stops the other workers: every task in flight fails with one line, a rerun
  resumes each to the same bits, and a fresh pool takes the tasks left.
- Ctrl-C: the fork server and the workers never see it (the server starts with
  SIGINT ignored, which stays ignored across exec and fork). The driver sends
  SIGTERM to each worker, which a worker turns into SystemExit, so that its
  atomic writers remove their temporary files and a training run keeps its last
  checkpoint; stragglers are killed after a grace period, then the driver's
  KeyboardInterrupt goes on up (the CLI prints how to resume).
- A worker exits by itself when the driver has gone, so no orphan writes into the run.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import forkserver
from typing import Any

from uges_cli.run.executors.base import Executor, OnMessage, again, failed
from uges_cli.run.executors.interrupts import resend_when_dropped
from uges_cli.run.tasks import WARM_MODULES, CellOutcome, one_line, run_task

#: Seconds between the driver's looks at the queue while tasks run (an outcome wakes it at once).
POLL_S = 0.1
#: Seconds the workers get to unwind after SIGTERM before they are killed.
STOP_GRACE_S = 10.0
#: Seconds between a worker's looks at whether the driver is still there.
OWNER_CHECK_S = 1.0


class ProcessExecutor(Executor):
    """Up to ``jobs`` tasks at a time, in a pool of worker processes on this machine (see the module docstring)."""

    name = "local"

    def __init__(self, jobs: int, threads: int):
        self.jobs = jobs
        self.threads = threads
        self._ctx: Any = None

    def describe_plan(self) -> str:
        return f"{self.jobs} at a time in worker processes, {self.threads} torch thread(s) each"

    def __enter__(self) -> "ProcessExecutor":
        self._ctx = pool_context()  # the fork server imports while the driver checks the run directory
        return self

    def run(self, graph: Any, on_message: OnMessage) -> None:
        ctx = self._ctx or pool_context()
        waiting: list[Any] = []  # taken from the graph by a pool that broke before it could start them
        while _Pool(ctx, self.jobs, on_message).run(graph, waiting):
            pass  # a worker died and broke the pool: a fresh one takes the tasks left


class _Pool:
    """One process pool and its queue, for as long as no worker of it dies."""

    def __init__(self, ctx: Any, jobs: int, on_message: OnMessage):
        self.jobs = jobs
        self.queue = ctx.SimpleQueue()
        self.pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker,
                                        initargs=(self.queue, os.getpid()))
        self.flight: dict[Future, Any] = {}
        self.step: dict[int, str] = {}  # the step each task in flight is in, for the line when its worker dies
        self._on_message = on_message

    def run(self, graph: Any, waiting: list[Any]) -> bool:
        """Run ``waiting``, then tasks of ``graph``, until none is left or the pool breaks.

        True when it broke with tasks left (``waiting`` then holds those it took and could not start).
        """
        broken = False
        try:
            while not graph.stopped and not broken:
                while len(self.flight) < self.jobs and (task := _next(waiting, graph)) is not None:
                    self.step[task.index] = getattr(task, "kind", "train")
                    try:
                        self.flight[self.pool.submit(_run_in_worker, task)] = task
                    except BrokenProcessPool:  # broken by a worker's death since the last look
                        waiting.insert(0, task)
                        broken = True
                        break
                if not self.flight:
                    break
                done, _ = wait(self.flight, timeout=POLL_S, return_when=FIRST_COMPLETED)
                self.drain()
                for fut in done:
                    task = self.flight.pop(fut)
                    broken |= isinstance(fut.exception(), BrokenProcessPool)
                    graph.finish(task.index, self._outcome(fut, task))
            if broken:  # the pool stopped every other worker: their tasks fail too
                done, _ = wait(self.flight)
                self.drain()
                for fut, task in self.flight.items():
                    graph.finish(task.index, self._outcome(fut, task))
                self.flight.clear()
            if self.flight:  # the run stopped (a dataset failed): the tasks still running are stopped
                self.stop()
        except BaseException:  # Ctrl-C, or the driver's own failure: every worker stops before it goes up
            self.stop()
            raise
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)
        return broken and not graph.done

    def drain(self) -> None:
        """Pass on every message on the queue."""
        while not self.queue.empty():
            msg = self.queue.get()
            if msg.kind == "step":
                self.step[msg.cell] = msg.step
            self._on_message(msg)

    def _outcome(self, fut: Future, task: Any) -> CellOutcome:
        exc = fut.exception()
        if exc is None:
            return fut.result()
        if isinstance(exc, BrokenProcessPool):
            return self._died(task)
        step = self.step.get(task.index, "train")  # e.g. a task or an outcome that does not pickle
        return failed(task, step, one_line(exc), self._on_message)

    def _died(self, task: Any) -> CellOutcome:
        step = self.step.get(task.index, "train")
        error = (f"a worker process ended abruptly (killed, or out of memory?), which stops every task in flight; "
                 f"rerun to {again(step)}")
        return failed(task, step, error, self._on_message)

    def stop(self) -> None:
        """SIGTERM to every worker (each unwinds and exits), SIGKILL to those still there after a grace period."""
        self.pool.shutdown(wait=False, cancel_futures=True)
        workers = multiprocessing.active_children()
        for p in workers:
            p.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for p in workers:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.exitcode is None:
                p.kill()
                p.join()
        self.flight.clear()


def _next(waiting: list[Any], graph: Any) -> Any:
    return waiting.pop(0) if waiting else graph.next_ready()


def pool_context() -> Any:
    """A fork server that has imported what the tasks use (plain spawn where there is none)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(WARM_MODULES))
    # Ctrl-C goes to the terminal's whole process group. Ignored while the fork server (and the resource
    # tracker it starts) starts, it stays ignored in them and in every worker forked from them: the driver
    # alone decides what Ctrl-C stops. A Ctrl-C in that millisecond is lost; the next one works.
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: signals cannot be changed here
        forkserver.ensure_running()
        return ctx
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, old)
    return ctx


# --------------------------------------------------------------------------- in a worker

_queue: Any = None  # where this worker's tasks report


def _init_worker(queue: Any, owner_pid: int) -> None:
    global _queue
    _queue = queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    signal.signal(signal.SIGTERM, _exit_on_term)
    resend_when_dropped(SystemExit, signal.SIGTERM)  # a SIGTERM that lands in a weakref callback still ends it
    threading.Thread(target=_exit_with_owner, args=(owner_pid,), daemon=True).start()


def _run_in_worker(task: Any) -> CellOutcome:
    try:
        return run_task(task, _queue.put)
    except SystemExit:
        # SIGTERM: the exception has unwound through the task's atomic writers. The pool would send it back
        # as the task's result and keep the worker running: the worker ends here instead.
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(128 + signal.SIGTERM)


def _exit_on_term(signum: int, frame: Any) -> None:
    sys.exit(128 + signum)  # SystemExit unwinds through the atomic writers, which remove their temporary files


def _exit_with_owner(owner_pid: int) -> None:
    while True:
        time.sleep(OWNER_CHECK_S)
        try:
            os.kill(owner_pid, 0)
        except ProcessLookupError:
            os.kill(os.getpid(), signal.SIGTERM)
            return
        except PermissionError:
            continue


__all__ = ["ProcessExecutor", "pool_context"]
