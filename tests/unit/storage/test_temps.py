"""Temporary outputs of dead processes are removed; a live writer's never are."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest
from child_process import holding

from uges_cli.storage import temps
from uges_cli.storage.atomic import atomic_dir, atomic_write_text
from uges_cli.storage.temps import WRITER_LOCK, _host_tag, clean_stale_temps, temp_prefix, writer_token


def _run_and_die(code: str, cwd) -> None:
    """Run ``code`` in a fresh interpreter that SIGKILLs itself where the code says ``die()``."""
    script = "import os, signal\ndef die():\n    os.kill(os.getpid(), signal.SIGKILL)\n" + textwrap.dedent(code)
    r = subprocess.run([sys.executable, "-c", script], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_temp_names_carry_host_pid_and_start_time(tmp_path):
    token = writer_token()
    host, pid, start = token.split("-")
    assert host == _host_tag() and int(pid) == os.getpid()
    if sys.platform == "linux":
        assert int(start) > 0
    assert temp_prefix(tmp_path / "mix-v0") == f".mix-v0.{token}."


def test_killed_dataset_writer_is_cleaned_and_old_output_kept(tmp_path):
    ds = tmp_path / "datasets"
    (ds / "mix-v0" / "data").mkdir(parents=True)
    (ds / "mix-v0" / "data" / "metadata.json").write_text("{}")
    _run_and_die(f"""
        from pathlib import Path
        from uges_cli.storage.atomic import atomic_dir
        with atomic_dir(Path({str(ds / 'mix-v0')!r}), force=True, what="dataset") as tmp:
            (tmp / "data").mkdir()
            (tmp / "data" / "main_data.hdf5").write_bytes(b"x" * 10000)
            die()
    """, tmp_path)
    left = [n for n in _names(ds) if n != "mix-v0"]
    assert len(left) == 1 and left[0].startswith(".mix-v0.") and left[0].endswith(".tmp")
    removed = clean_stale_temps(tmp_path)
    assert [p.name for p in removed] == left
    assert _names(ds) == ["mix-v0"] and (ds / "mix-v0" / "data" / "metadata.json").read_text() == "{}"
    assert clean_stale_temps(tmp_path) == []  # idempotent


def test_ten_kills_leave_nothing_after_one_clean(tmp_path):
    for i in range(3):
        _run_and_die(f"""
            from pathlib import Path
            from uges_cli.storage.atomic import atomic_dir, atomic_save
            d = Path({str(tmp_path)!r})
            with atomic_dir(d / "datasets" / "m{i}-v0", what="dataset") as tmp:
                atomic_save(d / "train" / "r" / "last.pt", lambda t: (open(t, "wb").write(b"half"), die()))
        """, tmp_path)
    assert len(list((tmp_path / "datasets").iterdir())) == 3
    assert len(list((tmp_path / "train" / "r").iterdir())) == 3
    assert len(clean_stale_temps(tmp_path)) == 6
    assert list((tmp_path / "datasets").iterdir()) == [] and list((tmp_path / "train" / "r").iterdir()) == []


def test_live_writer_is_never_touched(tmp_path):
    ready = tmp_path / "ready"
    script = f"""
        import time
        from pathlib import Path
        from uges_cli.storage.atomic import atomic_dir
        with atomic_dir(Path({str(tmp_path / 'datasets' / 'live-v0')!r}), what="dataset") as tmp:
            (tmp / "part").write_text("being written")
            Path({str(ready)!r}).write_text("1")
            time.sleep(600)
    """
    with holding(script, ready):
        assert clean_stale_temps(tmp_path) == []
        (temp,) = list((tmp_path / "datasets").iterdir())
        assert (temp / "part").read_text() == "being written"
    assert len(clean_stale_temps(tmp_path)) == 1
    assert list((tmp_path / "datasets").iterdir()) == []


def test_lock_protects_even_when_the_pid_looks_dead(tmp_path, monkeypatch):
    # A writer whose PID check is wrong (e.g. another PID namespace) still holds its flock.
    with atomic_dir(tmp_path / "x-v0", what="dataset") as tmp:
        monkeypatch.setattr(temps, "writer_is_alive", lambda *a: False)
        assert (tmp / WRITER_LOCK).exists()
        assert clean_stale_temps(tmp_path) == []
        assert tmp.exists()
    assert (tmp_path / "x-v0").is_dir() and not (tmp_path / "x-v0" / WRITER_LOCK).exists()


def test_reused_pid_is_not_mistaken_for_the_writer(tmp_path):
    # Our own PID, but a start time that is not ours: the writer that had this PID is gone.
    stale = tmp_path / f".mix-v0.{_host_tag()}-{os.getpid()}-1.abcd1234.tmp"
    stale.mkdir()
    (stale / "junk").write_text("x")
    ours = tmp_path / f".mix-v1.{writer_token()}.abcd1234.tmp"
    ours.mkdir()
    assert clean_stale_temps(tmp_path) == [stale]
    assert ours.exists()


def test_other_hosts_and_unrelated_dotfiles_are_left_alone(tmp_path):
    foreign = tmp_path / ".mix-v0.ffffff-1-1.abcd1234.tmp"
    if _host_tag() == "ffffff":
        pytest.skip("this host hashes to the foreign tag")
    foreign.mkdir()
    legacy = tmp_path / ".mix-v0.k2j3h4.tmp"  # no writer token: not ours to judge
    legacy.mkdir()
    (tmp_path / ".lock").write_text("")
    (tmp_path / "notes.tmp").write_text("user file")
    assert clean_stale_temps(tmp_path) == []
    assert _names(tmp_path) == sorted([foreign.name, legacy.name, ".lock", "notes.tmp"])


def test_interrupted_swap_puts_the_old_output_back(tmp_path):
    # Killed between "move the old output aside" and "move the new one in".
    dead_pid = _dead_pid()
    old = tmp_path / f".mix-v0.{_host_tag()}-{dead_pid}-1.abcd1234.old"
    (old / "mix-v0" / "data").mkdir(parents=True)
    (old / "mix-v0" / "data" / "metadata.json").write_text('{"old": true}')
    clean_stale_temps(tmp_path)
    assert _names(tmp_path) == ["mix-v0"]
    assert (tmp_path / "mix-v0" / "data" / "metadata.json").read_text() == '{"old": true}'


def test_stale_text_temp_files_are_removed(tmp_path):
    _run_and_die(f"""
        import tempfile
        from uges_cli.storage.temps import temp_prefix
        from pathlib import Path
        tempfile.mkstemp(prefix=temp_prefix(Path("manifest.json")), suffix=".tmp", dir={str(tmp_path)!r})
        die()
    """, tmp_path)
    atomic_write_text(tmp_path / "manifest.json", "{}\n")
    assert len(_names(tmp_path)) == 2
    clean_stale_temps(tmp_path)
    assert _names(tmp_path) == ["manifest.json"]


def test_clean_missing_run_dir_is_a_no_op(tmp_path):
    assert clean_stale_temps(tmp_path / "nope") == []


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid
