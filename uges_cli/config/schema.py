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
import types
from dataclasses import MISSING, Field, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Union, get_args, get_origin, get_type_hints

import tomllib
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
            (``--critics``; a boolean pair as ``--auto-alpha/--fixed-alpha``: two switches,
            ``help`` for the first and ``off_help`` for the second).
        off_help: the help of a boolean pair's second switch.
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
        maximum: the value (when not None) must be <= this: every count and size has an
            upper bound a real machine can hold (the limits below), checked at the door.
        interval: ``(low, high, brackets)``, e.g. ``(0, 1, "(]")``.
        max_items: a list value holds at most this many items (its items have the bounds above).
        domain: what the interval is, for its message (``a fraction of optimal``).

    Every number is checked whatever other options say (a sampler or rule that does not
    read it included), and a float must be finite.
    """

    help: str = ""
    flag: str | None = None
    off_help: str = ""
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
    maximum: float | None = None
    interval: tuple[float, float, str] | None = None
    max_items: int | None = None
    domain: str | None = None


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

#: Upper bounds of counts and sizes (``maximum=``): far above any run that makes sense on one
#: machine, far below what ends in a MemoryError or a run that never finishes.
MAX_SEED = 2**32 - 1  # numpy's and torch's seeds
MAX_STEPS = 10_000_000  # gradient or env steps (a training run keeps a decision per step in memory)
MAX_EPISODES = 1_000_000  # episodes or trajectories collected, mixed or counted
MAX_EVAL_EPISODES = 1_000  # evaluation episodes run side by side, one env copy each
MAX_BATCH = 65_536
MAX_CRITICS = 1_000
MAX_QUANTILES = 1_024
MAX_WIDTH = 16_384  # a hidden layer's width
MAX_LAYERS = 16
MAX_ACTION_SAMPLES = 1_000
MAX_WINDOW = 1_000_000  # steps of signal a UGES window holds
MAX_BOOT = 100_000  # bootstrap resamples
MAX_IMAGE_SIZE = 1_024  # pixels on a side
MAX_ENVS = 1_024  # env copies stepped side by side
MAX_LIST = 1_000  # values of a sweep or a train matrix's seeds
MAX_THREADS = 1_024  # torch CPU threads
MAX_JOBS = 256  # worker processes (cells at a time)
MAX_FUSE = 1_024  # cells trained as one batched ensemble
MAX_CELLS = 100_000  # training runs of one recipe (datasets x samplers x seeds)
#: The most critic weights a training run may hold (``n_critics`` x the hidden layers), and
#: elements of the QR-DQN loss per batch (batch x critics x quantiles^2): float32 in a few GB.
MAX_PARAMETERS = 1_000_000_000
MAX_LOSS_ELEMENTS = 2_000_000_000


def _number_name(v: Any) -> str:
    return f"{v:,}" if isinstance(v, int) else f"{v:g}"


def check_number(flag: str, m: OptionMeta, v: Any) -> None:
    """Raise UsageError unless the number ``v`` of option ``flag`` is finite and within ``m``'s bounds."""
    if m.positive and not v > 0:
        raise UsageError(f"{flag} must be a positive number, got {v}")
    if m.minimum is not None and not v >= m.minimum:
        raise UsageError(f"{flag} must be >= {m.minimum:g}, got {v}")
    if m.maximum is not None and not v <= m.maximum:
        raise UsageError(f"{flag} must be at most {_number_name(m.maximum)}, got {_number_name(v)}")
    if m.interval is not None:
        lo, hi, br = m.interval
        ok = (lo < v if br[0] == "(" else lo <= v) and (v < hi if br[1] == ")" else v <= hi)
        if not ok:
            what = f"{m.domain} " if m.domain else ""
            raise UsageError(f"{flag} must be {what}in {br[0]}{lo:g}, {hi:g}{br[1]}, got {_number_name(v)}")
    if isinstance(v, float) and not math.isfinite(v):  # NaN fails every bound above; inf where none is declared
        raise UsageError(f"{flag} must be a finite number, got {v}")


def check_bounds(cfg: Any) -> None:
    """Raise UsageError for the first field outside its declared bounds (None is always allowed).

    Every field is checked, whatever the other options (a sampler or rule that does not
    read it): a float must be finite, a list's items have the field's bounds and it holds
    at most ``max_items`` of them.
    """
    for f in fields(cfg):
        m, v = meta_of(f), getattr(cfg, f.name)
        if v is None or isinstance(v, (bool, str, dict)):
            continue
        flag = flag_of(f)
        if isinstance(v, (list, tuple)):
            if m.max_items is not None and len(v) > m.max_items:
                raise UsageError(f"{flag} takes at most {m.max_items:,} values, got {len(v):,}")
            for item in v:
                if isinstance(item, (int, float)) and not isinstance(item, bool):
                    check_number(flag, m, item)
            continue
        if isinstance(v, (int, float)):
            check_number(flag, m, v)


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
