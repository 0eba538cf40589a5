"""Text files (logs, configs, recipes) that are damaged or not text: one line saying what the file is."""

import pytest

from uges_cli.storage.textfiles import UnreadableFile, read_json, read_jsonl, read_text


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
