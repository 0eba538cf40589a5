"""Damaged or foreign torch files: one line saying what the file is, never loaded unsafely; saved atomically."""

import collections
import pickle

import pytest
import torch

from uges_cli.errors import UgesError
from uges_cli.storage.checkpoints import CheckpointError, atomic_torch_save, describe_file, load_checkpoint, torch_load

GOOD = {"format": 1, "step": 60, "config": "{}", "learner": {"w": torch.zeros(3)}, "sampler": "{}",
        "torch_rng": torch.get_rng_state()}


class _Foreign:
    pass


@pytest.fixture
def good(tmp_path):
    p = tmp_path / "last.pt"
    torch.save(GOOD, p)
    return p


def _refused(path, **kw):
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg and info.value.exit_code == 1
    return msg


def test_good_checkpoint_loads(good):
    state = load_checkpoint(good)
    assert state["step"] == 60 and torch.equal(state["learner"]["w"], torch.zeros(3))


@pytest.mark.parametrize("keep", [0.0, 0.1, 0.5, 0.99])
def test_truncated_checkpoint(good, keep):
    data = good.read_bytes()
    good.write_bytes(data[: int(len(data) * keep)])
    msg = _refused(good)
    assert str(good) in msg and "it was not loaded (use --force to start that training run again)" in msg
    assert ("empty" in msg) if keep == 0 else ("truncated or damaged" in msg)


def test_foreign_pickles_are_never_loaded(tmp_path):
    executed = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(executed), "w"))

    for name, obj in [("plain.pt", collections.OrderedDict(a=_Foreign())), ("evil.pt", Evil())]:
        p = tmp_path / name
        with open(p, "wb") as f:
            pickle.dump(obj, f)
        msg = _refused(p)
        assert "holds Python objects other than tensors" in msg or "pickle of Python objects" in msg
        assert "weights_only" not in msg and "trust" not in msg  # none of torch's unsafe-load advice
    p = tmp_path / "zip_foreign.pt"
    torch.save(_Foreign(), p)
    assert "holds Python objects other than tensors (not written by uges)" in _refused(p)
    assert not executed.exists()


def test_tensors_only_file_lacks_config(tmp_path):
    p = tmp_path / "last.pt"
    torch.save({"w": torch.zeros(2)}, p)
    msg = _refused(p)
    assert "has no 'format', 'step', 'config'" in msg and "not written by this uges" in msg
    torch.save([torch.zeros(2)], p)
    assert "holds a list, not a uges checkpoint" in _refused(p)
    assert load_checkpoint(_save(tmp_path, {"w": 1}), required=("w",))["w"] == 1  # callers choose the keys


def _save(tmp_path, obj):
    p = tmp_path / "custom.pt"
    torch.save(obj, p)
    return p


def test_text_directory_and_missing_files(tmp_path):
    t = tmp_path / "last.pt"
    t.write_text("not a checkpoint")
    assert "a text file, not a torch checkpoint" in _refused(t)
    assert "no checkpoint at" in _refused(tmp_path / "none.pt")
    assert "no checkpoint at" in _refused(tmp_path)  # a folder is not a checkpoint
    b = tmp_path / "bin.pt"
    b.write_bytes(bytes(range(200, 256)))
    assert "not a torch file" in describe_file(b)


def test_custom_hint(good):
    good.write_bytes(b"")
    assert _refused(good, hint="use --force for cell naive/s0", what="training checkpoint").endswith(
        "it was not loaded (use --force for cell naive/s0)")



def test_agent_files_load_weights_only_and_save_the_same_bytes(tmp_path):
    state = {"w": torch.arange(4.0), "step": 3}
    a, b = tmp_path / "a" / "agent.pt", tmp_path / "b" / "agent.pt"
    atomic_torch_save(state, a)
    atomic_torch_save(state, b)
    assert a.read_bytes() == b.read_bytes()  # the sha256 recorded with a dataset is reproducible
    assert sorted(p.name for p in a.parent.iterdir()) == ["agent.pt"]
    assert torch.equal(torch_load(a, "agent file")["w"], state["w"])
    with open(a, "wb") as f:
        pickle.dump(_Foreign(), f, protocol=2)
    with pytest.raises(UgesError, match=r"agent.pt is not a readable agent file \(.*\); retrain$") as info:
        torch_load(a, "agent file", hint="; retrain")
    assert "\n" not in str(info.value)
