"""typer options made from a config dataclass's declarations (:mod:`uges_cli.config.schema`).

:func:`config_command` gives a function the signature typer reads (a generated
``__signature__``): one option per field, plus the command's own extra
parameters and ``--config FILE``. The function then receives only the options
the user gave (from the file, overridden by the command line), so the
dataclass stays the one place where defaults live.

Every option's default is written at the end of its help (:func:`typer_option`),
not where typer puts it: there it takes a line of its own under each option,
which in an 80-column terminal is a third of ``uges train --help``.
"""

from __future__ import annotations

import functools
import inspect
import types
from dataclasses import MISSING, Field, fields
from pathlib import Path
from typing import Any, Callable, Optional, Union, get_args, get_origin, get_type_hints

import typer
from rich.markup import escape

from uges_cli.config.schema import (
    UNSET,
    OptionMeta,
    check_table,
    default_of,
    flag_of,
    meta_of,
    read_table_file,
)
from uges_cli.errors import UsageError

CONFIG_HELP = "Options from a JSON or TOML file (keys: the option names with _, e.g. n_critics); flags override."
_KW = inspect.Parameter.KEYWORD_ONLY


def param(name: str, default: Any, annotation: Any) -> inspect.Parameter:
    """One extra parameter of a command (``default`` is a ``typer.Option`` or ``typer.Argument``)."""
    return inspect.Parameter(name, _KW, default=default, annotation=annotation)


def default_text(default: Any) -> str | None:
    """How ``--help`` shows a default, or None where there is nothing to show.

    A switch (its default is off), None and empty values show nothing, as typer
    does; a boolean pair marks its default switch itself (:func:`_pair_params`).
    """
    if isinstance(default, bool) or default is None or default is MISSING or default is ... \
            or default in ("", [], ()):
        return None
    if isinstance(default, (list, tuple)):
        return ",".join(str(v) for v in default)
    return str(default)


def typer_option(default: Any, *names: str, help: str = "", show_default: bool = True, **kw: Any) -> Any:
    """``typer.Option(default, *names, help=...)`` with the default at the end of the help text.

    There it wraps with the text; typer's own goes on a line of its own. A help
    that already states its default (``\\[default: ...]``) is left as it is.
    """
    shown = default_text(default) if show_default and "\\[default:" not in help else None
    if shown is not None:
        help = f"{help} \\[default: {escape(shown)}]" if help else f"\\[default: {escape(shown)}]"
    return typer.Option(default, *names, help=help or None, show_default=False, **kw)


def _optional(hint: Any) -> Any:
    # typer reads typing.Optional; ``int | None`` from get_type_hints is spelled the other way.
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        return Optional[args[0]] if len(args) == 1 else hint
    return hint


#: The parameter name of a boolean pair's second flag (``--fixed-alpha`` of ``auto_alpha``) ends with this.
PAIR_OFF_SUFFIX = _OFF = "__off"


def _pair_params(f: Field, m: OptionMeta, default: Any) -> dict[str, inspect.Parameter]:
    """A boolean pair ``--on/--off`` as two switches, one row each in ``--help``.

    typer would show the second name in a column of its own, as wide as the name,
    for every option of the table: ``--auto-alpha/--fixed-alpha`` alone left
    ``uges train``'s descriptions 22 characters at 80 columns.
    """
    on, off = (side.strip() for side in m.flag.split("/", 1))
    marked = [f"{text} \\[default]" if is_default else text
              for text, is_default in ((m.help, default is True), (m.off_help, default is False))]
    return {f.name: param(f.name, typer_option(False, on, help=marked[0], show_default=False), bool),
            f.name + _OFF: param(f.name + _OFF, typer_option(False, off, help=marked[1], show_default=False), bool)}


def config_params(cls: type) -> dict[str, inspect.Parameter]:
    """typer parameters for the command-line fields of ``cls``, in field order."""
    hints = get_type_hints(cls)
    out = {}
    for f in fields(cls):
        m = meta_of(f)
        if not m.cli:
            continue
        default = m.cli_default if m.cli_default is not UNSET else default_of(f)
        if m.flag and "/" in m.flag:
            out.update(_pair_params(f, m, default))
            continue
        help_text = m.help
        if default is MISSING and not m.argument:
            # Required, but it may come from --config, so it is checked after reading --config.
            default, help_text = None, f"{m.help} \\[required]"
        annotation = m.cli_type or hints[f.name]
        if default is None or m.cli_default is None:
            annotation = Optional[annotation] if get_origin(annotation) not in (Union, types.UnionType) else annotation
        annotation = _optional(annotation)
        if m.argument:
            show = "\\[default:" not in help_text  # the help states a default typer cannot show
            info = typer.Argument(... if default is MISSING else default, help=help_text, show_default=show)
        else:
            names = m.flag or flag_of(f)
            info = typer_option(... if default is MISSING else default, names, help=help_text,
                                metavar=m.metavar)
        out[f.name] = param(f.name, info, annotation)
    return out


