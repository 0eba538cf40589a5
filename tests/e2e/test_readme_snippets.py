"""Every snippet README.md and the documentation show is run as printed.

The documents are README.md, every page of the documentation site under ``docs/``
(mkdocs.yml), and recipes/README.md (the site's recipes page includes it). Snippets are the
fenced ```python / ```bash / ```sh blocks and the indented (4-space) shell blocks. Each
document's snippets run in document order in one scratch folder of its own (with the repo's
``recipes/`` beside it), so a later snippet sees what an earlier one on the same page made,
as a reader following that page would. An HTML comment on the line just before a snippet
(it is not rendered) tells this test what to do with it:

* ``<!-- readme-test: skip REASON -->``: not run; REASON says why, one of
  ``long`` (minutes of CPU or more), ``display`` (a window), ``install`` (makes a
  virtual environment), ``download`` (needs data from the network), ``gpu``,
  ``cluster``, ``not a command`` (e.g. a folder layout);
* ``<!-- readme-test: setup COMMAND -->``: COMMAND runs first, hidden from the reader
  (e.g. a small collection that makes the run a snippet reads); several allowed.

One kind of page carries no markers because ``uges report`` writes it: a kept report's
``docs/results/NAME/summary.md``. Its one snippet is the ``uges report`` command that made
it, which reads the run directory, and only the report is kept; such a snippet is classified
``report`` here (and a summary snippet that is anything else fails the test).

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
#: README.md, recipes/README.md (included by docs/recipes.md), then the site's pages.
DOCUMENTS = [README, ROOT / "recipes" / "README.md",
             *sorted(p for p in (ROOT / "docs").rglob("*.md") if "hooks" not in p.relative_to(ROOT / "docs").parts)]
SKIP_REASONS = ("long", "display", "install", "download", "gpu", "cluster", "not a command")
#: The classification of a kept report's own ``uges report`` command (see the module's docstring).
REPORT_REASON = "report (the command that made this kept report; it reads the run directory, which is not kept)"
_MARK = re.compile(r"^<!--\s*readme-test:\s*(skip|setup)\s*(.*?)\s*-->\s*$")
_FENCE = re.compile(r"^```\s*(\w*)\s*$")


@dataclass
class Snippet:
    """One runnable block of a document."""

    line: int  # 1-based line of its first code line
    kind: str  # "python" or "shell"
    code: str
    skip: str | None = None
    setup: list[str] = field(default_factory=list)
    doc: str = "README.md"  # the document, relative to the repository root

    def __str__(self) -> str:
        return f"{self.doc}:{self.line} ({self.kind})"


def extract(text: str, doc: str = "README.md") -> list[Snippet]:
    """The snippets of a markdown text, with the markers just above each."""
    lines = text.splitlines()
    out: list[Snippet] = []
    marks: list[tuple[str, str]] = []
    i = 0

    def take_marks(snippet: Snippet) -> None:
        for what, arg in marks:
            if what == "skip":
                reason = arg.split("(")[0].strip()
                assert reason in SKIP_REASONS, f"{doc}: unknown skip reason {arg!r} (known: {SKIP_REASONS})"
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
                snippet = Snippet(i + 2, "python" if lang in ("python", "py") else "shell", "\n".join(lines[i + 1 : j]), doc=doc)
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
            snippet = Snippet(i + 1, "shell", "\n".join(body), doc=doc)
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


def _is_report_summary(path: Path) -> bool:
    """A kept report's summary.md, written by ``uges report`` (docs/results/NAME/summary.md)."""
    rel = path.relative_to(ROOT).parts
    return rel[:2] == ("docs", "results") and len(rel) == 4 and rel[3] == "summary.md"


def document_snippets(path: Path) -> list[Snippet]:
    """The snippets of one document; a kept report's ``uges report`` command is classified ``report``."""
    doc = path.relative_to(ROOT).as_posix()
    snippets = extract(path.read_text(encoding="utf-8"), doc)
    if _is_report_summary(path):
        for s in snippets:
            assert s.kind == "shell" and s.code.startswith("uges report ") and "\n" not in s.code, (
                f"{s}: a report summary shows only the `uges report` command that made it, not:\n{s.code}")
            s.skip = REPORT_REASON
    return snippets


SNIPPETS = [s for path in DOCUMENTS for s in document_snippets(path)]


def test_extraction_finds_the_readme_snippets():
    kinds = {s.kind for s in SNIPPETS if s.doc == "README.md"}
    assert kinds == {"shell"}, [str(s) for s in SNIPPETS if s.doc == "README.md"]
    kinds = {s.kind for s in SNIPPETS}
    assert "shell" in kinds and "python" in kinds, [str(s) for s in SNIPPETS]
    # the site's pages are read too, each on its own (the datasets page's snippets run there)
    assert {"docs/datasets.md", "docs/environments.md", "recipes/README.md"} <= {s.doc for s in SNIPPETS}
    # the markers this test understands, on a tiny document
    doc = ("text\n\n<!-- readme-test: skip long -->\n    uges demo\n\n<!-- readme-test: setup echo hi -->\n"
           "```python\nprint(1)\n```\n\n- a list item\n\n    continued, not code\n")
    got = extract(doc)
    assert [(s.kind, s.code, s.skip, s.setup) for s in got] == [
        ("shell", "uges demo", "long", []), ("python", "print(1)", None, ["echo hi"])]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """One folder per document for its snippets, in order, with recipes/ beside them, and a clean environment."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MINARI_", "UGES_"))}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    folders: dict[str, Path] = {}

    def folder(doc: str) -> tuple[Path, dict[str, str]]:
        if doc not in folders:
            work = tmp_path_factory.mktemp(re.sub(r"\W+", "-", doc))
            (work / "recipes").symlink_to(ROOT / "recipes")
            folders[doc] = work
        return folders[doc], env

    return folder


#: Snippets that cannot run here (installs, hour-long runs, a display, a cluster) are not
#: tests: each must carry a marker with its reason, and they are counted, not skipped.
RUNNABLE = [s for s in SNIPPETS if not s.skip]
NOT_RUN = [s for s in SNIPPETS if s.skip]


def test_snippets_that_are_not_run_say_why():
    # The set-up commands are what CI's .ci/run executes; the others are long, need a cluster,
    # or are a kept report's own command.
    assert RUNNABLE and all(s.skip.startswith(SKIP_REASONS) or s.skip == REPORT_REASON for s in NOT_RUN), \
        [str(s) for s in NOT_RUN]
    # the README's tour runs, at toy scale
    assert any(s.doc == "README.md" and "uges report runs/tour" in s.code for s in RUNNABLE)


@pytest.mark.parametrize("snippet", RUNNABLE, ids=str)
def test_snippet_runs_as_printed(snippet, scratch):
    work, env = scratch(snippet.doc)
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
