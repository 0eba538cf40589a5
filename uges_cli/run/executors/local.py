"""Executors on this machine: tasks one after another in this process, or in a pool of worker processes.

The pool's workers are :class:`.worker_process.WorkerProcess`es: warm from a
fork server, one pipe each. A task whose worker crashes or is killed takes
nothing else with it: the driver reports that task as failed, starts a fresh
worker for the rest, and the other tasks go on. On Ctrl-C the driver stops the
workers, cleanly, with SIGTERM, and interrupts its own task.
"""

from __future__ import annotations

import time
from multiprocessing import connection
from typing import Any

from uges_cli.run.executors.base import Executor, HeadStart, OnMessage
from uges_cli.run.executors.cell import CellMessage, CellOutcome
from uges_cli.run.executors.tasks import run_task
from uges_cli.run.executors.worker_process import WorkerProcess, worker_context

#: Seconds the driver waits for a message before it looks again (messages wake it at once).
POLL_S = 1.0
#: The same while a task runs in the driver's thread (its messages wait in a queue, not on a pipe).
HEAD_POLL_S = 0.2


class _HookAbort(BaseException):
    """A driver callback raised inside an in-process cell: stop the whole run with it.

    A BaseException, so a cell's own error handling (``except Exception``) does not
    take the driver's exception for a failure of the cell.
    """

    def __init__(self, original: BaseException):
        super().__init__(repr(original))
        self.original = original


class InProcessExecutor(Executor):
    """Tasks one after another in this process, in the recipe's order (``--jobs 1``)."""

    name = "serial"

    def __init__(self, threads: int):
        self.jobs = 1
        self.threads = threads

    def describe_plan(self) -> str:
        return f"one at a time in this process, {self.threads} torch thread(s)"

    def run(self, graph: Any, on_message: OnMessage) -> None:
        def emit(msg: CellMessage) -> None:
            try:
                on_message(msg)
            except BaseException as exc:
                raise _HookAbort(exc) from None

        try:
            while (task := graph.next_ready()) is not None:
                graph.finish(task.index, run_task(task, emit))
        except _HookAbort as stop:
            raise stop.original from None


class ProcessExecutor(Executor):
    """Up to ``jobs`` tasks at a time, in a pool of worker processes on this machine."""

    name = "local"

    def __init__(self, jobs: int, threads: int):
        self.jobs = jobs
        self.threads = threads

    def describe_plan(self) -> str:
        return f"{self.jobs} at a time in worker processes, {self.threads} torch thread(s) each"

    def run(self, graph: Any, on_message: OnMessage) -> None:
        ctx = worker_context()
        workers: list[WorkerProcess] = []
        head = HeadStart.begin(graph)  # the first dataset starts here while the fork server imports
        try:
            while not graph.done and not graph.stopped:
                if head is not None and head.pump(graph, on_message):
                    head = None
                self._hand_out(ctx, graph, workers, 0 if head is None else 1)
                busy = {w.conn: w for w in workers if w.task is not None}
                if not busy and head is None:
                    break  # nothing runs and nothing is ready: the graph is done
                if not busy:
                    head.wait(HEAD_POLL_S)
                    continue
                for conn in connection.wait(list(busy), timeout=POLL_S if head is None else HEAD_POLL_S):
                    self._receive(busy[conn], graph, workers, on_message)
            if head is not None:  # the run stopped (a dataset failed): the driver's own task ends first
                head.wait()
                head.pump(graph, on_message)
            _retire(workers)
        except BaseException:  # Ctrl-C, or the driver's own failure: the workers stop while the driver's task unwinds
            _terminate(workers)
            if head is not None:
                head.stop()
            raise
        finally:
            _stop(workers)

    def _hand_out(self, ctx: Any, graph: Any, workers: list[WorkerProcess], in_driver: int) -> None:
        """Start the pool's workers, then give ready tasks to idle ones (``jobs`` at a time, the driver's included).

        Every worker starts at once (up to one per task left), even while the
        driver's own task keeps one of them waiting: a worker idles without
        using the CPU, and is ready the moment that task ends.
        """
        left = len(graph.tasks) - len(graph.outcomes) - len(graph.running)
        while len(workers) < min(self.jobs, left + len([w for w in workers if w.task is not None])):
            workers.append(WorkerProcess.start(ctx))
        while sum(w.task is not None for w in workers) + in_driver < self.jobs:
            idle = next((w for w in workers if w.task is None), None)
            if idle is None:
                return
            task = graph.next_ready()
            if task is None:
                return
            try:
                idle.assign(task)
            except OSError:  # it died while idle (killed from outside): a fresh worker takes the task
                idle.close()
                workers.remove(idle)
                idle = WorkerProcess.start(ctx)
                workers.append(idle)
                idle.assign(task)

    @staticmethod
    def _receive(worker: WorkerProcess, graph: Any, workers: list[WorkerProcess], on_message: OnMessage) -> None:
        item = worker.receive()
        if worker.ended:  # it died under its task: that task fails, a fresh worker takes the next
            workers.remove(worker)
            on_message(item.steps[-1])
        if isinstance(item, CellOutcome):
            graph.finish(item.cell, item)
            return
        on_message(item)


def _retire(workers: list[WorkerProcess]) -> None:
    """Idle workers at the end: ask each to exit (``_stop`` in the caller's ``finally`` ends any that do not)."""
    for w in workers:
        if w.task is None:
            try:
                w.conn.send(None)
            except OSError:
                pass
    deadline = time.monotonic() + 5
    for w in workers:
        w.proc.join(max(0.0, deadline - time.monotonic()))


def _terminate(workers: list[WorkerProcess]) -> None:
    """SIGTERM to each worker still running, once (it cleans up its temporary files and exits)."""
    for w in workers:
        w.conn.close()  # a worker blocked writing to the driver gets a broken pipe, not a wait
        w.terminate()


def _stop(workers: list[WorkerProcess]) -> None:
    """SIGTERM (the worker cleans up its temporary files), then SIGKILL after a grace period."""
    _terminate(workers)
    deadline = time.monotonic() + 10
    for w in workers:
        w.proc.join(max(0.0, deadline - time.monotonic()))
        if w.proc.exitcode is None:
            w.proc.kill()
            w.proc.join()
