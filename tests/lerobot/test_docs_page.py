"""docs/lerobot.md runs as printed, every snippet in order, in the venv with the ``lerobot`` library.

The main suite (``tests/e2e/test_readme_snippets.py``) runs the page's snippets that need only uges
and counts those marked ``lerobot`` as run here.
"""

from pathlib import Path

from doc_snippets import ROOT, document_snippets, run_snippet, snippet_env

PAGE = ROOT / "docs" / "lerobot.md"


def test_the_lerobot_page_runs_as_printed(tmp_path: Path):
    snippets = [s for s in document_snippets(PAGE) if s.skip is None or s.skip.startswith("lerobot")]
    assert any(s.skip and s.skip.startswith("lerobot") for s in snippets), "no snippet of the page needs lerobot"
    (tmp_path / "recipes").symlink_to(ROOT / "recipes")
    env = {**snippet_env(), "HF_HUB_OFFLINE": "1"}
    for snippet in snippets:
        run_snippet(snippet, tmp_path, env)
