"""An interruption that lands where Python cannot raise it is delivered again, just after.

Python raises an interruption in a thread between two of its instructions,
wherever they are: a signal's handler in the main thread, an asynchronous
exception in another. That can be inside a weakref callback or a ``__del__``
(the garbage collector runs those at any allocation). An exception raised there
cannot propagate: Python prints "Exception ignored in ..." with a traceback and
drops it. Ctrl-C (KeyboardInterrupt) would then be lost and the command would
go on; a worker's SIGTERM (SystemExit) too, and the worker would run on into a
closed pipe. :func:`redeliver_when_dropped` makes such an interruption quiet
and has it delivered again a moment later, from another thread, so that it
lands after the callback.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Any, Callable

#: How long after a dropped interruption it is delivered again (the callback has returned by then).
REDELIVER_AFTER_S = 0.05

#: (thread, interruption) -> what delivers it again. Read by the hook in whichever thread dropped one.
_resend_of: dict[tuple[threading.Thread, type[BaseException]], Callable[[], None]] = {}
_previous_hook: Any = None


def redeliver_when_dropped(exc_type: type[BaseException], resend: Callable[[], None],
                           thread: threading.Thread | None = None) -> Callable[[], None]:
    """From now on, an ``exc_type`` dropped in ``thread`` (default: the main thread) is delivered again by
    ``resend()``, called from another thread :data:`REDELIVER_AFTER_S` later. Returns what undoes this.

    ``resend`` must raise ``exc_type`` in that thread again (:func:`send_signal`
    for a signal's handler). Other unraisable exceptions are reported as before.
    """
    global _previous_hook
    key = (thread or threading.main_thread(), exc_type)
    _resend_of[key] = resend
    if sys.unraisablehook is not _hook:
        _previous_hook = sys.unraisablehook
        sys.unraisablehook = _hook
    return lambda: _resend_of.pop(key, None)


def send_signal(signum: int) -> Callable[[], None]:
    """A ``resend`` that sends ``signum`` to this process (its handler raises in the main thread)."""
    return lambda: os.kill(os.getpid(), signum)


def _hook(unraisable: Any) -> None:
    here = threading.current_thread()
    for (thread, exc_type), resend in list(_resend_of.items()):
        if thread is here and isinstance(unraisable.exc_value, exc_type):
            # Not from here: delivered now, it would be raised inside this hook, and dropped again.
            later = threading.Timer(REDELIVER_AFTER_S, _resend_if_still_asked, ((thread, exc_type), resend))
            later.daemon = True
            later.start()
            return
    (_previous_hook or sys.__unraisablehook__)(unraisable)


def _resend_if_still_asked(key: tuple[threading.Thread, type[BaseException]], resend: Callable[[], None]) -> None:
    if _resend_of.get(key) is resend:
        resend()


__all__ = ["REDELIVER_AFTER_S", "redeliver_when_dropped", "send_signal"]
