"""Errors that the CLI turns into one-line messages and exit codes.

Library code raises these for anything a user can fix (bad options, missing or
corrupt files, existing outputs). The CLI prints ``error: <message>`` on stderr
and exits with ``exit_code``; any other exception is a bug and is reported the
same way, with ``--debug`` showing its traceback.
"""


class UgesError(Exception):
    """A failure the user can act on (missing file, corrupt dataset, ...). Exit code 1."""

    exit_code = 1


class UsageError(UgesError):
    """Bad command-line usage or option values. Exit code 2, like typer's own usage errors."""

    exit_code = 2


class DiskError(UgesError):
    """A write failed for want of room or permission (full disk, quota, read-only folder).

    Raised after the partial output has been removed, so the message can promise
    that nothing was kept. Exit code 1.
    """
