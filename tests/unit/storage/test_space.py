"""A full disk, a quota, a read-only or forbidden folder: one line, nothing kept, nothing lost.

Faults are injected (a writer or ``os.replace`` raising the errno), so the
tests run without privileges; root ignores file modes, so a read-only folder is
simulated the same way. One test uses a real 1 MiB tmpfs when it can mount one
(root on Linux) and is skipped otherwise.
"""

import errno
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from uges_cli.errors import DiskError, UgesError
from uges_cli.storage import atomic, space
from uges_cli.storage.atomic import atomic_dir, atomic_save, atomic_write_json, atomic_write_text
from uges_cli.storage.space import disk_error, guard_writes, hdf5_room, release_reserve, reserve_space, write_failure

FAULTS = [
    (errno.ENOSPC, "no space left on device"),
    (errno.EDQUOT, "disk quota exceeded"),
    (errno.EROFS, "read-only file system"),
    (errno.EACCES, "permission denied"),
]


def _listing(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


@pytest.mark.parametrize("code,reason", FAULTS)
def test_text_write_fault_keeps_the_old_file_and_no_temp(tmp_path, monkeypatch, code, reason):
    target = tmp_path / "config.json"
    target.write_text("old\n")
    real_replace = os.replace

    def failing_replace(a, b):
        raise OSError(code, os.strerror(code), str(b))

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(DiskError) as info:
        atomic_write_text(target, "new\n", what="config.json")
    monkeypatch.setattr(os, "replace", real_replace)
    msg = str(info.value)
    assert msg.startswith(reason) and msg.endswith("while writing config.json; nothing was kept"), msg
    assert "\n" not in msg and info.value.exit_code == 1
    assert target.read_text() == "old\n"
    assert _listing(tmp_path) == ["config.json"]


@pytest.mark.parametrize("code,reason", FAULTS)
def test_writer_fault_in_atomic_save(tmp_path, code, reason):
    target = tmp_path / "last.pt"
    target.write_bytes(b"previous")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half")
        raise OSError(code, os.strerror(code), tmp)

    with pytest.raises(DiskError, match=f"^{reason}.*while writing checkpoint last.pt; nothing was kept$"):
        atomic_save(target, write, what="checkpoint last.pt")
    assert target.read_bytes() == b"previous" and _listing(tmp_path) == ["last.pt"]


def test_torch_style_runtime_errors_are_recognised(tmp_path):
    # torch.save's C++ writer and libhdf5 report the errno only in their text.
    torch_msg = "[enforce fail at inline_container.cc:626] . unexpected pos 64 vs 0: No space left on device"
    hdf5_msg = "Can't decrement id ref count (file write failed: ..., errno = 28, error message = 'x')"
    assert write_failure(RuntimeError(torch_msg)) == "no space left on device"
    assert write_failure(RuntimeError(hdf5_msg)) == "no space left on device"
    assert write_failure(RuntimeError("size mismatch for weight")) is None
    assert write_failure(OSError(errno.ENOENT, "nope")) is None

    def write(tmp):
        raise RuntimeError(torch_msg)

    with pytest.raises(DiskError, match="^no space left on device while writing"):
        atomic_save(tmp_path / "x.pt", write)
    assert list(tmp_path.iterdir()) == []


def test_other_errors_pass_through_unchanged(tmp_path):
    def write(tmp):
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        atomic_save(tmp_path / "x.pt", write)
    with pytest.raises(OSError) as info, guard_writes("x"):
        raise OSError(errno.ENOENT, "missing")
    assert not isinstance(info.value, DiskError)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("code,reason", FAULTS)
@pytest.mark.parametrize("force", [False, True])
def test_dataset_folder_fault_leaves_old_output_and_no_temp(tmp_path, code, reason, force):
    dest = tmp_path / "datasets" / "mix-v0"
    if force:
        (dest / "data").mkdir(parents=True)
        (dest / "data" / "metadata.json").write_text("{}")
    before = _listing(tmp_path)
    with pytest.raises(DiskError) as info:
        with atomic_dir(dest, force=force, what="dataset") as tmp:
            (tmp / "data").mkdir()
            (tmp / "data" / "main_data.hdf5").write_bytes(b"x" * 1000)
            raise OSError(code, os.strerror(code), str(tmp / "data" / "main_data.hdf5"))
    assert str(info.value).startswith(reason)
    assert "while writing dataset mix-v0; nothing was kept" in str(info.value)
    assert _listing(tmp_path) == before


def test_read_only_run_dir_at_mkdir(tmp_path, monkeypatch):
    def no_mkdtemp(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path))

    monkeypatch.setattr(atomic.tempfile, "mkdtemp", no_mkdtemp)
    monkeypatch.setattr(atomic.tempfile, "mkstemp", no_mkdtemp)
    with pytest.raises(DiskError, match=rf"^read-only file system \({tmp_path}\) while writing dataset x-v0"):
        with atomic_dir(tmp_path / "x-v0", what="dataset"):
            pass
    with pytest.raises(DiskError, match="^read-only file system .* while writing manifest.json; nothing was kept$"):
        atomic_write_json(tmp_path / "manifest.json", {"a": 1}, what="manifest.json")
    assert list(tmp_path.iterdir()) == []


