"""Read the text files a user may hand uges (recipes, configs, metrics logs) with one-line errors.

A binary file, a file that is not UTF-8, or a damaged JSON line becomes a
:class:`~uges_cli.errors.UgesError` naming the file, the line and what is wrong,
instead of a ``UnicodeDecodeError`` or ``JSONDecodeError`` traceback.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from uges_cli.errors import UgesError


class UnreadableFile(UgesError):
    """A file that is missing, binary, not UTF-8, or not the JSON it should be (exit code 1)."""


def read_text(path: Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``.

    Raises:
        UnreadableFile: missing, a folder, unreadable, binary (holds NUL bytes) or not UTF-8.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UnreadableFile(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise UnreadableFile(f"{what} {path} is a folder, not a file") from None
    except OSError as exc:
        raise UnreadableFile(f"cannot read {what} {path} ({exc.strerror})") from None
    if b"\x00" in data:
        raise UnreadableFile(f"{what} {path} is a binary file, not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise UnreadableFile(f"{what} {path} is not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line})") from None


def read_json(path: Path, what: str = "JSON file") -> Any:
    """The JSON value in ``path``.

    Raises:
        UnreadableFile: see :func:`read_text`, or the text is not JSON.
    """
    text = read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UnreadableFile(f"{what} {path} is not valid JSON (line {exc.lineno}: {exc.msg})") from None


def read_jsonl(path: Path, what: str = "log", drop_cut_last_line: bool = True) -> list[dict[str, Any]]:
    """The records (JSON objects, one a line) of ``path``; blank lines are skipped.

    Args:
        drop_cut_last_line: a last line without its newline that is not JSON was
            cut by an interruption; drop it instead of failing (the writer of
            that line did not finish, so nothing it meant is lost).

    Raises:
        UnreadableFile: a line that is not a JSON object anywhere else, or a binary file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UnreadableFile(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise UnreadableFile(f"cannot read {what} {path} ({exc.strerror})") from None
    lines = data.split(b"\n")
    cut_last = not data.endswith(b"\n")
    records = []
    for n, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
            if not isinstance(rec, dict):
                raise ValueError("not an object")
        except (UnicodeDecodeError, ValueError):
            if drop_cut_last_line and cut_last and n == len(lines):
                break
            raise UnreadableFile(
                f"{what} {path}: line {n} is not a JSON record (the file is damaged)"
            ) from None
        records.append(rec)
    return records
