"""The one place uges reads text and JSON files (:mod:`uges_cli.storage.textfiles`): one line naming the file."""

from __future__ import annotations

import pytest

from uges_cli.storage.textfiles import UnreadableFile, check_fields, read_json_object, read_jsonl, read_text

BAD = {
    "binary": (b"\xff\xfe\x00garbage", "binary"),
    "not-utf8": (b"caf\xe9\n", "not UTF-8"),
    "empty": (b"", "empty"),
    "blank": (b"  \n\n", "empty"),
    "list": (b"[1, 2]", "holds a list, not a JSON object"),
    "number": (b"42", "holds a number"),
    "string": (b'"x"', "holds a string"),
    "null": (b"null", "holds null"),
    "bad-json": (b"{", "not valid JSON"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_read_json_object_refuses_each_wrong_shape_naming_the_file(tmp_path, case):
    data, expected = BAD[case]
    p = tmp_path / "thing.json"
    p.write_bytes(data)
    with pytest.raises(UnreadableFile) as exc:
        read_json_object(p, "widget file")
    msg = str(exc.value)
    assert expected in msg and str(p) in msg and msg.startswith("widget file") and "\n" not in msg


def test_read_text_names_a_folder_and_a_missing_file(tmp_path):
    with pytest.raises(UnreadableFile, match="is a folder"):
        read_text(tmp_path, "recipe")
    with pytest.raises(UnreadableFile, match="does not exist"):
        read_text(tmp_path / "nope.toml", "recipe")


def test_check_fields_names_the_key_and_what_it_holds(tmp_path):
    p = tmp_path / "c.json"
    assert check_fields({"n": 3, "x": None}, p, "config", n=int, x=str) == {"n": 3, "x": None}  # null: not set
    with pytest.raises(UnreadableFile, match=r"'n' holds a string, not a number"):
        check_fields({"n": "3"}, p, "config", n=int)
    with pytest.raises(UnreadableFile, match=r"'n' holds a boolean"):
        check_fields({"n": True}, p, "config", n=int)  # JSON true is not a count
    assert check_fields({"f": 1}, p, "config", f=(int, float))
    with pytest.raises(UnreadableFile, match=r"'path' holds a list"):
        check_fields({"path": [1]}, p, "config", path=str)  # a key may be called path


@pytest.mark.parametrize("data, ok", [
    (b'{"step": 1}\n{"step": 2}\n', [{"step": 1}, {"step": 2}]),
    (b'{"step": 1}\n{"st', [{"step": 1}]),  # a record cut by an interruption: dropped
    (b'{"step": 1}\n[1, 2]', None),  # a last line that is another JSON value: damage
    (b'{"step": 1}\n\xff\xfe\x00', None),
    (b'{"step": 1}\n42\n{"step": 3}\n', None),
])
def test_read_jsonl_drops_only_a_cut_record(tmp_path, data, ok):
    p = tmp_path / "metrics.jsonl"
    p.write_bytes(data)
    if ok is not None:
        assert read_jsonl(p, "metrics log") == ok
    else:
        with pytest.raises(UnreadableFile, match="metrics log .*metrics.jsonl"):
            read_jsonl(p, "metrics log")
