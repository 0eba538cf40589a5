"""What every executor does: run the tasks of a run's graph, passing their messages to the driver."""

from __future__ import annotations

import queue
import threading
from typing import Any, Callable

from uges_cli.commands.executors.cell import CellMessage, CellOutcome, one_line
from uges_cli.commands.executors.tasks import DatasetTask, run_task

OnMessage = Callable[[CellMessage], None]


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
        """Run the tasks of ``graph`` (a :class:`uges_cli.grid_order.TaskGraph`), each once, as they become ready.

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


class HeadStart:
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
        self.thread = threading.Thread(target=self._run, name=f"uges-{task.kind}-{task.name}", daemon=True)

    @classmethod
    def begin(cls, graph: Any) -> "HeadStart | None":
        """Take the graph's first ready task and start it here, if it is a dataset task (cells run on workers)."""
        first = graph.peek_ready()
        if not isinstance(first, DatasetTask):
            return None
        head = cls(graph.next_ready())
        head.thread.start()
        return head

    def _run(self) -> None:
        try:
            self.outcome = run_task(self.task, self.messages.put)
        except BaseException as exc:  # run_task keeps the task's own errors; this is the driver ending
            self.outcome = CellOutcome(self.task.index, one_line(exc), self.task.kind)

    def pump(self, graph: Any, on_message: OnMessage) -> bool:
        """Pass on the thread's messages; when it has ended, give its outcome to ``graph``. True once ended."""
        ended = not self.thread.is_alive()
        while True:
            try:
                on_message(self.messages.get_nowait())
            except queue.Empty:
                break
        if ended:
            graph.finish(self.task.index, self.outcome)
        return ended
