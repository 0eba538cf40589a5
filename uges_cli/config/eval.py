"""``uges eval``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from uges_cli.config.schema import MAX_EVAL_EPISODES, check_bounds, option
from uges_cli.errors import UsageError

VIDEO_SUFFIXES = (".gif", ".mp4")


@dataclass
class EvalConfig:
    """Options of ``uges eval`` (each field's help says what it is)."""

    target: str = option(
        argument=True, cli_type=Path,
        help="A run directory (every training run in it), a training run (RUN/train/<name>) or a checkpoint (.pt).")
    episodes: int = option(50, help="Online episodes per checkpoint, from fixed evaluation seeds (one env copy "
                                    "each).", positive=True, maximum=MAX_EVAL_EPISODES)
    starts: str = option(
        "held-out", help="Start states: held-out (seeds no training run saw, in its data or its training-time "
                         "evaluations) | training (those of the training-time evaluations).")
    video: str | None = option(
        None, cli_type=Path,
        help="Also write the first episode, camera and top-down views with step, action and return: an .mp4 "
             "(pip install \"uges\\[video]\"), a .gif, or a folder (rl-video-episode-0.mp4 in it).")
    env: str | None = option(None, help="Refuse a checkpoint trained on another env.")
    out: str | None = option(None, cli_type=Path,
                             help="Result JSON \\[default: RUN/eval/<train-name>\\[-<step>].json].")
    force: bool = option(False, help="Replace an existing result or video.")
    device: str = option("cpu", help="cpu or cuda.")

    def validate(self) -> None:
        """Raise UsageError on bad values."""
        check_bounds(self)
        from uges_cli.rollout.evaluation import EVAL_STARTS

        if self.starts not in EVAL_STARTS:
            raise UsageError(f"--starts must be one of {', '.join(EVAL_STARTS)}, got {self.starts!r}")
        if self.video is not None:
            from uges_cli.rollout.video import video_path

            video_path(self.video)  # .gif, .mp4 or a folder
        from uges_cli.config.train import check_device

        check_device(self.device)
