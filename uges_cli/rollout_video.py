"""One episode of a policy written as a GIF or MP4, seen from the env's ``rgb_array`` camera.

The episode runs through the rollout core (:func:`uges_cli.rollout.run_episodes`)
like every other, with Gymnasium's ``RenderCollection`` wrapper keeping a frame
after the reset and after each step, so episode 0 of base seed ``seed`` is the
same episode the evaluation ran first.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any, Callable

import numpy as np
from gymnasium.wrappers import RenderCollection

from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout import BatchFunction, run_episodes


def mp4_available() -> bool:
    """Whether imageio and an MP4 backend for it (imageio-ffmpeg or PyAV) are installed."""
    return importlib.util.find_spec("imageio") is not None and (
        importlib.util.find_spec("imageio_ffmpeg") is not None or importlib.util.find_spec("av") is not None)


def check_mp4() -> None:
    """Raise UsageError when MP4 cannot be written here."""
    if not mp4_available():
        raise UsageError("MP4 needs imageio with an ffmpeg backend (pip install 'imageio[ffmpeg]'); "
                         "give a .gif path instead")


def record_video(act: Callable[[np.ndarray], np.ndarray], env_id: str, env_options: dict[str, Any],
                 path: Path, seed: int) -> tuple[int, float]:
    """Write episode 0 of base seed ``seed`` to ``path`` (GIF or MP4), atomically; returns (frames, return).

    Raises:
        UsageError: MP4 without its extra.
        UgesError: the env renders no frames.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        check_mp4()
        import imageio.v2 as imageio
    env = RenderCollection(make_env(env_id, **env_options, render_mode="rgb_array"), pop_frames=False)
    try:
        (total,) = run_episodes([env], BatchFunction(act), lambda rec: rec.running_return, lambda _: False,
                                seed=seed, episodes=1)
        frames = env.render()
        fps = float((env.metadata or {}).get("render_fps") or 10)
    finally:
        env.close()
    if not frames or frames[0] is None:
        raise UgesError(f"{env_id} did not render frames in rgb_array mode")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{suffix}")
    try:
        if suffix == ".gif":
            from PIL import Image

            images = [Image.fromarray(np.asarray(f)) for f in frames]
            # hold the last frame so the ending is visible when the GIF loops
            durations = [int(1000 / fps)] * (len(images) - 1) + [1500]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
        else:
            imageio.mimwrite(tmp, [np.asarray(f) for f in frames], fps=fps)
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(frames), float(total)
