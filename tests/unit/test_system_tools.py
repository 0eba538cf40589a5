"""A test that needs a system program skips without it locally and fails in CI (issue 29, class 6)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from system_tools import APT_LINE, in_ci, require_tool

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("value, ci", [("true", True), ("1", True), ("yes", True), ("", False), ("false", False),
                                       ("0", False)])
def test_in_ci(monkeypatch, value, ci):
    monkeypatch.setenv("CI", value)
    assert in_ci() is ci


def test_a_missing_tool_skips_locally(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(pytest.skip.Exception, match="Xvfb is not installed"):
        require_tool("Xvfb", "xvfb")


def test_a_missing_tool_fails_in_ci(monkeypatch):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(pytest.fail.Exception, match="Xvfb is not installed .*CI must install it"):
        require_tool("Xvfb", "xvfb")


def test_a_present_tool_is_returned(monkeypatch):
    monkeypatch.setenv("CI", "true")
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")
    assert require_tool("xdotool", "xdotool") == "/usr/bin/xdotool"


def test_the_readme_states_the_system_packages_before_the_test_command():
    """The one line, and every package CI installs (.ci/run), stated before the test command."""
    readme = (ROOT / "README.md").read_text()
    test_command = readme.index('pip install torch==2.13.0 -e ".[test]" && python -m pytest')
    assert APT_LINE in readme[:test_command]
    ci = (ROOT / ".ci" / "run").read_text()
    packages = ci.split("pkgs=(", 1)[1].split(")", 1)[0].split()
    assert sorted(packages) == sorted(APT_LINE.split("-y", 1)[1].split())
