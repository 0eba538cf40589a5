"""An interruption that lands where Python cannot raise it is delivered again, just after.

Python runs a signal's handler in the main thread between two of its
instructions, wherever they are, and that can be inside a weakref callback or
a ``__del__`` (the garbage collector runs those at any allocation). An
exception raised there cannot propagate: Python prints "Exception ignored in
..." with a traceback and drops it. Ctrl-C (KeyboardInterrupt) would then be
lost and the command would go on; a worker's SIGTERM (SystemExit) too, and the
worker would run on into a closed pipe. :func:`redeliver_when_dropped` makes
such an interruption quiet and sends the same signal again a moment later,
from another thread, so that it lands after the callback.
(:func:`uges_cli.commands.executors.base.interrupt_thread` does the same for the
KeyboardInterrupt it raises in one of the command's worker threads.)
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Any

#: How long after a dropped interruption the signal is sent again (the callback has returned by then).
REDELIVER_AFTER_S = 0.05

_signal_of: dict[type[BaseException], int] = {}  # the interruptions redelivered, and the signal that raises each
_previous_hook: Any = None


def redeliver_when_dropped(exc_type: type[BaseException], signum: int) -> None:
    """From now on, an ``exc_type`` dropped in the main thread is raised again by sending ``signum`` to this process.

    ``signum``'s handler must be what raised ``exc_type`` (SIGINT's default
    handler raises KeyboardInterrupt). Other unraisable exceptions are reported
    as before.
    """
    global _previous_hook
    _signal_of[exc_type] = signum
    if sys.unraisablehook is not _hook:
        _previous_hook = sys.unraisablehook
        sys.unraisablehook = _hook


def _hook(unraisable: Any) -> None:
    if threading.current_thread() is threading.main_thread():
        for exc_type, signum in _signal_of.items():
            if isinstance(unraisable.exc_value, exc_type):
                # Not from here: a signal sent now would run its handler inside this hook, and be dropped again.
                resend = threading.Timer(REDELIVER_AFTER_S, os.kill, (os.getpid(), signum))
                resend.daemon = True
                resend.start()
                return
    (_previous_hook or sys.__unraisablehook__)(unraisable)


__all__ = ["REDELIVER_AFTER_S", "redeliver_when_dropped"]
