"""``uges info``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from uges_cli.config.schema import option


@dataclass
class InfoConfig:
    """Options of ``uges info`` (each field's help says what it is)."""

    target: str = option(argument=True,
                         help="A run directory, or a dataset: its name in --run-dir, its id, or a path.")
    run_dir: str | None = option(None, cli_type=Path, help="Where to look a dataset name up.")
    json: bool = option(False, help="Print the summary as JSON on stdout.")
