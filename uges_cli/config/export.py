"""``uges export``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from uges_cli.config.schema import MAX_STEPS, check_bounds, option

#: Formats ``--format`` accepts, and the extension of each file.
FORMATS = {"torchscript": ".pt", "onnx": ".onnx"}


@dataclass
class ExportConfig:
    """Options of ``uges export`` (each field's help says what it is).

    The checks of ``format`` and ``checkpoint`` are :func:`uges_cli.commands.export.export_policy`'s,
    which library callers reach without this class.
    """

    target: str = option(argument=True, cli_type=Path,
                         help="A training run RUN/train/NAME (its last.pt), or a checkpoint .pt file.")
    format: str = option("torchscript", help="torchscript | onnx (pip install \"uges\\[onnx]\").")
    out: str | None = option(None, cli_type=Path, help="Output file \\[default: RUN/train/NAME/policy.pt or "
                                                       "policy.onnx; policy-STEP.* with --checkpoint].")
    checkpoint: int | None = option(None, metavar="STEP", help="Export the checkpoint of this step instead of last.pt.",
                                    minimum=0, maximum=MAX_STEPS)
    force: bool = option(False, help="Replace an existing output file.")

    def validate(self) -> None:
        """Raise UsageError on bad values (the format and the checkpoint itself: export_policy)."""
        check_bounds(self)
