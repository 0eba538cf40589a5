"""One warm worker process and its pipe: where ``--jobs`` and each Ray slot compute their tasks.

Workers are forked from a process that imported what a task uses once (see
:data:`.tasks.WARM_MODULES`) and has computed nothing, so torch has started no
thread pool in it: the ``--jobs`` pool's fork server, or a Ray slot's warm
actor. Each runs one task after another, so a task starts warm, in
milliseconds. Each worker reports on a pipe of its own (no lock shared with
other workers), so a worker that crashes or is killed takes nothing else with
it. Workers never see Ctrl-C (their owner stops them, cleanly, with SIGTERM)
and exit when their owner dies, so no orphan keeps writing into the run.
Running several tasks in one process one after another gives the same bits as
fresh processes: every task seeds what it draws from and sets its own torch
threads.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from multiprocessing import forkserver
from typing import Any

from uges_cli.run.executors.cell import CellMessage, CellOutcome
from uges_cli.run.executors.tasks import WARM_MODULES, run_task
from uges_cli.run.executors.interrupts import redeliver_when_dropped, send_signal

#: What a worker answers with the same, once it runs (it was forked after the fork server's imports).
_PING = "ping"


class WorkerProcess:
    """One worker process and the pipe it takes tasks and reports on.

    The pipe is its own: a killed worker breaks nothing shared.
    """

    def __init__(self, proc: Any, conn: Any):
        self.proc = proc
        self.conn = conn
        self.task: Any = None  # the task it runs, None while idle
        self.step = "train"  # the step it is in, for the message when it dies
        self.terminated = False  # sent SIGTERM (once: a second one would cut its clean-up short)
        self.ended = False  # its pipe closed: it exited (or was killed) and everything it sent is read

    @classmethod
    def start(cls, ctx: Any, fresh_stdio: bool = False) -> "WorkerProcess":
        """Start a worker from ``ctx``; ``fresh_stdio`` where it is forked from a process with other threads
        (one of them may hold ``sys.stderr``'s lock at the fork: the worker writes through new objects)."""
        ours, theirs = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(theirs, os.getpid(), fresh_stdio), name="uges-worker",
                           daemon=True)
        proc.start()
        theirs.close()  # the worker holds the only other end: its exit ends the pipe
        return cls(proc, ours)

    def wait_ready(self) -> None:
        """Return once the worker runs (the fork server's imports done); EOFError if it died first."""
        self.conn.send(_PING)
        self.conn.recv()

    def assign(self, task: Any) -> None:
        self.task, self.step = task, getattr(task, "kind", "train")
        self.conn.send(task)

    def receive(self) -> CellMessage | CellOutcome:
        """The worker's next message, or its task's outcome.

        When the worker ended without reporting one, the outcome is
        :func:`died_outcome` and :attr:`ended` is True (the worker is closed).
        """
        try:
            item = self.conn.recv()
        except (EOFError, OSError):
            self.close()
            self.ended = True
            return died_outcome(self.task.index, self.step, self.proc.exitcode)
        if isinstance(item, CellOutcome):
            self.task = None
        elif item.kind == "step":
            self.step = item.step
        return item

    def terminate(self) -> None:
        """SIGTERM, once: the worker removes its temporary files, keeps its last checkpoint and exits."""
        if self.proc.exitcode is None and not self.terminated:
            self.proc.terminate()
            self.terminated = True

    def close(self) -> None:
        self.proc.join()
        self.conn.close()

    def retire(self, grace: float) -> None:
        """Ask the idle worker to exit, kill it if it has not within ``grace`` s, and close it."""
        if self.ended:
            return
        try:
            self.conn.send(None)
        except OSError:  # it has gone already
            pass
        self.proc.join(grace)
        if self.proc.exitcode is None:
            self.proc.kill()
        self.close()
        self.ended = True


def died_outcome(cell: int, step: str, exitcode: int) -> CellOutcome:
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


def worker_context() -> Any:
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


def _worker_main(conn: Any, owner_pid: int, fresh_stdio: bool = False) -> None:
    """A worker process: run the tasks its owner sends, one at a time, until it sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    signal.signal(signal.SIGTERM, _exit_on_term)
    redeliver_when_dropped(SystemExit, send_signal(signal.SIGTERM))  # a SIGTERM that lands in a weakref callback still ends it
    if fresh_stdio:
        _fresh_stdio()
    threading.Thread(target=_exit_with_owner, args=(owner_pid,), daemon=True).start()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        if isinstance(task, str) and task == _PING:
            _send(conn, _PING)
            continue
        _send(conn, run_task(task, lambda item: _send(conn, item)))


def _send(conn: Any, item: Any) -> None:
    """Send ``item`` to the owner; where the owner has gone (the pipe is closed), end quietly."""
    try:
        conn.send(item)
    except OSError:  # BrokenPipeError: no one reads any more; SystemExit unwinds through the atomic writers
        sys.exit(128 + signal.SIGTERM)


def _fresh_stdio() -> None:
    """New ``sys.stdout`` and ``sys.stderr`` on the same file descriptors (their locks are new, and free)."""
    for name, fd in (("stdout", 1), ("stderr", 2)):
        try:
            setattr(sys, name, open(fd, "w", buffering=1, closefd=False, errors="backslashreplace"))
        except OSError:  # no such descriptor (a daemon): keep what there is
            pass


def _exit_on_term(signum: int, frame: Any) -> None:
    # SystemExit unwinds through the atomic writers, which remove their temporary files.
    sys.exit(128 + signum)


def _exit_with_owner(owner_pid: int) -> None:
    while True:
        time.sleep(1.0)
        try:
            os.kill(owner_pid, 0)
        except ProcessLookupError:
            os.kill(os.getpid(), signal.SIGTERM)
            return
        except PermissionError:
            continue


__all__ = ["WorkerProcess", "died_outcome", "worker_context"]
