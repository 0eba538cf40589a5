"""MkDocs hooks of the uges site (mkdocs.yml ``hooks:``); nothing here is part of the package.

Two markers, each an HTML comment alone on a line of a page under ``docs/``:

* ``<!-- cli-reference -->``: replaced by ``uges --help`` and ``uges COMMAND --help`` for
  every command of the typer app, rendered at build time at 80 columns, in the order
  ``uges --help`` lists them. So the reference cannot drift from the CLI: a new command or
  option appears at the next build, and a command whose help fails breaks the build.
* ``<!-- include: PATH -->``: replaced by the file PATH (relative to the repository root,
  e.g. ``README.md``), so a page of the site and a file read on GitHub are one text. Its
  relative links are rewritten to be relative to the including page. A link to a file that
  a page includes (``recipes/README.md``) goes to that page; any other link that leaves
  ``docs/`` has no target in the site, so it is reported as a warning (an error under
  ``mkdocs build --strict``).
"""

from __future__ import annotations

import logging
import os
import posixpath
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.uges_docs")

ROOT = Path(__file__).resolve().parents[2]
CLI_MARK = re.compile(r"^<!--\s*cli-reference\s*-->\s*$", re.M)
INCLUDE_MARK = re.compile(r"^<!--\s*include:\s*(\S+)\s*-->\s*$", re.M)
# [text](target) and ![alt](target); the target ends at whitespace or ')'.
_LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s]+)(\))")
#: The width the reference is rendered at (and the width its tests check).
COLUMNS = "80"


def help_text(args: list[str]) -> str:
    """What ``uges ARGS`` prints, rendered in-process at :data:`COLUMNS` columns without colour."""
    from typer.testing import CliRunner

    from uges_cli.cli import app

    env = {"COLUMNS": COLUMNS, "TERM": "dumb", "NO_COLOR": "1", "TERMINAL_WIDTH": COLUMNS}
    result = CliRunner().invoke(app, args, env=env, prog_name="uges", color=False)
    if result.exit_code != 0:
        raise RuntimeError(f"uges {' '.join(args)} exited {result.exit_code}:\n{result.output}")
    return "\n".join(line.rstrip() for line in result.output.strip("\n").splitlines())


def command_names() -> list[str]:
    """The app's visible commands, in the order ``uges --help`` lists them."""
    import typer.main

    from uges_cli.cli import app

    group = typer.main.get_command(app)
    return [name for name, cmd in group.commands.items() if not getattr(cmd, "hidden", False)]


def cli_reference() -> str:
    """The markdown of the CLI reference: one section per command, its help as printed."""
    parts = ["## uges", "", "```text", help_text(["--help"]), "```", ""]
    for name in command_names():
        parts += [f"## uges {name}", "", "```text", help_text([name, "--help"]), "```", ""]
    return "\n".join(parts)


def included_files(docs_dir: Path) -> dict[Path, Path]:
    """Each file a page of ``docs_dir`` includes, mapped to that page."""
    out: dict[Path, Path] = {}
    for page in sorted(docs_dir.rglob("*.md")):
        for m in INCLUDE_MARK.finditer(page.read_text(encoding="utf-8")):
            out.setdefault((ROOT / m.group(1)).resolve(), page.resolve())
    return out


def _rewrite_links(text: str, source: Path, page_dir: Path, docs_dir: Path, page: str) -> str:
    """Relative links of ``source``'s text, made relative to the including page's folder."""
    shown_as = included_files(docs_dir)

    def fix(m: re.Match) -> str:
        target = m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith(("#", "/")):
            return m.group(0)  # a URL, an anchor on the page, or a site-absolute path
        path, _, anchor = target.partition("#")
        resolved = (source.parent / path).resolve()
        resolved = shown_as.get(resolved, resolved)
        try:
            resolved.relative_to(docs_dir)
        except ValueError:
            log.warning("%s: the included %s links to %r, which is outside docs/ and so not in the site",
                        page, source.relative_to(ROOT), target)
            return m.group(0)
        new = posixpath.normpath(os.path.relpath(resolved, page_dir).replace(os.sep, "/"))
        if path.endswith("/") and not new.endswith("/"):
            new += "/"
        return f"{m.group(1)}{new}{'#' + anchor if anchor else ''}{m.group(3)}"

    return _LINK.sub(fix, text)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Expand the markers of one page (see the module's docstring)."""
    docs_dir = Path(config["docs_dir"]).resolve()
    page_dir = (docs_dir / page.file.src_uri).parent

    def include(m: re.Match) -> str:
        source = (ROOT / m.group(1)).resolve()
        if not source.is_file():
            log.warning("%s: include of %s: no such file", page.file.src_uri, m.group(1))
            return m.group(0)
        return _rewrite_links(source.read_text(encoding="utf-8"), source, page_dir, docs_dir, page.file.src_uri)

    markdown = INCLUDE_MARK.sub(include, markdown)
    if CLI_MARK.search(markdown):
        markdown = CLI_MARK.sub(lambda _m: cli_reference(), markdown)
    return markdown
