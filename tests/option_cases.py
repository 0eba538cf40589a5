"""Test cases made from the options' declarations (:mod:`uges_cli.config.schema`): shared by the bounds tests."""

from __future__ import annotations

import types
from dataclasses import fields
from typing import Union, get_args, get_origin, get_type_hints

from uges_cli.config.schema import meta_of


def number_kind(cls, f):
    """``int``/``float`` for a number field, ``"list"`` for a list of integers, else None."""
    hint = get_type_hints(cls)[f.name]
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    if hint in (int, float):
        return hint
    if get_origin(hint) is list and get_args(hint) == (int,):
        return "list"
    return None


def counts(cls):
    return [f for f in fields(cls) if number_kind(cls, f) in (int, "list")]


def bounded(cls):
    """Fields with a declared bound, and a value outside it."""
    out = []
    for f in fields(cls):
        m, kind = meta_of(f), number_kind(cls, f)
        if kind is None:
            continue
        if getattr(m, "maximum", None) is not None:
            bad = int(m.maximum) + 1
        elif m.interval is not None:
            bad = m.interval[1] + 1
        elif m.positive:
            bad = -1
        elif m.minimum is not None:
            bad = m.minimum - 1
        else:
            continue
        out.append((f, [bad] if kind == "list" else (float(bad) if kind is float else int(bad))))
    return out