def test_disk_error_message_is_one_line():
    e = disk_error(OSError(errno.ENOSPC, "No space left on device", "/x/.a.tmp"), "dataset soa-v0")
    assert str(e) == "no space left on device while writing dataset soa-v0; nothing was kept"
    assert isinstance(e, UgesError)


def test_reserve_space_refuses_more_than_the_disk_has(tmp_path, monkeypatch):
    def full(fd, mode, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(space, "_fallocate", full)
    with pytest.raises(DiskError, match="^no space left on device while writing dataset d-v0 .*nothing was kept$"):
        reserve_space(tmp_path / "f.h5", 10 * 2**20, "dataset d-v0")


def test_reserve_space_without_fallocate_checks_free_space(tmp_path, monkeypatch):
    def unsupported(fd, mode, offset, length):
        raise OSError(errno.EOPNOTSUPP, "Operation not supported")

    monkeypatch.setattr(space, "_fallocate", unsupported)
    reserve_space(tmp_path / "f.h5", 1, "x")  # fits
    with pytest.raises(DiskError, match="no space left on device"):
        reserve_space(tmp_path / "f.h5", 2**62, "x")


def test_reserve_space_keeps_size_and_release_gives_blocks_back(tmp_path):
    f = tmp_path / "f.h5"
    f.write_bytes(b"abc")
    reserve_space(f, 2**20, "x")
    assert f.read_bytes() == b"abc"  # size unchanged: readers see the same file
    release_reserve(f)
    assert f.read_bytes() == b"abc"


def test_hdf5_room_covers_headers_and_data():
    assert hdf5_room(0, 0) >= 2**20
    assert hdf5_room(10 * 2**20, 256) > 10 * 2**20 + 256 * 14 * 2**10


# --------------------------------------------------------------------------- a real full disk

@pytest.fixture
def tiny_tmpfs(tmp_path):
    """A 1 MiB tmpfs at tmp_path/full, or a skip saying why there is none."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if sys.platform != "linux" or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root on Linux; the fault-injection tests cover the same paths")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_real_full_disk_text_and_checkpoint_writes(tiny_tmpfs):
    keep = tiny_tmpfs / "config.json"
    atomic_write_text(keep, "small\n")
    with pytest.raises(DiskError, match="^no space left on device while writing big.bin; nothing was kept$"):
        atomic_save(tiny_tmpfs / "big.bin", lambda tmp: open(tmp, "wb").write(b"x" * 4 * 2**20), what="big.bin")
    import torch

    with pytest.raises(DiskError, match="^no space left on device while writing checkpoint last.pt"):
        atomic_save(tiny_tmpfs / "last.pt", lambda tmp: torch.save({"w": torch.zeros(2**20)}, tmp),
                    what="checkpoint last.pt")
    assert keep.read_text() == "small\n" and sorted(p.name for p in tiny_tmpfs.iterdir()) == ["config.json"]


def test_real_full_disk_hdf5_is_refused_before_hdf5_writes(tiny_tmpfs):
    # Without the reservation libhdf5 segfaults at its next flush (exit 139); with it, a clean error.
    script = textwrap.dedent(f"""
        import h5py, numpy as np, sys
        from pathlib import Path
        from uges_cli.storage.atomic import atomic_dir
        from uges_cli.storage.space import hdf5_room, reserve_space
        from uges_cli.errors import DiskError
        data = np.zeros((4 * 2**20) // 8)
        try:
            with atomic_dir(Path({str(tiny_tmpfs)!r}) / "d-v0", what="dataset") as tmp:
                f = tmp / "main_data.hdf5"
                reserve_space(f, hdf5_room(data.nbytes, 1), "dataset d-v0")
                with h5py.File(f, "a") as h:
                    h["x"] = data
        except DiskError as e:
            print(e)
            sys.exit(1)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert r.stdout.startswith("no space left on device while writing dataset d-v0")
    assert r.stderr == "" and list(tiny_tmpfs.iterdir()) == []


def test_hdf5_within_reservation_succeeds_on_small_disk(tiny_tmpfs):
    import h5py

    data = np.arange(2**14, dtype=np.float64)  # 128 KiB
    with atomic_dir(tiny_tmpfs / "ok-v0", what="dataset") as tmp:
        f = tmp / "main_data.hdf5"
        reserve_space(f, 256 * 2**10, "dataset ok-v0")
        with h5py.File(f, "a") as h:
            h["x"] = data
        release_reserve(f)
    with h5py.File(tiny_tmpfs / "ok-v0" / "main_data.hdf5", "r") as h:
        np.testing.assert_array_equal(h["x"][()], data)
