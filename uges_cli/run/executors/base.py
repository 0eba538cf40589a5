"""What every executor does: run the tasks of a run's graph, passing their messages to the driver."""

from __future__ import annotations

import ctypes
import multiprocessing
import queue
import threading
import time
from typing import Any, Callable

from uges_cli.run.executors.cell import CellMessage, CellOutcome, one_line
from uges_cli.run.executors.tasks import DatasetTask, run_task
from uges_cli.run.executors.worker_process import WorkerProcess
from uges_cli.run.executors.interrupts import redeliver_when_dropped

OnMessage = Callable[[CellMessage], None]
#: Seconds the driver waits for its own task to unwind after it is interrupted (it checkpoints and cleans up).
HEAD_STOP_S = 30.0


class Executor:
    """Runs the cells of a grid; a context manager for what it starts (a Ray instance).

    Attributes:
        name: ``serial``, ``local`` or ``ray``, for messages.
        jobs: how many cells run at a time (at most).
        threads: torch threads of each cell.
    """

    name = "executor"
    jobs = 1
    threads = 1

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def storage_token_needed(self) -> bool:
        """Whether workers may see another file system than the driver (then cells check a token)."""
        return False

    def check_storage(self, token: tuple[str, str]) -> None:
        """Raise UgesError when a worker cannot see the driver's token (see :mod:`.storage`)."""
        return None

    def run(self, graph: Any, on_message: OnMessage) -> None:
        """Run the tasks of ``graph`` (a :class:`uges_cli.run.graph.TaskGraph`), each once, as they become ready.

        Takes tasks with ``graph.next_ready()`` and gives each outcome to
        ``graph.finish``; calls ``on_message`` in this thread for each message.
        Returns when ``graph.done`` (after ``graph.stop()``, once the running tasks
        are stopped). A task's failure is in its outcome; only the driver's own
        interruptions raise.
        """
        raise NotImplementedError

    def describe_plan(self) -> str:
        """Where the cells will run, in a few words (before :meth:`__enter__`)."""
        return f"{self.jobs} at a time, {self.threads} torch thread(s) each"

    def describe(self) -> str:
        """Where the cells ran (for the manifest)."""
        return f"{self.name}: {self.describe_plan()}"


class _FirstDataset:
    """What both head starts share: how the first one is taken from the graph."""

    @classmethod
    def begin(cls, graph: Any) -> Any:
        """Take the graph's first ready task and start it (``cls.start``), if it is a dataset task (cells run on
        workers); None, and nothing taken, if it is not."""
        if not isinstance(graph.peek_ready(), DatasetTask):
            return None
        return cls.start(graph.next_ready())

    @classmethod
    def start(cls, task: DatasetTask) -> Any:
        raise NotImplementedError


