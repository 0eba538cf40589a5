"""The runnable snippets of the project's documents, and how to run them as printed.

Shared by ``tests/e2e/test_readme_snippets.py`` (every document, in the main venv) and
``tests/lerobot/test_docs_page.py`` (docs/lerobot.md, in the venv with the ``lerobot``
library); the markers are described in the former's docstring.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: README.md, recipes/README.md (included by docs/recipes.md), then the site's pages.
DOCUMENTS = [README, ROOT / "recipes" / "README.md",
             *sorted(p for p in (ROOT / "docs").rglob("*.md") if "hooks" not in p.relative_to(ROOT / "docs").parts)]
SKIP_REASONS = ("long", "display", "install", "download", "gpu", "cluster", "not a command", "lerobot")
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




def run_snippet(snippet: Snippet, work: Path, env: dict[str, str]) -> None:
    """Run ``snippet`` (its set-up commands first) in ``work``; assert that each exits 0."""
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


def snippet_env() -> dict[str, str]:
    """This environment without uges's and Minari's variables, with this Python's scripts first on PATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MINARI_", "UGES_"))}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    return env
