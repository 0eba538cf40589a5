"""The ``uges`` command line: parse options, call one library function, print.

Each command's options come from its config dataclass (:mod:`uges_cli.config`),
so defaults, help and checks live there once. Progress and tables go to stderr
(:mod:`uges_cli.cli.views`); the path of what a command produced goes to stdout,
so commands compose in shell pipelines. Errors are one line, exit 2 for bad
usage and 1 otherwise (:mod:`uges_cli.cli.support`); ``uges --debug ...`` shows
the traceback.

The commands are defined in :mod:`~uges_cli.cli.step_commands` (collect, info,
mix, train, eval, report, export) and :mod:`~uges_cli.cli.recipe_commands` (run,
demo), on the app of :mod:`~uges_cli.cli.typer_app`; what they print is in
:mod:`~uges_cli.cli.views` and :mod:`~uges_cli.cli.grid_progress`.
"""

from __future__ import annotations

import signal

# Importing the command modules registers their commands, in the order ``uges --help`` lists them.
from uges_cli.cli import (
    recipe_commands,  # noqa: F401
    step_commands,  # noqa: F401
)
from uges_cli.cli.typer_app import app
from uges_cli.run.executors.interrupts import resend_when_dropped


def main() -> None:
    """Console-script entry point."""
    resend_when_dropped(KeyboardInterrupt, signal.SIGINT)  # a Ctrl-C that lands in a weakref callback still stops it
    app()


__all__ = ["app", "main"]
