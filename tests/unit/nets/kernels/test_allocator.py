"""uges_cli.nets.kernels.allocator: freed memory stays in the process, and user settings win."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from uges_cli.nets.kernels.allocator import user_tuned_malloc

# Allocates and frees a 40 MB buffer (above glibc's largest dynamic mmap threshold, 32 MB, so by
# default every allocation is a fresh mapping whose pages fault in again) and counts the page faults.
PROBE = r"""
import json, resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from uges_cli.nets.kernels.allocator import keep_freed_memory
    applied = keep_freed_memory()
else:
    applied = None
faults = []
for _ in range(5):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = np.empty(40 * 1024**2, np.uint8)
    a.fill(1)
    del a
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps({"applied": applied, "faults": faults}))
"""


def probe(setting: str, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, setting], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_freed_memory_is_reused_instead_of_faulted_in_again():
    default, tuned = probe("default"), probe("tuned")
    assert tuned["applied"] is True
    # glibc's default maps and unmaps the buffer each time: every use faults its pages in again
    # (fewer faults than 4 KiB pages where the kernel maps larger ones).
    again = min(default["faults"][1:])
    assert again >= 10  # one per 2 MiB page at least
    # Kept in the heap: after the first use, the same pages are reused without faulting.
    assert max(tuned["faults"][1:]) <= 0.1 * again


@pytest.mark.parametrize("environ, tuned", [
    ({}, False),
    ({"MALLOC_ARENA_MAX": "2"}, False),  # arenas: not what uges sets
    ({"MALLOC_TRIM_THRESHOLD_": "0"}, True),
    ({"MALLOC_MMAP_THRESHOLD_": "131072"}, True),
    ({"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"}, True),
    ({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2"}, False),
])
def test_user_malloc_settings_are_detected(environ, tuned):
    assert user_tuned_malloc(environ) is tuned


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_user_malloc_settings_are_left_alone():
    import os

    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(128 * 1024)}
    result = probe("tuned", env)
    assert result["applied"] is False
    # glibc maps each allocation afresh, as the user asked: at least one fault per 2 MiB huge page.
    assert min(result["faults"][1:]) >= 10
