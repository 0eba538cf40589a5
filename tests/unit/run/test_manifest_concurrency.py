"""The manifest loses no entry when many writers record at once (threads and processes)."""

import json
import multiprocessing
import threading

from uges_cli.run.run_dir import RunDir
from uges_cli.storage.shared import check_token, storage_token

PER_WRITER = 8


def _record_many(path: str, writer: str) -> None:
    run = RunDir(path)
    for i in range(PER_WRITER):
        run.record("eval", writer=writer, i=i)


def test_concurrent_records_all_land(tmp_path):
    run = tmp_path / "run"
    ctx = multiprocessing.get_context("fork")  # record() needs no torch: forking here is safe
    procs = [ctx.Process(target=_record_many, args=(str(run), f"p{k}")) for k in range(4)]
    threads = [threading.Thread(target=_record_many, args=(str(run), f"t{k}")) for k in range(4)]
    for w in procs + threads:
        w.start()
    for w in procs + threads:
        w.join()
    assert all(p.exitcode == 0 for p in procs)
    entries = json.loads((run / "manifest.json").read_text())["entries"]
    got = sorted((e["writer"], e["i"]) for e in entries)
    want = sorted((f"{kind}{k}", i) for kind in "pt" for k in range(4) for i in range(PER_WRITER))
    assert got == want
    # each writer's entries keep their order
    for w in {e["writer"] for e in entries}:
        assert [e["i"] for e in entries if e["writer"] == w] == list(range(PER_WRITER))
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]


def test_the_storage_token_is_seen_here_and_removed(tmp_path):
    with storage_token(tmp_path) as (path, value):
        assert check_token(path, value) is None
        assert "not shared with the worker" in check_token(path, "another value")
    assert "check file is missing" in check_token(path, value)
    assert list(tmp_path.iterdir()) == []
