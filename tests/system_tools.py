"""Tests that need a system program (Xvfb, xdotool): skipped here without it, failed in CI.

A fresh machine may lack them, and a skip there is honest; in CI (``CI`` set, as every
CI service sets it: ``CI=true``) a skip would hide that the test never ran, so a
missing tool fails the test instead. README.md's test section names the packages.
"""

from __future__ import annotations

import os
import shutil

import pytest

#: The one line that installs every system package the tests use (Debian/Ubuntu), as README.md gives it.
APT_LINE = "sudo apt-get install -y libegl1 libgl1-mesa-dri libgbm1 xvfb xauth xdotool"


def in_ci() -> bool:
    """Whether the tests run in CI: ``CI`` is set to anything but an empty, ``0``, ``false`` or ``no`` value."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require_tool(program: str, package: str) -> str:
    """The path of ``program``; without it, skip the test (locally) or fail it (in CI).

    Returns:
        The program's path (``shutil.which``).
    """
    path = shutil.which(program)
    if path is not None:
        return path
    why = f"{program} is not installed (Debian: apt-get install {package}; all of them: {APT_LINE})"
    if in_ci():
        pytest.fail(f"{why}; CI must install it (CI is set, so this test fails rather than skips)", pytrace=False)
    pytest.skip(f"{why}; CI installs it")
