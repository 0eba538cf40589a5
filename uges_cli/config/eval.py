"""``uges eval``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from uges_cli.config.schema import check_bounds, option
from uges_cli.errors import UsageError

VIDEO_SUFFIXES = (".gif", ".mp4")


@dataclass
class EvalConfig:
    """Options of ``uges eval`` (each field's help says what it is)."""

    target: str = option(
        argument=True, cli_type=Path,
        help="A run directory (every training run in it), a training run (RUN/train/<name>) or a checkpoint (.pt).")
    episodes: int = option(50, help="Online episodes per checkpoint, from fixed evaluation seeds.", positive=True)
    video: str | None = option(
        None, cli_type=Path,
        help="Also write one episode from the top-down camera: a .gif, or an .mp4 when imageio is installed.")
    env: str | None = option(None, help="Refuse a checkpoint trained on another env.")
    out: str | None = option(None, cli_type=Path,
                             help="Result JSON \\[default: RUN/eval/<train-name>\\[-<step>].json].")
    force: bool = option(False, help="Replace an existing result or video.")
    device: str = option("cpu", help="cpu or cuda.")

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        check_bounds(self)
        if self.video is not None and Path(self.video).suffix.lower() not in VIDEO_SUFFIXES:
            raise UsageError(f"--video must end in .gif or .mp4, got {self.video}")
        from uges_cli.config.train import check_device

        check_device(self.device)
