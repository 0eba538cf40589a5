"""``uges train`` against hostile names, full disks, damaged checkpoints and a killed first attempt."""

import errno
import os

import numpy as np
import pytest
import torch
from conftest import make_episode, write_synthetic
from run_compare import tensors
from typer.testing import CliRunner

from uges_cli.cli import app

runner = CliRunner()
TINY = ["--dataset", "soa", "--sampler", "naive", "--steps", "30", "--critics", "2", "--quantiles", "4",
        "--hidden", "8", "--batch-size", "8", "--target-update", "10", "--eval-every", "0", "--eval-episodes", "1",
        "--log-every", "10", "--checkpoint-every", "20", "--threads", "1"]


@pytest.fixture
def run(tmp_path):
    rng = np.random.default_rng(0)
    write_synthetic(tmp_path / "run" / "datasets" / "soa-v0", [make_episode(rng, 12) for _ in range(4)])
    return tmp_path / "run"


def _train(run, *extra):
    return runner.invoke(app, ["train", *TINY, "--run-dir", str(run), *extra])


def _error(r):
    lines = r.output.strip().splitlines()
    return lines[-1] if lines else ""


@pytest.mark.parametrize("name", ["../../escape", "a/b", "/tmp/abs-uges-test", "..", ".hidden", ""])
def test_names_that_would_escape_are_refused_before_anything_is_written(run, name):
    before = sorted(p.relative_to(run.parent) for p in run.parent.rglob("*"))
    r = _train(run, "--name", name)
    assert r.exit_code == 2, r.output
    # The CLI's option check or, behind it, RunDir.train_dir's: one line either way.
    assert _error(r).startswith("error: ") and "name" in _error(r) and len(r.output.strip().splitlines()) <= 2
    assert sorted(p.relative_to(run.parent) for p in run.parent.rglob("*")) == before
    assert not os.path.exists("/tmp/abs-uges-test")


def test_full_disk_at_a_checkpoint_leaves_nothing(run, monkeypatch):
    import uges_cli.commands.train_loop as loop_mod

    def full(path, write, what=None):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(loop_mod, "atomic_save", full)
    r = _train(run, "--name", "t")
    assert r.exit_code == 1
    assert _error(r) == "error: no space left on device while writing training run t; nothing was kept"
    assert not (run / "train" / "t").exists()


def test_full_disk_on_resume_keeps_the_run_resumable(run, monkeypatch):
    assert _train(run, "--name", "t", "--steps", "20").exit_code == 0
    import uges_cli.commands.train as train_mod

    real = train_mod.MetricsLog.write

    def full(self, rec):
        if rec.get("step", 0) > 20:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, rec)

    monkeypatch.setattr(train_mod.MetricsLog, "write", full)
    r = _train(run, "--name", "t", "--resume")
    assert r.exit_code == 1
    assert "no space left on device while writing training run t; it stays resumable" in _error(r)
    assert (run / "train" / "t" / "last.pt").exists()
    monkeypatch.setattr(train_mod.MetricsLog, "write", real)
    assert _train(run, "--name", "t", "--resume").exit_code == 0


@pytest.mark.parametrize("damage", ["truncate", "foreign", "tensors", "empty"])
def test_damaged_last_pt_says_what_it_is_and_how_to_go_on(run, damage):
    assert _train(run, "--name", "t", "--steps", "20").exit_code == 0
    last = run / "train" / "t" / "last.pt"
    if damage == "truncate":
        last.write_bytes(last.read_bytes()[:300])
    elif damage == "foreign":
        # a pickle that names builtins.eval: weights_only refuses it, nothing runs
        last.write_bytes(b"\x80\x04\x95\x1a\x00\x00\x00\x00\x00\x00\x00\x8c\x08builtins\x94\x8c\x04eval\x94\x93\x94.")
    elif damage == "tensors":
        torch.save({"w": torch.zeros(2)}, last)
    else:
        last.write_bytes(b"")
    r = _train(run, "--name", "t", "--resume")
    msg = _error(r)
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) <= 2, r.output
    assert "it was not loaded (use --force to start training run t again)" in msg
    assert "weights_only" not in msg and "Traceback" not in r.output


def test_killed_before_first_checkpoint_a_plain_rerun_works(run):
    # What a kill before the first checkpoint leaves: config.json and the step-0 eval line.
    assert _train(run, "--name", "ref").exit_code == 0
    t = run / "train" / "t"
    (t / "checkpoints").mkdir(parents=True)
    (t / "config.json").write_text((run / "train" / "ref" / "config.json").read_text())
    (t / "metrics.jsonl").write_text((run / "train" / "ref" / "metrics.jsonl").read_text().splitlines()[0] + "\n")
    r = _train(run, "--name", "t")
    assert r.exit_code == 0, r.output
    a = dict(tensors(torch.load(run / "train" / "ref" / "last.pt", weights_only=True)["learner"]))
    b = dict(tensors(torch.load(t / "last.pt", weights_only=True)["learner"]))
    assert a.keys() == b.keys() and len(a) > 0
    assert all(torch.equal(a[k], b[k]) for k in a)




def test_library_callers_get_the_same_guard(run):
    from uges_cli.errors import UsageError
    from uges_cli.run.run_dir import RunDir

    with pytest.raises(UsageError, match="invalid training run name"):
        RunDir(run).train_dir("../../escape")
