"""One declaration per option: a dataclass field carrying its help, flag and bounds.

Every command's configuration is a dataclass whose fields are declared with
:func:`option`. From that one declaration come the typer options
(:mod:`uges_cli.config.cli_params`), the keys and types a recipe or a
``--config`` file may hold (:func:`check_table`), the simple bounds checks
(:func:`check_bounds`, called by each config's ``validate``) and the saved
``config.json`` (``dataclasses.asdict``). Nothing here imports torch or the
commands, so the CLI can build its options without loading them.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
import types
from dataclasses import MISSING, Field, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Union, get_args, get_origin, get_type_hints

from pydantic import TypeAdapter, ValidationError

from uges_cli.errors import UgesError, UsageError


#: ``OptionMeta.cli_default`` when the command line takes the field's own default.
UNSET: Any = type("Unset", (), {"__repr__": lambda self: "UNSET"})()


@dataclass(frozen=True)
class OptionMeta:
    """What a field declares besides its name, type and default.

    Attributes:
        help: the option's help text.
        flag: its command-line spelling when it differs from ``--field-name``
            (``--critics``; a boolean pair as ``--auto-alpha/--fixed-alpha``).
        cli: whether the command line has it (False: recipe and config file only).
        cli_type: the type typer parses when it differs from the field's (``--hidden 256,256``).
        cli_default: the default typer shows and passes, when it differs from the field's.
        parse: turns the command-line value into the field's value.
        metavar: typer's placeholder for the value.
        argument: a positional argument rather than an option.
        file_type: a recipe or config file may also give the value as this type
            (a UGES threshold written as a number); ``parse_file`` converts it.
        parse_file: converts a recipe or config-file value of ``file_type``.
        positive: the value (when not None) must be > 0 (and finite).
        minimum: the value (when not None) must be >= this.
        interval: ``(low, high, brackets)``, e.g. ``(0, 1, "(]")``.
    """

    help: str = ""
    flag: str | None = None
    cli: bool = True
    cli_type: Any = None
    cli_default: Any = UNSET
    parse: Callable[[Any], Any] | None = None
    metavar: str | None = None
    argument: bool = False
    file_type: Any = None
    parse_file: Callable[[Any], Any] | None = None
    positive: bool = False
    minimum: float | None = None
    interval: tuple[float, float, str] | None = None


def option(default: Any = MISSING, *, factory: Callable[[], Any] | Any = MISSING, **meta: Any) -> Any:
    """A dataclass field declared once: its default (or ``factory``) and its :class:`OptionMeta`."""
    kw = {"metadata": {"uges": OptionMeta(**meta)}}
    if factory is not MISSING:
        return field(default_factory=factory, **kw)
    return field(default=default, **kw)


def meta_of(f: Field) -> OptionMeta:
    return f.metadata.get("uges") or OptionMeta()


def flag_of(f: Field) -> str:
    """The option's command-line name (the first of a boolean pair), used in messages too."""
    m = meta_of(f)
    return (m.flag or "--" + f.name.replace("_", "-")).split("/")[0]


def default_of(f: Field) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def field_map(cls: type) -> dict[str, Field]:
    return {f.name: f for f in fields(cls)}


# --------------------------------------------------------------------------- bounds


def check_bounds(cfg: Any) -> None:
    """Raise UsageError for the first field outside its declared bounds (None is always allowed)."""
    for f in fields(cfg):
        m, v = meta_of(f), getattr(cfg, f.name)
        if v is None or isinstance(v, (bool, str, list, dict)):
            continue
        flag = flag_of(f)
        if m.positive and not (v > 0 and math.isfinite(v)):
            raise UsageError(f"{flag} must be a positive number, got {v}")
        if m.minimum is not None and not (v >= m.minimum and math.isfinite(v)):
            raise UsageError(f"{flag} must be >= {m.minimum:g}, got {v}")
        if m.interval is not None:
            lo, hi, br = m.interval
            ok = (lo < v if br[0] == "(" else lo <= v) and (v < hi if br[1] == ")" else v <= hi)
            if not ok:
                raise UsageError(f"{flag} must be in {br[0]}{lo:g}, {hi:g}{br[1]}, got {v}")


# --------------------------------------------------------------------------- recipe and file tables


