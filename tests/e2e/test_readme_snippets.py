"""Every snippet README.md shows is run as printed.

Snippets are the fenced ```python / ```bash / ```sh blocks and the indented (4-space)
shell blocks. They run in document order in one scratch folder (with the repo's
``recipes/`` beside it), so a later snippet sees what an earlier one made, as a reader
following the README would. An HTML comment on the line just before a snippet (it is
not rendered) tells this test what to do with it:

* ``<!-- readme-test: skip REASON -->``: not run; REASON says why, one of
  ``long`` (minutes of CPU or more), ``display`` (a window), ``install`` (makes a
  virtual environment), ``download`` (needs data from the network), ``gpu``,
  ``not a command`` (e.g. a folder layout);
* ``<!-- readme-test: setup COMMAND -->``: COMMAND runs first, hidden from the reader
  (e.g. a small collection that makes the run a snippet reads); several allowed.

Anything else runs and must exit 0.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
SKIP_REASONS = ("long", "display", "install", "download", "gpu", "cluster", "not a command")
_MARK = re.compile(r"^<!--\s*readme-test:\s*(skip|setup)\s*(.*?)\s*-->\s*$")
_FENCE = re.compile(r"^```\s*(\w*)\s*$")


@dataclass
class Snippet:
    """One runnable block of README.md."""

    line: int  # 1-based line of its first code line
    kind: str  # "python" or "shell"
    code: str
    skip: str | None = None
    setup: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        return f"README.md:{self.line} ({self.kind})"


def extract(text: str) -> list[Snippet]:
    """The snippets of a markdown text, with the markers just above each."""
    lines = text.splitlines()
    out: list[Snippet] = []
    marks: list[tuple[str, str]] = []
    i = 0

    def take_marks(snippet: Snippet) -> None:
        for what, arg in marks:
            if what == "skip":
                reason = arg.split("(")[0].strip()
                assert reason in SKIP_REASONS, f"README.md: unknown skip reason {arg!r} (known: {SKIP_REASONS})"
                snippet.skip = arg
            else:
                snippet.setup.append(arg)
        marks.clear()

    while i < len(lines):
        line = lines[i]
        mark = _MARK.match(line)
        if mark:
            marks.append((mark.group(1), mark.group(2)))
            i += 1
            continue
        fence = _FENCE.match(line)
        if fence:
            lang = fence.group(1).lower()
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            if lang in ("python", "py", "bash", "sh", "shell", "console"):
                snippet = Snippet(i + 2, "python" if lang in ("python", "py") else "shell", "\n".join(lines[i + 1 : j]))
                take_marks(snippet)
                out.append(snippet)
            else:
                marks.clear()
            i = j + 1
            continue
        prev_blank = i == 0 or not lines[i - 1].strip() or _MARK.match(lines[i - 1])
        if line.startswith("    ") and line.strip() and prev_blank and not _in_list(lines, i):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            body = [ln[4:] for ln in lines[i:j]]
            while body and not body[-1].strip():
                body.pop()
            snippet = Snippet(i + 1, "shell", "\n".join(body))
            take_marks(snippet)
            out.append(snippet)
            i = j
            continue
        if line.strip():
            marks.clear()  # a marker belongs to the snippet right after it
        i += 1
    return out


def _in_list(lines: list[str], i: int) -> bool:
    """Whether line ``i`` continues a list item (indented text under ``- ...``), not a code block."""
    k = i - 1
    while k >= 0 and (not lines[k].strip() or _MARK.match(lines[k])):
        k -= 1
    return k >= 0 and bool(re.match(r"^\s*([-*+]|\d+\.)\s", lines[k])) and not lines[k].startswith("    ")


SNIPPETS = extract(README.read_text())


def test_extraction_finds_the_readme_snippets():
    kinds = {s.kind for s in SNIPPETS}
    assert "shell" in kinds and "python" in kinds, [str(s) for s in SNIPPETS]
    # the markers this test understands, on a tiny document
    doc = ("text\n\n<!-- readme-test: skip long -->\n    uges demo\n\n<!-- readme-test: setup echo hi -->\n"
           "```python\nprint(1)\n```\n\n- a list item\n\n    continued, not code\n")
    got = extract(doc)
    assert [(s.kind, s.code, s.skip, s.setup) for s in got] == [
        ("shell", "uges demo", "long", []), ("python", "print(1)", None, ["echo hi"])]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """One folder for all snippets, in order, with recipes/ beside them and a clean environment."""
    work = tmp_path_factory.mktemp("readme")
    (work / "recipes").symlink_to(ROOT / "recipes")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MINARI_", "UGES_"))}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    return work, env


#: Snippets that cannot run here (installs, hour-long runs, a display, a cluster) are not
#: tests: each must carry a marker with its reason, and they are counted, not skipped.
RUNNABLE = [s for s in SNIPPETS if not s.skip]
NOT_RUN = [s for s in SNIPPETS if s.skip]


def test_snippets_that_are_not_run_say_why():
    # The two set-up commands are what CI's .ci/run executes; the others are long or need a cluster.
    assert RUNNABLE and all(s.skip.startswith(SKIP_REASONS) for s in NOT_RUN), [str(s) for s in NOT_RUN]


@pytest.mark.parametrize("snippet", RUNNABLE, ids=str)
def test_snippet_runs_as_printed(snippet, scratch):
    work, env = scratch
    for command in snippet.setup:
        r = subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=work, env=env, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, f"{snippet}: setup {command!r} failed:\n{r.stderr[-2000:]}"
    if snippet.kind == "python":
        cmd = [sys.executable, "-c", snippet.code]
    else:
        cmd = ["bash", "-euo", "pipefail", "-c", snippet.code]
    r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{snippet} failed as printed:\n{snippet.code}\n--- stderr:\n{r.stderr[-3000:]}"
