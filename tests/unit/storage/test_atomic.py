"""Atomic writes: a folder has one writer at a time, and --force removes only inside the run directory."""


import pytest
from child_process import holding

from uges_cli.errors import UgesError
from uges_cli.storage.atomic import exclusive_folder, folder_in_use, safe_rmtree


def test_safe_rmtree_refuses_outside_root(tmp_path):
    root = tmp_path / "run"
    (root / "train" / "a").mkdir(parents=True)
    outside = tmp_path / "precious"
    outside.mkdir()
    (outside / "f").write_text("keep")
    with pytest.raises(Exception, match="not inside"):
        safe_rmtree(root / "train" / ".." / ".." / "precious", root)
    with pytest.raises(Exception, match="not inside"):
        safe_rmtree(root, root)
    # A symlink inside the run pointing outside is removed as a link, never followed.
    (root / "train" / "link").symlink_to(outside)
    safe_rmtree(root / "train" / "link", root)
    assert (outside / "f").read_text() == "keep" and not (root / "train" / "link").exists()
    safe_rmtree(root / "train" / "a", root)
    assert not (root / "train" / "a").exists()


def test_a_folder_has_one_writer_and_a_dead_one_does_not_block(tmp_path):
    ready = tmp_path / "ready"
    script = f"""
        import time
        from pathlib import Path
        from uges_cli.storage.atomic import exclusive_folder
        with exclusive_folder(Path({str(tmp_path)!r}), "training run"):
            Path({str(ready)!r}).write_text("1")
            time.sleep(600)
    """
    with holding(script, ready):
        assert folder_in_use(tmp_path)
        with pytest.raises(UgesError, match="is being written by another uges process"):
            with exclusive_folder(tmp_path, "training run"):
                pass
    assert not folder_in_use(tmp_path)
    with exclusive_folder(tmp_path, "training run"):
        assert folder_in_use(tmp_path)  # flock is per open file: even our own second look sees it held
