"""A signal whose exception Python drops (inside a ``__del__`` or a weakref callback) is sent again, just after.

Python runs a signal's handler in the main thread between two instructions,
wherever they are: also inside a weakref callback or a ``__del__``, which the
garbage collector runs at any allocation. An exception raised there cannot
propagate: Python prints "Exception ignored in ..." with a traceback and drops
it. Ctrl-C (KeyboardInterrupt) would be lost and the command would go on; a
worker's SIGTERM (SystemExit) too, and the worker would run on.
:func:`resend_when_dropped` makes such a drop quiet and sends the signal again
a moment later to the main thread, from another thread, so that it lands after the callback.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

#: How long after a dropped interruption its signal is sent again (the callback has returned by then).
RESEND_AFTER_S = 0.05

_signal_of: dict[type[BaseException], int] = {}
_previous_hook: Any = None


def resend_when_dropped(exc_type: type[BaseException], signum: int) -> None:
    """From now on, an ``exc_type`` dropped in the main thread is followed by ``signum`` to this process.

    ``signum``'s handler must be what raised ``exc_type``. Other unraisable
    exceptions are reported as before.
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
                _send_later(exc_type, signum)
                return
    (_previous_hook or sys.__unraisablehook__)(unraisable)


def _send_later(exc_type: type[BaseException], signum: int) -> None:
    """``signum`` to the main thread in ``RESEND_AFTER_S``, from a timer thread.

    Not from here: delivered now, it would be raised inside this hook and dropped again. Starting
    the timer runs Python code that waits for the new thread; on a busy machine the resent signal
    can come back while it still waits, and be raised there: then it is scheduled once more.
    """
    main = threading.main_thread().ident
    while True:
        try:
            later = threading.Timer(RESEND_AFTER_S, signal.pthread_kill, (main, signum))
            later.daemon = True
            later.start()
            return
        except exc_type:
            continue


__all__ = ["RESEND_AFTER_S", "resend_when_dropped"]
