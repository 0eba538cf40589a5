"""An interruption that lands inside a ``__del__`` (or a weakref callback) still stops the process, quietly.

Each check runs a short script in a fresh interpreter: the signal is sent while
a ``__del__`` runs, so that its handler raises there, where Python cannot let
an exception out. Every check also runs without the redelivery, to show that
the fault it guards against is real on this Python.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

#: An object whose ``__del__`` sends SIGNUM to this process and runs until its handler has run (inside it).
DROP_IN_DEL = """
import os, signal, sys, time
class DropsIt:
    def __del__(self):
        os.kill(os.getpid(), SIGNUM)
        # The handler runs at the first backward jump of this loop. A count, not a time: on a busy
        # machine a time window can pass before the loop jumps back once, and the handler would run
        # after __del__ instead.
        for _ in range(1_000_000):
            pass
"""


def _run(script: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                          timeout=60)


@pytest.mark.parametrize("redeliver", [True, False], ids=["redelivered", "python-alone"])
def test_ctrl_c_dropped_in_a_del_still_stops_the_command(redeliver):
    script = DROP_IN_DEL.replace("SIGNUM", "signal.SIGINT") + f"""
from uges_cli.run.executors.interrupts import resend_when_dropped
if {redeliver}:
    resend_when_dropped(KeyboardInterrupt, signal.SIGINT)
try:
    DropsIt()  # dropped at once: its __del__ runs here
    time.sleep({10 if redeliver else 3})  # the resend comes within 0.05 s; a busy machine may take longer
    print("went on")
except KeyboardInterrupt:
    print("stopped")
"""
    r = _run(script)
    if redeliver:
        assert r.stdout.strip() == "stopped", r.stdout + r.stderr
        assert "Exception ignored" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    else:  # Python alone loses the Ctrl-C, with a traceback
        assert r.stdout.strip() == "went on" and "Exception ignored" in r.stderr, r.stdout + r.stderr


@pytest.mark.parametrize("redeliver", [True, False], ids=["redelivered", "python-alone"])
def test_a_workers_sigterm_dropped_in_a_del_still_ends_its_task(redeliver):
    # A pool worker's own signal set-up (ProcessExecutor's initializer), in this process's main thread.
    script = DROP_IN_DEL.replace("SIGNUM", "signal.SIGTERM") + f"""
from uges_cli.run.executors import local
if not {redeliver}:
    local.resend_when_dropped = lambda *a: None
local._init_worker(None, os.getppid())
DropsIt()
for _ in range(300):  # 3 s of work, in steps
    time.sleep(0.01)
print("finished its task")
"""
    r = _run(script)
    if redeliver:
        assert r.returncode == 143, (r.returncode, r.stdout + r.stderr)
        assert "finished" not in r.stdout and "Exception ignored" not in r.stderr, r.stdout + r.stderr
    else:  # Python alone lets the worker run its task to the end, with a traceback
        assert r.returncode == 0 and "finished its task" in r.stdout and "Exception ignored" in r.stderr, (
            r.returncode, r.stdout + r.stderr)


def test_a_worker_whose_owner_has_gone_ends_quietly():
    # Its owner (the command) exited: the worker notices and ends, without a traceback, instead of writing on.
    script = """
import subprocess, sys, time
from uges_cli.run.executors import local
gone = subprocess.Popen([sys.executable, "-c", "pass"])
gone.wait()
local._init_worker(None, gone.pid)
time.sleep(30)
print("went on")
"""
    r = _run(script)
    assert r.returncode == 143, (r.returncode, r.stdout + r.stderr)
    assert "went on" not in r.stdout and "Traceback" not in r.stderr, r.stdout + r.stderr


def test_other_unraisable_exceptions_are_still_reported():
    r = _run("""
import signal
from uges_cli.run.executors.interrupts import resend_when_dropped
resend_when_dropped(KeyboardInterrupt, signal.SIGINT)
class Broken:
    def __del__(self):
        raise ValueError("a real bug")
Broken()
print("went on")
""")
    assert r.returncode == 0 and "went on" in r.stdout
    assert "Exception ignored" in r.stderr and "a real bug" in r.stderr, r.stderr
