"""Damaged or foreign checkpoints, logs, recipes and configs: one line saying what the file is."""

import collections
import pickle

import pytest
import torch

from uges_cli.storage.checkpoints import CheckpointError, describe_file, load_checkpoint
from uges_cli.storage.textfiles import UnreadableFile, read_json, read_jsonl, read_text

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


# --------------------------------------------------------------------------- text files


def test_read_text_refuses_binary_and_non_utf8(tmp_path):
    p = tmp_path / "recipe.toml"
    p.write_bytes(b"[recipe]\nname = \"x\"\n")
    assert read_text(p, "recipe").startswith("[recipe]")
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(UnreadableFile, match=r"^recipe .*recipe.toml is a binary file, not text$"):
        read_text(p, "recipe")
    p.write_bytes(b"name = 1\nx = \"\xff\xfe\"\n")
    with pytest.raises(UnreadableFile, match=r"is not UTF-8 text \(byte 0xff on line 2\)"):
        read_text(p, "recipe")
    with pytest.raises(UnreadableFile, match="does not exist"):
        read_text(tmp_path / "nope.toml", "recipe")
    with pytest.raises(UnreadableFile, match="is a folder"):
        read_text(tmp_path, "recipe")


def test_read_json(tmp_path):
    p = tmp_path / "config.json"
    p.write_text('{"a": 1}')
    assert read_json(p) == {"a": 1}
    p.write_text('{"a": ')
    with pytest.raises(UnreadableFile, match=r"config.json is not valid JSON \(line 1"):
        read_json(p, "config")


def test_read_jsonl_drops_only_a_cut_last_line(tmp_path):
    p = tmp_path / "metrics.jsonl"
    p.write_text('{"step": 1}\n{"step": 2}\n{"st')
    assert read_jsonl(p) == [{"step": 1}, {"step": 2}]
    p.write_text('{"step": 1}\n\n{"step": 2}\n')
    assert read_jsonl(p) == [{"step": 1}, {"step": 2}]
    for garbage in (b'{"step": 1}\ngarbage\n{"step": 2}\n', b'\xff\xd8\xff\xe0\n{"step": 2}\n', b"[1, 2]\n"):
        p.write_bytes(garbage)
        with pytest.raises(UnreadableFile, match=r"metrics.jsonl: line \d+ is not a JSON record \(the file is damaged\)"):
            read_jsonl(p, "metrics")
    p.write_text('{"step": 1}\n{"st')
    with pytest.raises(UnreadableFile):
        read_jsonl(p, drop_cut_last_line=False)
