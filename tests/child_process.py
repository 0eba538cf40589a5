"""A child Python process that holds something (a lock, a temporary folder) until the test is done with it."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Iterator

#: Seconds a child may take to get ready: a loaded machine starts Python (and imports uges) slowly.
READY_WITHIN_S = 300


@contextlib.contextmanager
def holding(script: str, ready: Path) -> Iterator[subprocess.Popen]:
    """Run ``script`` in a child until the block ends; the block starts once the child has written ``ready``.

    ``script`` writes ``ready`` when it holds what the test needs, then sleeps.
    The child is killed (no clean-up of its own, as a crashed writer) when the block ends.
    """
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)])
    try:
        deadline = time.monotonic() + READY_WITHIN_S
        while not ready.exists():
            assert proc.poll() is None, f"the child exited with {proc.returncode} before it was ready"
            assert time.monotonic() < deadline, f"the child was not ready within {READY_WITHIN_S} s"
            time.sleep(0.05)
        yield proc
    finally:
        proc.kill()
        proc.wait()