def given_options(ctx: typer.Context, cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """The options of ``values`` that the user typed (not typer's defaults), as field values.

    Raises:
        UsageError: both switches of a boolean pair.
    """
    by_name = {f.name: f for f in fields(cls)}
    out = {}
    for name, value in values.items():
        if not was_given(ctx, name):
            continue
        if name.endswith(_OFF):  # the second switch of a pair: the field is off
            field_name = name[: -len(_OFF)]
            if field_name in out:
                on, off = meta_of(by_name[field_name]).flag.split("/", 1)
                raise UsageError(f"give one of {on} and {off}, not both")
            out[field_name] = False
            continue
        m = meta_of(by_name[name])
        if m.flag and "/" in m.flag:  # the first switch of a pair (it comes before the second)
            value = True
        elif m.parse is not None:
            value = m.parse(value)
        elif isinstance(value, Path):
            value = str(value)
        out[name] = value
    return out


def was_given(ctx: typer.Context, name: str) -> bool:
    """Whether the user typed parameter ``name`` (rather than typer filling in its default)."""
    # By name: newer typer vendors click, so its ParameterSource is not click's.
    source = ctx.get_parameter_source(name)
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


def read_config_file(path: Path, cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """A ``--config`` file's options, checked like a recipe table (unknown keys and wrong types refused)."""
    return check_table(read_table_file(path), cls, "", str(path), exclude=exclude)


def config_command(cls: type, *extra: inspect.Parameter, order: list[str] | None = None,
                   config_file: bool = True, exclude_from_file: tuple[str, ...] = (),
                   panels: dict[str, tuple[str, ...]] | None = None) -> Callable:
    """Decorate ``fn(ctx, given, **extra)`` so that typer sees ``cls``'s options and ``extra``.

    Args:
        cls: the command's config dataclass.
        extra: parameters that are not fields of ``cls`` (``--run-dir``...).
        order: names in the order ``--help`` lists them (default: fields, then extras).
        config_file: add ``--config FILE``.
        exclude_from_file: fields a ``--config`` file may not set.
        panels: ``--help`` panels after the main one, ``{title: names}``. Each panel is
            a table of its own, so its columns are only as wide as its own options need.

    ``given`` holds the options the user gave: a ``--config`` file's, overridden by
    those typed on the command line.
    """
    def decorate(fn: Callable) -> Callable:
        params = config_params(cls)
        names = list(params)
        params.update({p.name: p for p in extra})
        if config_file:
            params["config"] = param("config", typer.Option(None, "--config", help=CONFIG_HELP, metavar="FILE"),
                                     Optional[Path])
        listed = [n for n in (order or list(params)) if not n.endswith(_OFF)]
        listed += [n for n in params if n not in listed and not n.endswith(_OFF)]
        listed = [m for n in listed for m in (n, n + _OFF) if m in params]  # a pair's switches together
        for title, members in (panels or {}).items():
            for name in members:
                for m in (name, name + _OFF):
                    if m in params:
                        params[m].default.rich_help_panel = title

        @functools.wraps(fn)
        def command(ctx: typer.Context, **kw: Any) -> Any:
            typed = given_options(ctx, cls, {k: kw.pop(k) for k in names})
            file_path = kw.pop("config", None) if config_file else None
            given = {**(read_config_file(file_path, cls, exclude_from_file) if file_path else {}), **typed}
            missing = [flag_of(f) for f in fields(cls) if default_of(f) is MISSING and f.name not in given]
            if missing:
                raise UsageError(f"Missing option{'s' if len(missing) > 1 else ''} {', '.join(repr(m) for m in missing)} (on the command line or "
                                 f"in --config)")
            return fn(ctx, given, **kw)

        ctx_param = inspect.Parameter("ctx", _KW, annotation=typer.Context)
        command.__signature__ = inspect.Signature([ctx_param, *(params[n] for n in listed)])
        del command.__wrapped__  # typer must read the generated signature, not fn's
        command.__annotations__ = {}
        return command

    return decorate
