"""What every ``uges`` command shares: one-line errors, exit codes, progress bars, threads.

The promise to the user: whatever goes wrong, one line ``error: ...`` on stderr
and an exit code, 2 for anything they typed wrong (typer's own usage errors
included: a missing option, ``--steps abc``, an unknown option), 1 otherwise,
130 for Ctrl-C. A traceback only with ``uges --debug``, because an exception
that is not a :class:`~uges_cli.errors.UgesError` is a bug in uges, not the
user's to read.
"""

from __future__ import annotations

import functools
import inspect
import os
import sys
import traceback
from typing import Any, Callable, Iterable

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from typer.core import TyperGroup

from uges_cli.errors import UgesError, UsageError

try:  # typer >= 0.2x vendors click; its exceptions are not click's
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover - older typer on click itself
    from click import exceptions as click_errors

err = Console(stderr=True)
#: Set by the global options and by a command before its long part (what resumes it after Ctrl-C).
state: dict[str, Any] = {"debug": False, "resume": None}


def fail(message: str, code: int) -> None:
    """Print ``error: message`` (escaped: rich must not read ``[train]`` as markup) and exit with ``code``."""
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def say(message: str, style: str | None = None, console: Console | None = None) -> None:
    """One line of plain text on stderr; brackets in it are printed as they are."""
    text = escape(message)
    (console or err).print(f"[{style}]{text}[/]" if style else text, highlight=False, soft_wrap=True)


def reflow(text: str | None) -> str | None:
    """A docstring with each paragraph on one line, so that ``--help`` wraps it to the terminal.

    typer's rich help keeps a docstring's line breaks: a line wider than the
    terminal wraps and then breaks again where the source did, leaving a word
    alone on a line at 80 columns.
    """
    if not text:
        return text
    paragraphs = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in paragraphs)


class OneLineErrors(TyperGroup):
    """The ``uges`` group: click's usage errors as one ``error:`` line instead of a panel.

    Its and its commands' help texts are reflowed (:func:`reflow`).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.help = reflow(self.help)
        for command in self.commands.values():
            command.help = reflow(command.help)

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:
        try:
            rv = super().main(args=args, prog_name=prog_name, complete_var=complete_var,
                              standalone_mode=False, **extra)
        except click_errors.NoArgsIsHelpError as exc:  # plain ``uges``: the help, as typer shows it
            from typer import rich_utils

            rich_utils.rich_format_error(exc)
            rv = exc.exit_code
        except click_errors.UsageError as exc:
            where = f" (see: {exc.ctx.command_path} --help)" if exc.ctx is not None else ""
            rv = _one_line(exc.format_message() + where, 2)
        except click_errors.ClickException as exc:
            rv = _one_line(exc.format_message(), exc.exit_code)
        except typer.Abort:
            rv = _one_line("aborted", 1)
        except BrokenPipeError:
            # The reader went away (``uges train --help | head``): nothing is left to tell it,
            # and Python must not complain when it flushes stdout at exit.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            rv = 141  # what a process killed by SIGPIPE reports (128 + 13)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


def _one_line(message: str, code: int) -> int:
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return code


def handle_errors(fn: Callable) -> Callable:
    """Run a command: a UgesError -> its one line and exit code; Ctrl-C -> how to resume, exit 130;
    anything else -> a one-line bug report (``--debug``: the traceback)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        state["resume"] = None
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except UgesError as exc:
            if state["debug"]:
                traceback.print_exc()
            fail(str(exc), exc.exit_code)
        except KeyboardInterrupt:
            fail(interrupted_message(), 130)
        except Exception as exc:  # a bug: still one line unless --debug
            if state["debug"]:
                traceback.print_exc()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            fail(f"unexpected {type(exc).__name__}: {first} (run with --debug for the traceback)", 1)

    return wrapper


def interrupted_message() -> str:
    """After Ctrl-C: the command that continues, when the command registered one (``state["resume"]``)."""
    hint = state.get("resume")
    try:
        command = hint() if callable(hint) else hint
    except Exception:  # the hint is a courtesy; never hide the interruption behind a second error
        command = None
    if command:
        return f"interrupted; resume with: {command}"
    return "interrupted; nothing half-written was left behind"


def echo_paths(results: Iterable[Any]) -> None:
    """What a command produced, a ``path`` a line on stdout (where shell pipelines read it)."""
    for r in results:
        typer.echo(str(r.path))


def progress_bar(*columns: ProgressColumn | str, transient: bool = False) -> Progress:
    """A progress display on stderr: ``columns``, then a bar, the count, elapsed time and the ETA."""
    cols = [TextColumn(c) if isinstance(c, str) else c for c in columns]
    head, tail = cols[:1], cols[1:]
    return Progress(*head, BarColumn(), MofNCompleteColumn(), *tail, TimeElapsedColumn(), TextColumn("eta"),
                    TimeRemainingColumn(), console=err, transient=transient)


THREADS_HELP = "Torch CPU threads (0 = one per core); results depend on it."


def check_threads(threads: int) -> None:
    """Refuse a --threads no machine has (0 = torch's default), before anything runs."""
    from uges_cli.config.schema import MAX_THREADS

    if not 0 <= threads <= MAX_THREADS:
        raise UsageError(f"--threads must be in [0, {MAX_THREADS:,}], got {threads:,}")


def check_jobs(jobs: int) -> None:
    """Refuse a --jobs above what a machine can hold (the lower bound: the executor's own check)."""
    from uges_cli.config.schema import MAX_JOBS

    if jobs > MAX_JOBS:
        raise UsageError(f"--jobs must be at most {MAX_JOBS:,} (cells at a time), got {jobs:,}")


def check_fuse(fuse: int) -> None:
    """Refuse a --fuse below 1 or above what a process can hold."""
    from uges_cli.config.schema import MAX_FUSE

    if not 1 <= fuse <= MAX_FUSE:
        raise UsageError(f"--fuse must be in [1, {MAX_FUSE:,}] (cells per batched ensemble), got {fuse:,}")


def set_torch_threads(threads: int) -> None:
    """Apply --threads (0 keeps torch's default)."""
    check_threads(threads)
    if threads:
        import torch

        torch.set_num_threads(threads)
