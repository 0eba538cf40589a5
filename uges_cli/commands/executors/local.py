"""Executors on this machine: cells one after another in this process, or in worker processes.

Worker processes come from a fork server that imported uges once (a cell starts
in milliseconds, and no process forks after torch has started its thread pool).
Each cell runs in a process of its own and reports on a pipe of its own (no
lock shared with other workers), so a cell that crashes or is killed takes
nothing else with it: the driver reports it as failed and the other cells
go on. Workers ignore Ctrl-C (the driver stops them, cleanly, with SIGTERM) and
exit when the driver dies, so no orphan keeps writing into the run.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from multiprocessing import connection
from typing import Any

from uges_cli.commands.executors.base import Executor, OnMessage
from uges_cli.commands.executors.cell import CellMessage, CellOutcome, CellTask, run_cell

#: Seconds the driver waits for a message before it checks on its workers.
POLL_S = 0.2


class _HookAbort(BaseException):
    """A driver callback raised inside an in-process cell: stop the whole run with it.

    A BaseException, so a cell's own error handling (``except Exception``) does not
    take the driver's exception for a failure of the cell.
    """

    def __init__(self, original: BaseException):
        super().__init__(repr(original))
        self.original = original


class InProcessExecutor(Executor):
    """Cells one after another in this process (``--jobs 1``)."""

    name = "serial"

    def __init__(self, threads: int):
        self.jobs = 1
        self.threads = threads

    def describe_plan(self) -> str:
        return f"one at a time in this process, {self.threads} torch thread(s)"

    def run(self, tasks: list[CellTask], on_message: OnMessage) -> list[CellOutcome]:
        def emit(msg: CellMessage) -> None:
            try:
                on_message(msg)
            except BaseException as exc:
                raise _HookAbort(exc) from None

        try:
            return [run_cell(t, emit) for t in tasks]
        except _HookAbort as stop:
            raise stop.original from None


class ProcessExecutor(Executor):
    """Up to ``jobs`` cells at a time, each in a worker process on this machine."""

    name = "local"

    def __init__(self, jobs: int, threads: int):
        self.jobs = jobs
        self.threads = threads

    def describe_plan(self) -> str:
        return f"{self.jobs} at a time in worker processes, {self.threads} torch thread(s) each"

    def run(self, tasks: list[CellTask], on_message: OnMessage) -> list[CellOutcome]:
        ctx = _context()
        waiting = list(tasks)
        running: dict[int, _Worker] = {}
        outcomes: dict[int, CellOutcome] = {}
        try:
            while waiting or running:
                while waiting and len(running) < self.jobs:
                    task = waiting.pop(0)
                    running[task.index] = _Worker.start(ctx, task)
                by_conn = {w.conn: cell for cell, w in running.items()}
                for conn in connection.wait(list(by_conn), timeout=POLL_S):
                    cell = by_conn[conn]
                    worker = running[cell]
                    try:
                        item = conn.recv()
                    except (EOFError, OSError):  # the worker has ended and everything it sent is read
                        worker.close()
                        del running[cell]
                        if cell not in outcomes:
                            outcomes[cell] = _died(cell, worker.step, worker.proc.exitcode)
                            on_message(outcomes[cell].steps[-1])
                        continue
                    if isinstance(item, CellOutcome):
                        outcomes[item.cell] = item
                        continue
                    if item.kind == "step":
                        worker.step = item.step
                    on_message(item)
        finally:
            _stop(list(running.values()))
        return [outcomes[t.index] for t in tasks]


class _Worker:
    """One worker process and the pipe it reports on (its own: a killed worker breaks nothing shared)."""

    def __init__(self, proc: Any, conn: Any):
        self.proc = proc
        self.conn = conn
        self.step = "train"  # the step it is in, for the message when it dies

    @classmethod
    def start(cls, ctx: Any, task: CellTask) -> "_Worker":
        reader, writer = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_worker_main, args=(task, writer, os.getpid()), name=f"uges-cell-{task.name}",
                           daemon=True)
        proc.start()
        writer.close()  # the worker holds the only writer: its exit ends the pipe
        return cls(proc, reader)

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
    error = f"the worker process {how}; rerun to resume the cell from its last checkpoint"
    msg = CellMessage(cell, "step", step, "failed", error)
    return CellOutcome(cell, error, step, [msg])


def _stop(workers: list[_Worker]) -> None:
    """SIGTERM (the worker cleans up its temporary files), then SIGKILL after a grace period."""
    for w in workers:
        w.conn.close()  # a worker blocked writing to the driver gets a broken pipe, not a wait
        if w.proc.exitcode is None:
            w.proc.terminate()
    deadline = time.monotonic() + 10
    for w in workers:
        w.proc.join(max(0.0, deadline - time.monotonic()))
        if w.proc.exitcode is None:
            w.proc.kill()
            w.proc.join()


def _context():
    """A fork server that has imported the cell code (plain spawn where there is none)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["uges_cli.commands.executors.cell"])
        return ctx
    return multiprocessing.get_context("spawn")


def _worker_main(task: CellTask, conn: Any, driver_pid: int) -> None:
    """A worker process: run one cell, sending its messages and outcome to the driver."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    signal.signal(signal.SIGTERM, _exit_on_term)
    threading.Thread(target=_exit_with_driver, args=(driver_pid,), daemon=True).start()
    conn.send(run_cell(task, conn.send))
    conn.close()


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
