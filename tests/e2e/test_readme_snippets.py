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
  ``cluster``, ``not a command`` (e.g. a folder layout), ``lerobot`` (needs the ``lerobot``
  library: ``tests/lerobot/test_docs_page.py`` runs that page, every snippet, in its venv);
* ``<!-- readme-test: setup COMMAND -->``: COMMAND runs first, hidden from the reader
  (e.g. a small collection that makes the run a snippet reads); several allowed.

One kind of page carries no markers because ``uges report`` writes it: a kept report's
``docs/results/NAME/summary.md``. Its one snippet is the ``uges report`` command that made
it, which reads the run directory, and only the report is kept; such a snippet is classified
``report`` here (and a summary snippet that is anything else fails the test).

Anything else runs and must exit 0.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from doc_snippets import (
    DOCUMENTS,
    REPORT_REASON,
    ROOT,
    SKIP_REASONS,
    document_snippets,
    extract,
    run_snippet,
    snippet_env,
)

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
    env = snippet_env()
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
    run_snippet(snippet, work, env)
