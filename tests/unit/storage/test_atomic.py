"""Atomic writes: a folder has one writer at a time, --force removes only inside the run directory, and
what is written gets the user's umask."""

import os

import pytest
from child_process import holding

from uges_cli.errors import UgesError
from uges_cli.storage.atomic import (
    atomic_dir,
    atomic_save,
    atomic_write_json,
    atomic_write_text,
    current_umask,
    exclusive_folder,
    folder_in_use,
    safe_rmtree,
)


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


@pytest.fixture
def umask():
    """Set the process's umask for a test (``umask(0o027)``), restored afterwards."""
    before = os.umask(0o022)
    os.umask(before)
    yield os.umask
    os.umask(before)


@pytest.mark.parametrize("mask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o027, 0o640, 0o750),
                                                       (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)],
                         ids=["022", "027", "077", "002"])
def test_written_files_and_folders_take_the_users_umask(tmp_path, umask, mask, file_mode, dir_mode):
    # mkstemp and mkdtemp make 0600 / 0700 temporary names; what they become is the user's to read
    umask(mask)
    assert current_umask() == mask
    atomic_write_text(tmp_path / "a.txt", "a")
    atomic_write_json(tmp_path / "new" / "b.json", {"b": 1})  # and a folder it had to make
    atomic_save(tmp_path / "c.bin", lambda tmp: open(tmp, "wb").write(b"c"))
    with atomic_dir(tmp_path / "d") as tmp:
        (tmp / "inside.txt").write_text("d")
    atomic_write_text(tmp_path / "a.txt", "replaced")  # replacing keeps the same modes
    modes = {p.relative_to(tmp_path).as_posix(): p.stat().st_mode & 0o777 for p in tmp_path.rglob("*")}
    assert modes == {"a.txt": file_mode, "new": dir_mode, "new/b.json": file_mode, "c.bin": file_mode,
                     "d": dir_mode, "d/inside.txt": file_mode}