def _type_name(hint: Any) -> str:
    origin = get_origin(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(hint) if a is not type(None))
    if origin is list:
        return f"a list of {_type_name(get_args(hint)[0]).removeprefix('a ').removeprefix('an ')}s"
    if origin is dict or hint is dict:
        return "a table"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(hint, str(hint))


def describe(value: Any) -> str:
    """A value and its TOML kind, shortened, for messages: ``'many' (string)``."""
    kind = {bool: "boolean", int: "integer", float: "number", str: "string", list: "list", dict: "table"}.get(
        type(value), type(value).__name__)
    text = repr(value)
    return f"{text if len(text) <= 40 else text[:37] + '...'} ({kind})"


def table_hints(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """The keys a recipe table or config file of ``cls`` may hold, with the types it accepts."""
    hints = get_type_hints(cls)
    out = {}
    for f in fields(cls):
        if f.name not in exclude:
            m = meta_of(f)
            out[f.name] = Union[hints[f.name], m.file_type] if m.file_type is not None else hints[f.name]
    return out


def check_table(table: Any, cls: type, where: str, source: str, exclude: tuple[str, ...] = (),
                extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Check a recipe table's (or config file's) keys and value types against a config dataclass.

    Args:
        table: the parsed TOML/JSON table.
        cls: the dataclass whose fields are the allowed keys.
        where: the table's dotted name, for messages (``train``, ``collect.soa``).
        source: the file's name, for messages.
        exclude: fields the table may not set (``uges run`` sets them).
        extra: further allowed keys and their types.

    Returns:
        The table with values converted to the fields' types (an integer for a float field -> float).

    Raises:
        UsageError: an unknown key or a wrong type, naming the key.
    """
    prefix = f"{where}." if where else ""
    if not isinstance(table, dict):
        raise UsageError(f"{source}: {where or 'the file'} must be a table, got {describe(table)}")
    allowed = table_hints(cls, exclude)
    allowed.update(extra or {})
    fmap = field_map(cls)
    out = {}
    for key, value in table.items():
        if key not in allowed:
            note = " (set by uges run)" if key in exclude else ""
            raise UsageError(f"{source}: unknown key {prefix}{key}{note} (known: {', '.join(sorted(allowed))})")
        try:
            # Strict: no "3" -> 3 or 1 -> True; an integer still counts as a float (TOML's 1 for 1.0).
            value = TypeAdapter(allowed[key]).validate_python(value, strict=True)
        except ValidationError:
            raise UsageError(f"{source}: {prefix}{key} must be {_type_name(allowed[key])}, "
                             f"got {describe(value)}") from None
        m = meta_of(fmap[key]) if key in fmap else OptionMeta()
        if m.parse_file is not None and m.file_type is not None and isinstance(value, m.file_type):
            value = m.parse_file(value)
        out[key] = value
    return out


def parse_value(text: str) -> Any:
    """A ``--set`` value: a TOML value (``3``, ``true``, ``[0, 1]``, ``"x"``), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``key.path=value`` overrides to parsed TOML (a copy is returned).

    Raises:
        UsageError: an override without ``=`` or whose path runs through a value that is not a table.
    """
    data = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"--set takes key.path=value, got {item!r}")
        parts = key.split(".")
        if any(not p for p in parts):
            raise UsageError(f"--set: bad key path {key!r}")
        node = data
        for i, p in enumerate(parts[:-1]):
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise UsageError(f"--set {key}: {'.'.join(parts[: i + 1])} is {describe(nxt)}, not a table")
            node = nxt
        node[parts[-1]] = parse_value(raw.strip())
    return data


def read_table_file(path: Path | str, what: str = "config file") -> dict[str, Any]:
    """A JSON (``.json``) or TOML (anything else) file's top-level table.

    Raises:
        UsageError: missing, unreadable, not JSON/TOML, or not a table.
    """
    path = Path(path)
    if not path.exists():
        raise UsageError(f"no {what} at {path}")
    from uges_cli.storage.textfiles import read_text

    try:
        text = read_text(path, what)  # binary (NUL bytes) or not UTF-8: one line naming the file
    except UgesError as exc:
        raise UsageError(str(exc)) from None
    if not text.strip():
        raise UsageError(f"{what} {path} is empty")
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
        raise UsageError(f"{path}: not valid {kind} ({exc})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: a {what} holds a table of options, got {describe(data)}")
    return data
