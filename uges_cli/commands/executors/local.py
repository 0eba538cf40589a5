"""Executors on this machine: tasks one after another in this process, or in a pool of worker processes.

The pool's workers come from a fork server that imported what a task uses once
(see :data:`.tasks.WARM_MODULES`; no process forks after torch has started its
thread pool), and each worker runs one task after another, so a task starts
warm, in milliseconds. Each worker reports on a pipe of its own (no lock shared
with other workers), so a task whose worker crashes or is killed takes nothing
else with it: the driver reports that task as failed, starts a fresh worker
for the rest, and the other tasks go on. Workers never see Ctrl-C (the
driver stops them, cleanly, with SIGTERM, and interrupts its own task) and
exit when the driver dies, so no orphan keeps writing into the run. Running
several tasks in one process one after another gives the same bits as fresh
processes: every task seeds what it draws from and sets its own torch threads
(the serial executor relies on the same).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from multiprocessing import connection, forkserver
from typing import Any

from uges_cli.commands.executors.base import Executor, HeadStart, OnMessage
from uges_cli.commands.executors.cell import CellMessage, CellOutcome
from uges_cli.commands.executors.tasks import WARM_MODULES, run_task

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
        ctx = _context()
        workers: list[_Worker] = []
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

    def _hand_out(self, ctx: Any, graph: Any, workers: list["_Worker"], in_driver: int) -> None:
        """Start the pool's workers, then give ready tasks to idle ones (``jobs`` at a time, the driver's included).

        Every worker starts at once (up to one per task left), even while the
        driver's own task keeps one of them waiting: a worker idles without
        using the CPU, and is ready the moment that task ends.
        """
        left = len(graph.tasks) - len(graph.outcomes) - len(graph.running)
        while len(workers) < min(self.jobs, left + len([w for w in workers if w.task is not None])):
            workers.append(_Worker.start(ctx))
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
                idle = _Worker.start(ctx)
                workers.append(idle)
                idle.assign(task)

    @staticmethod
    def _receive(worker: "_Worker", graph: Any, workers: list["_Worker"], on_message: OnMessage) -> None:
        try:
            item = worker.conn.recv()
        except (EOFError, OSError):  # the worker has ended and everything it sent is read
            task = worker.task
            worker.close()
            workers.remove(worker)
            out = _died(task.index, worker.step, worker.proc.exitcode)
            on_message(out.steps[-1])
            graph.finish(task.index, out)
            return
        if isinstance(item, CellOutcome):
            worker.task = None
            graph.finish(item.cell, item)
            return
        if item.kind == "step":
            worker.step = item.step
        on_message(item)


class _Worker:
    """One worker process and the pipe it takes tasks and reports on.

    The pipe is its own: a killed worker breaks nothing shared.
    """

    def __init__(self, proc: Any, conn: Any):
        self.proc = proc
        self.conn = conn
        self.task: Any = None  # the task it runs, None while idle
        self.step = "train"  # the step it is in, for the message when it dies
        self.terminated = False  # sent SIGTERM (once: a second one would cut its clean-up short)

    @classmethod
    def start(cls, ctx: Any) -> "_Worker":
        ours, theirs = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(theirs, os.getpid()), name="uges-worker", daemon=True)
        proc.start()
        theirs.close()  # the worker holds the only other end: its exit ends the pipe
        return cls(proc, ours)

    def assign(self, task: Any) -> None:
        self.task, self.step = task, getattr(task, "kind", "train")
        self.conn.send(task)

    def close(self) -> None:
        self.proc.join()
        self.conn.close()


def _died(cell: int, step: str, exitcode: int) -> CellOutcome:
    """The outcome of a worker that ended without reporting one."""
    if exitcode < 0:
        try:
            how = f"was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            how = f"was killed by signal {-exitcode}"
    else:
        how = f"exited with code {exitcode}"
    again = "resume the cell from its last checkpoint" if step in ("train", "eval") else "make it again"
    error = f"the worker process {how}; rerun to {again}"
    msg = CellMessage(cell, "step", step, "failed", error)
    return CellOutcome(cell, error, step, [msg])


def _retire(workers: list[_Worker]) -> None:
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


def _terminate(workers: list[_Worker]) -> None:
    """SIGTERM to each worker still running, once (it cleans up its temporary files and exits)."""
    for w in workers:
        w.conn.close()  # a worker blocked writing to the driver gets a broken pipe, not a wait
        if w.proc.exitcode is None and not w.terminated:
            w.proc.terminate()
            w.terminated = True


def _stop(workers: list[_Worker]) -> None:
    """SIGTERM (the worker cleans up its temporary files), then SIGKILL after a grace period."""
    _terminate(workers)
    deadline = time.monotonic() + 10
    for w in workers:
        w.proc.join(max(0.0, deadline - time.monotonic()))
        if w.proc.exitcode is None:
            w.proc.kill()
            w.proc.join()


def _context():
    """A fork server that has imported what the tasks use (plain spawn where there is none)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(WARM_MODULES))
        _start_deaf_to_ctrl_c(forkserver.ensure_running)
        return ctx
    return multiprocessing.get_context("spawn")


def _start_deaf_to_ctrl_c(start: Any) -> None:
    """Call ``start`` (which starts helper processes) with Ctrl-C ignored for that moment.

    Ctrl-C goes to the terminal's whole process group. The fork server (and the
    resource tracker it starts) would take it while they import, before they
    ignore it, and print a traceback. An ignored signal stays ignored across
    exec (a blocked one does not: the exec resets the mask), so they, and the
    workers forked from them, never see it; the driver alone decides what
    Ctrl-C stops. Starting them takes milliseconds: a Ctrl-C in that moment is
    lost, the next one works.
    """
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: signals cannot be changed here
        start()
        return
    try:
        start()
    finally:
        signal.signal(signal.SIGINT, old)


def _worker_main(conn: Any, driver_pid: int) -> None:
    """A worker process: run the tasks the driver sends, one at a time, until it sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    signal.signal(signal.SIGTERM, _exit_on_term)
    threading.Thread(target=_exit_with_driver, args=(driver_pid,), daemon=True).start()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(run_task(task, conn.send))


def _exit_on_term(signum: int, frame: Any) -> None:
    # SystemExit unwinds through the atomic writers, which remove their temporary files.
    sys.exit(128 + signum)


def _exit_with_driver(driver_pid: int) -> None:
    while True:
        time.sleep(1.0)
        try:
            os.kill(driver_pid, 0)
        except ProcessLookupError:
            os.kill(os.getpid(), signal.SIGTERM)
            return
        except PermissionError:
            continue
