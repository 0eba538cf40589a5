"""The one place uges reads text and JSON files (:mod:`uges_cli.storage.textfiles`): one line naming the file."""

from __future__ import annotations

import pytest

from uges_cli.storage.textfiles import UnreadableFile, check_fields, read_json, read_json_object, read_jsonl, read_text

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
