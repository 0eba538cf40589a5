"""What every executor does, and the simplest one: the tasks one after another in this process (``--jobs 1``)."""

from __future__ import annotations

from typing import Any, Callable

from uges_cli.run.tasks import CellMessage, CellOutcome, run_task

OnMessage = Callable[[CellMessage], None]


class Executor:
    """Runs the tasks of a run's graph; a context manager for what it starts (a process pool's fork server, Ray).

    Attributes:
        name: ``serial``, ``local`` or ``ray``, for messages.
        jobs: how many tasks run at a time (at most).
        threads: torch threads of each task.
    """

    name = "executor"
    jobs = 1
    threads = 1

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def storage_token_needed(self) -> bool:
        """Whether workers may see another file system than the driver (then tasks check a token)."""
        return False

    def check_storage(self, token: tuple[str, str]) -> None:
        """Raise UgesError when a worker cannot see the driver's token (see :mod:`uges_cli.storage.shared`)."""
        return None

    def run(self, graph: Any, on_message: OnMessage) -> None:
        """Run the tasks of ``graph`` (a :class:`uges_cli.run.graph.TaskGraph`), each once, as they become ready.

        Takes tasks with ``graph.next_ready()`` and gives each outcome to
        ``graph.finish``; calls ``on_message`` in this thread for each message,
        a task's messages before its outcome. Returns when nothing is left to
        run (after ``graph.stop()``, once the running tasks are stopped). A
        task's failure is in its outcome; only the driver's own interruptions
        (Ctrl-C) and errors raise, after every task has been stopped.
        """
        raise NotImplementedError

    def describe_plan(self) -> str:
        """Where the tasks will run, in a few words (before :meth:`__enter__`)."""
        return f"{self.jobs} at a time, {self.threads} torch thread(s) each"

    def describe(self) -> str:
        """Where the tasks ran (for the manifest)."""
        return f"{self.name}: {self.describe_plan()}"


class _HookAbort(BaseException):
    """A driver callback raised inside an in-process task: stop the whole run with it.

    A BaseException, so that a task's own error handling (``except Exception``)
    does not take the driver's exception for a failure of the task.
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


def failed(task: Any, step: str, error: str, on_message: OnMessage) -> CellOutcome | list[CellOutcome]:
    """The outcome of ``task`` failed at ``step`` with ``error``, reported to the driver as its step's end
    (for a group of cells, each member's, as a list)."""
    outcomes = []
    for index in getattr(task, "indices", [task.index]):
        msg = CellMessage(index, "step", step, "failed", error)
        on_message(msg)
        outcomes.append(CellOutcome(index, error, step, [msg]))
    return outcomes if hasattr(task, "indices") else outcomes[0]


def again(step: str) -> str:
    """How a rerun continues a task stopped at ``step``."""
    return "resume the cell from its last checkpoint" if step in ("train", "eval") else "make it again"


__all__ = ["Executor", "OnMessage", "InProcessExecutor", "failed", "again"]
