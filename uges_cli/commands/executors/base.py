"""What every executor does: run a list of cells, passing their messages to the driver."""

from __future__ import annotations

from typing import Callable

from uges_cli.commands.executors.cell import CellMessage, CellOutcome, CellTask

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

    def run(self, tasks: list[CellTask], on_message: OnMessage) -> list[CellOutcome]:
        """Run every task (each once); call ``on_message`` in this thread for each message.

        Returns the outcomes in the order of ``tasks``. A cell's failure is in its
        outcome; only the driver's own interruptions raise.
        """
        raise NotImplementedError

    def describe_plan(self) -> str:
        """Where the cells will run, in a few words (before :meth:`__enter__`)."""
        return f"{self.jobs} at a time, {self.threads} torch thread(s) each"

    def describe(self) -> str:
        """Where the cells ran (for the manifest)."""
        return f"{self.name}: {self.describe_plan()}"
