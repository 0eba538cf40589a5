"""Read the text files a user may hand uges (recipes, configs, metrics logs) with one-line errors.

A binary file, a file that is not UTF-8, or a damaged JSON line becomes a
:class:`~uges_cli.errors.UgesError` naming the file, the line and what is wrong,
instead of a ``UnicodeDecodeError`` or ``JSONDecodeError`` traceback.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from uges_cli.errors import UgesError
from uges_cli.storage.atomic import atomic_write_text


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
        UnreadableFile: see :func:`read_text`, or the text is empty or not JSON.
    """
    text = read_text(path, what)
    if not text.strip():
        raise UnreadableFile(f"{what} {path} is empty (the file is damaged)")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UnreadableFile(f"{what} {path} is not valid JSON (line {exc.lineno}: {exc.msg})") from None


def json_type(value: Any) -> str:
    """How a JSON value reads in a message: 'a list', 'a string', 'null'..."""
    if value is None:
        return "null"
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "a number", float: "a number"}
    return names.get(type(value), f"a {type(value).__name__}")


def read_json_object(path: Path, what: str = "JSON file") -> dict[str, Any]:
    """The JSON object (a dict) in ``path``: every uges JSON file holds one at its top.

    Raises:
        UnreadableFile: see :func:`read_json`, or the JSON is a list, string, number or null.
    """
    data = read_json(path, what)
    if not isinstance(data, dict):
        raise UnreadableFile(f"{what} {path} holds {json_type(data)}, not a JSON object (the file is damaged)")
    return data


def check_fields(data: dict[str, Any], path: Path, what: str, /, **types: type | tuple[type, ...]) -> dict[str, Any]:
    """Check that the keys of ``data`` named in ``types`` (where present and not null) have those types.

    Raises:
        UnreadableFile: naming the file, the key and what it holds instead.
    """
    for key, kind in types.items():
        kinds = kind if isinstance(kind, tuple) else (kind,)
        value = data.get(key)
        if value is None:
            continue
        if not isinstance(value, kinds) or isinstance(value, bool) and bool not in kinds:
            wanted = " or ".join(dict.fromkeys(json_type(k()) for k in kinds))
            raise UnreadableFile(f"{what} {path}: {key!r} holds {json_type(value)}, not {wanted} "
                                 f"(the file is damaged)")
    return data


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
    if b"\x00" in data:
        raise UnreadableFile(f"{what} {path} is a binary file, not JSON lines (the file is damaged)")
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
            # Only a record cut short (it starts like one, ``{``) is dropped; a last line
            # that is some other JSON value or other bytes is damage, not an interruption.
            if drop_cut_last_line and cut_last and n == len(lines) and raw.lstrip().startswith(b"{"):
                break
            raise UnreadableFile(
                f"{what} {path}: line {n} is not a JSON record (the file is damaged)"
            ) from None
        records.append(rec)
    return records


def keep_jsonl_records(path: Path, keep: Callable[[dict[str, Any]], bool], what: str = "log") -> None:
    """Rewrite ``path`` (atomically) with the records for which ``keep`` holds, each line as written.

    A resumed writer drops what it logged past its checkpoint this way, so that
    its log is byte for byte the log of a run that was never stopped. The file
    is checked whole first (:func:`read_jsonl`: damage is an error naming it,
    and nothing is rewritten); a last line cut by the interruption is dropped.
    """
    path = Path(path)
    records = iter(read_jsonl(path, what))
    kept = []
    for line in path.read_bytes().decode("utf-8").splitlines():
        if not line.strip():
            continue
        rec = next(records, None)
        if rec is None:
            break  # the last line, cut by the interruption
        if keep(rec):
            kept.append(line)
    atomic_write_text(path, "".join(line + "\n" for line in kept))
