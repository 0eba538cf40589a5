"""The README stays short and the documentation site stays whole (CI builds it: .ci/run).

What ``mkdocs build --strict`` checks (links, images and anchors between the site's pages)
is left to it; these tests check what it does not see, and run without MkDocs installed:
the README's length, its links as GitHub resolves them, that every page is in the site's
navigation, and the CLI reference that docs/hooks/uges_docs.py generates from the typer app.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import typer.main

from uges_cli.cli import app

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
#: README.md's limit (issue 28): the rest lives in docs/.
README_MAX_LINES = 250
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _hooks():
    spec = importlib.util.spec_from_file_location("uges_docs_hooks", DOCS / "hooks" / "uges_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_is_at_most_250_lines():
    n = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; move the detail to a page under docs/"


def test_the_readme_starts_with_the_two_set_up_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    first_snippets = re.findall(r"^    (\S.*)$", readme, re.M)[:4]
    assert first_snippets[0] == "python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 -e . && uges demo"
    assert first_snippets[2] == ('python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 -e ".[test]"'
                                 " && python -m pytest -q")
    # and says how to build the site, as .ci/run does
    docs_command = '. .venv/bin/activate && pip install -e ".[docs]" && mkdocs build --strict'
    assert f"    {docs_command}\n" in readme
    assert 'pip install -q -e ".[docs]" && mkdocs build --strict' in (ROOT / ".ci" / "run").read_text()


def test_relative_links_of_the_files_read_on_github_resolve():
    for md in (ROOT / "README.md", ROOT / "recipes" / "README.md"):
        for target in _LINK.findall(md.read_text(encoding="utf-8")):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue
            path = (md.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{md.relative_to(ROOT)} links to {target}, which does not exist"


def test_every_written_page_is_in_the_navigation():
    """Pages under docs/ (not the kept reports' generated summaries) are listed in mkdocs.yml's nav."""
    nav = set(re.findall(r"^\s*- [^:\n]+: (\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md") if "hooks" not in p.relative_to(DOCS).parts}
    written = {p for p in pages if not re.fullmatch(r"results/[^/]+/summary\.md", p)}
    assert written - nav == set(), "pages missing from mkdocs.yml's nav"
    assert nav - pages == set(), "nav entries without a page"


def test_the_cli_reference_is_every_command_help_at_80_columns():
    hooks = _hooks()
    names = [n for n, c in typer.main.get_command(app).commands.items() if not c.hidden]
    assert hooks.command_names() == names and {"collect", "train", "run", "export"} <= set(names)
    reference = hooks.cli_reference()
    headings = re.findall(r"^## (uges.*)$", reference, re.M)
    assert headings == ["uges"] + [f"uges {n}" for n in names]
    for name in names:
        assert f"Usage: uges {name} [OPTIONS]" in reference, name
    too_wide = [line for line in reference.splitlines() if len(line) > 80]
    assert not too_wide, too_wide[:3]
    assert "\x1b[" not in reference  # no terminal colours in the page


def test_the_include_marker_rewrites_links_for_the_including_page(tmp_path):
    hooks = _hooks()
    readme = ROOT / "README.md"
    text = "[a](docs/tour.md) [b](docs/results/README.md#x) [c](recipes/README.md) [d](https://x.org) [e](#top)"
    got = hooks._rewrite_links(text, readme, DOCS, DOCS.resolve(), "index.md")
    assert got == "[a](tour.md) [b](results/README.md#x) [c](recipes.md) [d](https://x.org) [e](#top)"
    got = hooks._rewrite_links("[a](../docs/cluster.md)", ROOT / "recipes" / "README.md", DOCS, DOCS.resolve(), "recipes.md")
    assert got == "[a](cluster.md)"
