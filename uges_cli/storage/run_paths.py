"""Paths a run directory records about itself are relative to it.

What a run writes (the manifest, a training run's ``config.json`` and checkpoints,
evaluation results, a mix's metadata, the report) names the run's own files
relative to the run directory, so the folder can be moved, copied or shared and
never records where it happened to lie. Paths outside the run (a dataset under
the Minari root, one imported from elsewhere) stay absolute.

Readers go through :func:`resolve_in_run`: a relative path is taken from the run
directory, an absolute one as it is (run directories written before paths
were relative stay readable and resumable).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def _absolute(path: Path | str) -> Path:
    return Path(os.path.abspath(path))


def run_relative(path: Path | str, root: Path | str) -> str:
    """``path`` relative to the run directory ``root`` (POSIX, ``.`` for the root itself) when it lies
    inside it, else absolute."""
    p, r = _absolute(path), _absolute(root)
    for a, b in ((p, r), (p.resolve(), r.resolve())):  # as spelled, then through symlinks
        try:
            return a.relative_to(b).as_posix() or "."
        except ValueError:
            continue
    return str(p)


def resolve_in_run(stored: Path | str, root: Path | str | None) -> Path:
    """A recorded path as a usable one: relative ones are taken from the run directory ``root``."""
    p = Path(stored)
    if p.is_absolute() or root is None:
        return p
    return Path(root) / p


def relativize(value: Any, root: Path | str) -> Any:
    """``value`` (JSON-like data) with every string that is an absolute path inside ``root`` made
    relative to it (see :func:`run_relative`); everything else as it is."""
    roots = {str(_absolute(root)).rstrip("/"), os.path.realpath(root).rstrip("/")}
    if isinstance(value, dict):
        return {k: relativize(v, root) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(relativize(v, root) for v in value)
    if isinstance(value, str) and os.path.isabs(value) and any(value == r or value.startswith(r + "/") for r in roots):
        return run_relative(value, root)
    return value