class HeadStart(_FirstDataset):
    """The first dataset task, run in a thread of the driver while the workers start.

    Starting workers (a fork server that imports torch, or a Ray instance) takes
    seconds, and the first dataset (typically a collection that trains an agent)
    is the start of the longest chain of the run: the driver, which has imported
    everything already, starts it at once instead of waiting. The thread's
    messages wait in a queue until the driver's loop passes them on (in the
    driver's thread, like every other message). The result is the same: the
    task sets its own torch threads (the driver's count) and seeds what it draws
    from, as in the serial run, which runs every task in the driver.
    """

    def __init__(self, task: DatasetTask):
        self.task = task
        self.messages: queue.SimpleQueue = queue.SimpleQueue()
        self.outcome: CellOutcome | None = None
        # Set when the task has ended. Not Thread.is_alive(): a join() that Ctrl-C interrupts marks a
        # running thread as stopped (CPython 3.11), and the driver must not take its task for ended.
        self.ended = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"uges-{task.kind}-{task.name}", daemon=True)

    @classmethod
    def start(cls, task: DatasetTask) -> "HeadStart":
        """Start ``task`` in a thread of the driver."""
        head = cls(task)
        head.thread.start()
        return head

    def _run(self) -> None:
        try:
            self.outcome = run_task(self.task, self.messages.put)
        except BaseException as exc:  # run_task keeps the task's own errors; this is the driver ending
            self.outcome = CellOutcome(self.task.index, one_line(exc), self.task.kind)
        finally:
            self.ended.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` seconds (None: until it ends) for the task to end; True once it has."""
        return self.ended.wait(timeout)

    def stop(self, timeout: float = HEAD_STOP_S) -> None:
        """End the task now, as Ctrl-C ends it in a serial run, and wait (up to ``timeout``) for it to unwind.

        The run is being interrupted or has failed around it: the task stops as
        it would in the main thread (see :func:`interrupt_thread`) instead of
        running on while the command exits (a daemon thread still in torch or
        HDF5 when the interpreter shuts down can crash it).
        """
        interrupt_thread(self.thread, self.ended, timeout)

    def pump(self, graph: Any, on_message: OnMessage) -> bool:
        """Pass on the thread's messages; when it has ended, give its outcome to ``graph``. True once ended."""
        ended = self.ended.is_set()
        while True:
            try:
                on_message(self.messages.get_nowait())
            except queue.Empty:
                break
        if ended:
            graph.finish(self.task.index, self.outcome)
        return ended


class ForkedHeadStart(_FirstDataset):
    """A dataset task started at once in a process forked from the driver: :class:`HeadStart`'s interface.

    For the Ray executor's first dataset, made while the driver starts a local
    Ray instance (imports Ray, starts its processes, connects), where this
    process has not imported Ray yet: it holds none of Ray's state (a fork of a
    process that has run Ray can crash). In a thread
    of the driver that dataset shared Python's lock with that work: a thread
    spinning in Python alone got 72% of its speed while ``import ray`` ran, 71%
    while the instance's processes started (Ray's client holds the lock while
    it waits on them) and 57% during ``ray.init``, and the demo's first
    collection took 14.8-17.3 s instead of 11.4 s. A fork of the driver starts
    as fast as a thread (everything is imported; the driver has computed
    nothing, so torch has no thread pool to lose) and has its own lock. It is a
    ``--jobs`` worker (:class:`WorkerProcess`): it ignores Ctrl-C, is stopped by
    SIGTERM (its temporary files removed, its checkpoint kept) and exits with
    the driver; it writes through its own ``sys.stdout``/``sys.stderr`` (another
    thread of the driver may hold theirs at the fork). It runs one task and exits.
    """

    def __init__(self, task: DatasetTask, worker: WorkerProcess):
        self.task = task
        self.worker = worker
        self.messages: list[CellMessage] = []
        self.outcome: CellOutcome | None = None

    @classmethod
    def start(cls, task: DatasetTask) -> "ForkedHeadStart":
        """Start ``task`` in a process forked from this one."""
        worker = WorkerProcess.start(multiprocessing.get_context("fork"), fresh_stdio=True)
        worker.assign(task)
        return cls(task, worker)

    def _read(self, timeout: float | None) -> None:
        """Take what the worker sends until its outcome comes, or for up to ``timeout`` s (None: until then)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.outcome is None:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self.worker.conn.poll(left):
                return
            item = self.worker.receive()
            if isinstance(item, CellOutcome):
                if self.worker.ended:  # it died (or was stopped) without an outcome: say so, as --jobs does
                    self.messages.append(item.steps[-1])
                self.outcome = item
            else:
                self.messages.append(item)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` seconds (None: until it ends) for the task to end; True once it has."""
        self._read(timeout)
        return self.outcome is not None

    def stop(self, timeout: float = HEAD_STOP_S) -> None:
        """End the task now (SIGTERM: it unwinds as a ``--jobs`` worker does) and wait up to ``timeout`` for it."""
        if self.outcome is None:
            self.worker.terminate()
            deadline = time.monotonic() + timeout
            while self.outcome is None and time.monotonic() < deadline:
                self._read(min(0.5, max(0.0, deadline - time.monotonic())))
        self._close()

    def pump(self, graph: Any, on_message: OnMessage) -> bool:
        """Pass on the worker's messages; when it has ended, give its outcome to ``graph``. True once ended."""
        self._read(0)
        messages, self.messages = self.messages, []
        for msg in messages:
            on_message(msg)
        if self.outcome is None:
            return False
        self._close()
        graph.finish(self.task.index, self.outcome)
        return True

    def _close(self) -> None:
        """Let the worker exit (it has ended, or had its grace)."""
        self.worker.retire(5.0)


def interrupt_thread(thread: threading.Thread, ended: threading.Event, timeout: float) -> bool:
    """Raise KeyboardInterrupt in ``thread``, as Ctrl-C does in a main thread; wait up to ``timeout`` for ``ended``.

    The exception comes at the thread's next Python instruction, so that its
    task unwinds as an interrupted serial run does: the atomic writers remove
    their temporary files, a training run keeps its last checkpoint. Where it
    lands in a callback that cannot raise (a weakref callback, a ``__del__``),
    it is raised again after the callback (:mod:`uges_cli.run.executors.interrupts`), until
    this returns. True once ``ended`` is set.
    """
    if ended.is_set():
        return True
    again = redeliver_when_dropped(KeyboardInterrupt, lambda: _raise_in(thread, KeyboardInterrupt), thread)
    try:
        _raise_in(thread, KeyboardInterrupt)
        return ended.wait(timeout)
    finally:
        again()


def _raise_in(thread: threading.Thread, exc_type: type[BaseException]) -> None:
    """Raise ``exc_type`` in ``thread`` at its next Python instruction (CPython's asynchronous exception)."""
    if thread.ident is not None:
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident), ctypes.py_object(exc_type))
