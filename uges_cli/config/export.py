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


#: Dataset formats ``uges export-dataset --format`` writes.
DATASET_FORMATS = ("lerobot",)


@dataclass
class ExportDatasetConfig:
    """Options of ``uges export-dataset`` (each field's help says what it is)."""

    dataset: str = option(argument=True, help="The dataset: its name in --run-dir, its id, or a path.")
    format: str = option("lerobot", help="lerobot (the LeRobot v3.0 layout: parquet frames, meta/info.json, "
                         "stats, tasks, episodes) \\[default: lerobot].")
    out: str | None = option(None, cli_type=Path, help="The folder to write (required; it must not exist "
                             "unless --force).")
    fps: int | None = option(None, help="Frames per second of the timestamps \\[default: the env's render_fps, "
                             "else 10].", positive=True, maximum=10_000)
    task: str | None = option(None, help="The task string of every episode \\[default: the env id].")
    force: bool = option(False, help="Replace an existing output folder.")

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        from uges_cli.errors import UsageError

        if self.out is None:
            raise UsageError("--out DIR is required: the folder to write the dataset to")
        if self.format not in DATASET_FORMATS:
            raise UsageError(f"--format must be one of {', '.join(DATASET_FORMATS)}, got {self.format!r}")
        if self.task is not None and not self.task.strip():
            raise UsageError("--task must not be empty")
        check_bounds(self)
