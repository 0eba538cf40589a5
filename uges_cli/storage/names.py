"""Names that become paths: datasets, training runs, recipes, evaluations, reports.

Every name a user types that uges turns into a file or folder goes through
:func:`safe_child`, so no spelling of it (``../../x``, ``a/b``, ``/abs``, a NUL,
a look-alike Unicode letter) can make uges write, or with ``--force`` delete,
anything outside the folder the name belongs in.

The rule is one character set, ``[A-Za-z0-9][A-Za-z0-9._-]*``, at most
``MAX_NAME`` characters. ASCII only, so two names that print alike are the same
name (no Unicode normalisation or case-folding surprises across file systems).
Namespaced ids (Minari's ``monolith/expert-v0``) are allowed only where the
caller says so, each ``/``-separated part checked by the same rule.
"""

from __future__ import annotations

import re
from pathlib import Path

from uges_cli.errors import UsageError

#: Longest name: leaves room under the 255-byte file-name limit for the
#: temporary names uges builds from it (``.NAME.HOST-PID-START.XXXXXXXX.tmp``).
MAX_NAME = 100
NAME_RULE = (
    f"use ASCII letters, digits, '.', '_' and '-', starting with a letter or digit, at most {MAX_NAME} characters"
)
_PART_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def name_problem(name: object, namespaced: bool = False) -> str | None:
    """What is wrong with ``name`` as a path component (or ``/``-separated parts), or None."""
    if not isinstance(name, str):
        return f"is a {type(name).__name__}, not a string"
    if name == "":
        return "is empty"
    if "\x00" in name:
        return "contains a NUL character"
    if name.startswith("/") or name.startswith("\\") or re.match(r"^[A-Za-z]:[\\/]", name):
        return "is an absolute path"
    parts = name.split("/") if namespaced else [name]
    for part in parts:
        if part in ("..", "."):
            return f"has a '{part}' part"
        if part == "":
            return "has an empty part ('//' or a '/' at an end)"
        if part[0] in "._-":
            return f"starts with {part[0]!r}"
        if len(part) > MAX_NAME:
            return f"is {len(part)} characters long"
        if not _PART_RE.match(part):
            bad = next((c for c in part if not re.match(r"[A-Za-z0-9._-]", c)), part[0])
            if bad == "/":
                return "contains '/'"
            if not bad.isascii():
                return f"contains the non-ASCII character {bad!r}"
            if not bad.isprintable():
                return f"contains the control character {bad!r}"
            return f"contains {bad!r}"
    return None


def check_name(name: object, what: str, namespaced: bool = False) -> str:
    """Return ``name`` if it is a valid ``what`` name, else raise.

    Raises:
        UsageError: the name breaks the rule (exit code 2); the message says how.
    """
    problem = name_problem(name, namespaced)
    if problem is not None:
        rule = NAME_RULE + ("; a namespace may precede it, as in 'namespace/name'" if namespaced else "")
        raise UsageError(f"invalid {what} {name!r}: it {problem} ({rule})")
    return name  # type: ignore[return-value]


def safe_child(parent: Path | str, name: object, what: str, *, namespaced: bool = False) -> Path:
    """``parent / name`` once ``name`` is known to stay inside ``parent``.

    Args:
        parent: the folder the name belongs in (``RUN/train``, ``RUN/datasets``...).
        name: what the user typed.
        what: how to call it in the error (``training run name``, ``dataset name``).
        namespaced: allow ``ns/name`` (each part checked), for Minari dataset ids.

    Raises:
        UsageError: the name is empty, absolute, climbs out (``..``), holds ``/``
            (unless ``namespaced``), starts with ``.``, is too long, or has a
            character outside the rule.
    """
    parent = Path(parent)
    child = parent / check_name(name, what, namespaced)
    # Belt and braces: the rule above cannot produce a path outside parent.
    if parent not in child.parents:
        raise UsageError(f"invalid {what} {name!r}: it leads outside {parent}")
    return child
