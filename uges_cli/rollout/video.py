"""Videos of a policy's episode that people can share: MP4 (or GIF), both views, the numbers on screen.

What a frame shows: for Monolith, the robot's camera next to the top-down view of
the arena; for other envs, the env's own ``rgb_array`` frame. Below the views, the
step, the action just taken, its reward and the return so far.

Frame rate: one frame per :data:`FRAME_SECONDS` of simulated time (at least one
per step), played at :data:`FPS` frames per second. A Monolith step is 0.6 or 1.2 s,
so it gets 3 or 6 frames and the video runs at 4x real time; the in-between
frames are rendered from configurations interpolated between the step's start
and end (``mj_differentiatePos`` / ``mj_integratePos``, so hinges and free joints
move as joints do), drawn on a scratch copy of the env's state; the env itself
is never touched. MuJoCo's Gymnasium envs step 0.05 s or less, so they get one
frame per step (real time for HalfCheetah and Ant).

Formats by extension: ``.mp4`` (H.264 through the ffmpeg inside the
``imageio-ffmpeg`` wheel: ``pip install 'uges[video]'``) and ``.gif`` (Pillow,
10 frames per second, every other frame). A folder (an existing one, or a path
ending in ``/``) gets Gymnasium ``RecordVideo``'s name, ``rl-video-episode-0.mp4``.
Frames stream to a temporary file beside the output, renamed when complete.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np

from uges_cli.errors import UgesError, UsageError

#: Frames per second of an MP4 (a GIF shows every other one), and simulated seconds per frame.
FPS = 20
FRAME_SECONDS = 0.2
GIF_FPS = 10
#: Side of each Monolith view, and of other envs' frames, in pixels.
VIEW_PIXELS = 240
OTHER_PIXELS = 384
#: Gymnasium's RecordVideo file name for episode ``i`` (its default ``name_prefix``).
RECORD_VIDEO_NAME = "rl-video-episode-{}.mp4"
FORMATS = (".mp4", ".gif")
# Monolith's cameras (uges_cli/envs/assets/monolith.xml): shown side by side.
_CAMERAS = (("camera", "ego"), ("top-down", "top"))
_BG, _FG, _GREY = (24, 24, 28), (235, 235, 235), (160, 160, 170)
_GAP, _TITLE, _FOOTER = 4, 18, 20
_SEP = "   "


def video_path(path: Path | str, episode: int = 0) -> Path:
    """Where ``--video PATH`` writes: PATH itself, or ``PATH/rl-video-episode-0.mp4`` for a folder.

    Raises:
        UsageError: an extension other than .mp4 or .gif.
    """
    text = str(path)
    p = Path(path)
    if p.is_dir() or text.endswith(("/", os.sep)):
        return p / RECORD_VIDEO_NAME.format(episode)
    if p.suffix.lower() not in FORMATS:
        raise UsageError(f"--video must end in .gif or .mp4 (or be a folder), got {p.name!r}")
    return p


def mp4_available() -> bool:
    """Whether MP4 can be written here (the ``[video]`` extra: imageio-ffmpeg)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def check_writable(path: Path) -> None:
    """Fail before any episode runs when ``path``'s format cannot be written here.

    Raises:
        UgesError: MP4 without the ``[video]`` extra (one line naming it).
    """
    if Path(path).suffix.lower() == ".mp4" and not mp4_available():
        raise UgesError("MP4 video needs the imageio-ffmpeg package: pip install 'uges[video]' (or give a .gif path)")


class VideoWriter:
    """Streams RGB frames into an MP4 or GIF at ``path``, written atomically.

    Use as a context manager: on a clean exit the temporary file replaces
    ``path``; on an error it is removed and ``path`` is as it was.
    """

    def __init__(self, path: Path, fps: int = FPS):
        self.path = Path(path)
        self.kind = self.path.suffix.lower()
        if self.kind not in FORMATS:
            raise UsageError(f"a video must end in .mp4 or .gif, got {self.path.name!r}")
        check_writable(self.path)
        self.fps = fps
        self.frames = 0
        self._offered = 0
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._mp4 = None
        self._gif: list[Any] = []

    def __enter__(self) -> "VideoWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        return self

    def add(self, frame: np.ndarray) -> None:
        """Append one ``[H, W, 3]`` uint8 frame (every frame the same size)."""
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if self.kind == ".mp4":
            if self._mp4 is None:
                import imageio_ffmpeg

                h, w = frame.shape[:2]
                self._mp4 = imageio_ffmpeg.write_frames(
                    str(self._tmp), (w, h), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p",
                    macro_block_size=2, quality=7, output_params=["-f", "mp4", "-movflags", "+faststart"],
                    ffmpeg_log_level="error")
                self._mp4.send(None)
            self._mp4.send(frame.tobytes())
        else:
            self._offered += 1
            if (self._offered - 1) % max(1, round(self.fps / GIF_FPS)):
                return
            from PIL import Image

            # Paletted now, so a long episode costs a byte per pixel while it is held.
            self._gif.append(Image.fromarray(frame).quantize(colors=256, method=Image.Quantize.MEDIANCUT))
        self.frames += 1  # frames in the file

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._finish()
                os.replace(self._tmp, self.path)
        finally:
            if self._mp4 is not None and exc_type is not None:
                with contextlib.suppress(Exception):
                    self._mp4.close()
            with contextlib.suppress(FileNotFoundError):
                self._tmp.unlink()

    def _finish(self) -> None:
        if self.frames == 0:
            raise UgesError(f"no frames to write to {self.path}")
        if self.kind == ".mp4":
            self._mp4.close()
            return
        step = 1000 // GIF_FPS
        # hold the last frame so that the ending is visible before the GIF loops
        durations = [step] * (len(self._gif) - 1) + [1500]
        self._gif[0].save(self._tmp, format="GIF", save_all=True, append_images=self._gif[1:], duration=durations,
                          loop=0)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def action_text(env: gym.Env, action: Any) -> str:
    """The action as a person reads it: Monolith's names, an index, or a short vector."""
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        names = getattr(env.unwrapped, "action_names", None)
        if names is None and getattr(env.unwrapped, "obs_mode", None) is not None:  # Monolith
            from uges_cli.envs.monolith import Action

            names = [a.name for a in Action]
        a = int(np.asarray(action).item())
        return names[a] if names is not None and 0 <= a < len(names) else str(a)
    values = np.asarray(action, dtype=float).ravel()
    shown = " ".join(f"{v:+.2f}" for v in values[:6])
    return f"[{shown}{' ...' if values.size > 6 else ''}]"


def _wrap(text: str, width_of: Callable[[str], float], room: float) -> list[str]:
    """``text``'s fields (separated by three spaces) laid out in lines no wider than ``room``."""
    lines, current = [], ""
    for field in text.split(_SEP):
        joined = f"{current}{_SEP}{field}" if current else field
        if current and width_of(joined) > room:
            lines.append(current)
            current = field
        else:
            current = joined
    return [*lines, current]


class EpisodeVideo(gym.Wrapper):
    """Renders the frames of each episode it sees into ``sink(frame)``, as the episode runs.

    Wrap the env an episode runs in (any loop: :func:`record_episode`, or the rollout
    core directly). Monolith is drawn from its ``ego`` and ``top`` cameras on its own
    model and data, so the env needs no ``render_mode``; other envs must be made
    with ``render_mode="rgb_array"``.
    """

    def __init__(self, env: gym.Env, sink: Callable[[np.ndarray], None], fps: int = FPS,
                 view_pixels: int = VIEW_PIXELS):
        super().__init__(env)
        import mujoco

        self._mujoco = mujoco
        self.sink = sink
        self.fps = fps
        base = env.unwrapped
        self._model = getattr(base, "model", None)
        self._data = getattr(base, "data", None)
        cams = set()
        if self._model is not None:
            cams = {self._model.camera(i).name for i in range(self._model.ncam)}
        self._views = [(t, c) for t, c in _CAMERAS if c in cams] if {"ego", "top"} <= cams else []
        if not self._views and env.render_mode != "rgb_array":
            raise UgesError(f"{env.spec.id if env.spec else env}: make the env with render_mode='rgb_array' "
                            "to record it")
        if not self._views and self._model is not None:
            # The env's own renderer draws shadows and reflections, ~0.2 s a frame in
            # software GL; these fields only change what is drawn, never the physics.
            self._model.light_castshadow[:] = 0
            self._model.mat_reflectance[:] = 0
        self._renderers = {}
        if self._views:
            vis = self._model.vis.global_
            size = min(view_pixels, int(vis.offwidth), int(vis.offheight))
            for _, cam in self._views:
                r = mujoco.Renderer(self._model, height=size, width=size)
                r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False  # as the env: ~10x faster in software GL
                r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                self._renderers[cam] = r
            self._scratch = mujoco.MjData(self._model)
        self.view_pixels = view_pixels
        self._font = _font(14)
        self._caption_lines: int | None = None
        self.step_index = 0
        self.episode_return = 0.0
        self.frames = 0

    # ------------------------------------------------------------------ frames
    def _views_of(self, data) -> list[tuple[str, np.ndarray]]:
        if not self._views:
            return [("", np.asarray(self.env.render()))]
        out = []
        for title, cam in self._views:
            r = self._renderers[cam]
            r.update_scene(data, camera=cam)
            out.append((title, r.render()))
        return out

    def _compose(self, views: Sequence[tuple[str, np.ndarray]], caption: str) -> np.ndarray:
        from PIL import Image, ImageDraw

        px = self.view_pixels if self._views else None
        images = [Image.fromarray(np.asarray(v)) for _, v in views]
        if px is not None:
            images = [im.resize((px, px), Image.BILINEAR) if im.size != (px, px) else im for im in images]
        title_h = _TITLE if any(t for t, _ in views) else 0
        width = sum(im.width for im in images) + _GAP * (len(images) + 1)
        measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        def wrap(text: str) -> list[str]:
            return _wrap(text, lambda t: measure.textlength(t, font=self._font), width - 2 * _GAP)

        if self._caption_lines is None:
            # Every frame must have the same size: room for the caption at its widest.
            self._caption_lines = len(wrap(self._widest_caption()))
        lines = wrap(caption)
        if len(lines) > self._caption_lines:  # wider than foreseen: keep the size, join the rest
            lines = [*lines[: self._caption_lines - 1], _SEP.join(lines[self._caption_lines - 1:])]
        footer = _FOOTER * self._caption_lines
        height = title_h + max(im.height for im in images) + footer + _GAP
        width, height = width + width % 2, height + height % 2  # H.264 wants even sides
        canvas = Image.new("RGB", (width, height), _BG)
        draw = ImageDraw.Draw(canvas)
        x = _GAP
        for (title, _), im in zip(views, images):
            if title:
                draw.text((x, 2), title, fill=_GREY, font=self._font)
            canvas.paste(im, (x, title_h))
            x += im.width + _GAP
        y = height - footer
        for line in lines:
            draw.text((_GAP, y + 2), line, fill=_FG, font=self._font)
            y += _FOOTER
        return np.asarray(canvas)

    def _widest_caption(self) -> str:
        space = self.env.action_space
        if isinstance(space, gym.spaces.Discrete):
            action = max(range(int(space.n)), key=lambda a: len(action_text(self.env, a)))
        else:
            action = -np.ones(space.shape)
        index, ret = self.step_index, self.episode_return
        self.step_index, self.episode_return = 10**6, -99999.99
        try:
            return self._caption(action, -99999.99)
        finally:
            self.step_index, self.episode_return = index, ret

    def _caption(self, action: Any = None, reward: float | None = None) -> str:
        limit = getattr(self.env.spec, "max_episode_steps", None) if self.env.spec else None
        step = f"step {self.step_index}" + (f"/{limit}" if limit else "")
        if action is None:
            return f"{step}   start   return {self.episode_return:.2f}"
        return (f"{step}   action {action_text(self.env, action)}   reward {reward:+.2f}   "
                f"return {self.episode_return:.2f}")

    def _emit(self, frame: np.ndarray) -> None:
        self.sink(frame)
        self.frames += 1

    def _in_between(self, q0: np.ndarray, t0: float, action: Any) -> None:
        """Frames between the step's start (``q0`` at time ``t0``) and its end."""
        mj = self._mujoco
        span = float(self._data.time) - t0
        n = int(round(span / FRAME_SECONDS))
        if not self._views or n <= 1:
            return
        m, d = self._model, self._scratch
        q1 = self._data.qpos.copy()
        qvel = np.zeros(m.nv)
        mj.mj_differentiatePos(m, qvel, 1.0, q0, q1)
        for j in range(m.njnt):  # a hinge wrapped to [-pi, pi) by the env turns the short way
            if m.jnt_type[j] == mj.mjtJoint.mjJNT_HINGE:
                k = m.jnt_dofadr[j]
                qvel[k] = (qvel[k] + np.pi) % (2 * np.pi) - np.pi
        caption = self._caption(action, 0.0).rsplit("   reward", 1)[0] + "   ..."
        for i in range(1, n):
            d.qpos[:] = q0
            mj.mj_integratePos(m, d.qpos, qvel, i / n)
            mj.mj_forward(m, d)
            self._emit(self._compose(self._views_of(d), caption))

    # ---------------------------------------------------------------- gym API
    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.step_index, self.episode_return = 0, 0.0
        self._emit(self._compose(self._views_of(self._data), self._caption()))
        return obs, info

    def step(self, action):
        q0 = self._data.qpos.copy() if self._views else None
        t0 = float(self._data.time) if self._data is not None else 0.0
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_index += 1
        if q0 is not None:
            self._in_between(q0, t0, action)
        self.episode_return += float(reward)
        self._emit(self._compose(self._views_of(self._data), self._caption(action, float(reward))))
        return obs, reward, terminated, truncated, info

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        return super().close()


def record_episode(act: Callable[[np.ndarray], np.ndarray], env_id: str, env_options: dict[str, Any],
                   path: Path | str, seed: int) -> tuple[Path, int, float]:
    """Run episode 0 of base seed ``seed`` with the batch policy ``act`` and write its video.

    The episode runs through the rollout core (:func:`uges_cli.rollout.core.run_episodes`),
    so it is the first episode of an evaluation with the same seed.

    Returns:
        ``(path written, frames, return)``.

    Raises:
        UsageError: a path that is neither .mp4, .gif nor a folder.
        UgesError: MP4 without the ``[video]`` extra; the env renders nothing.
    """
    from uges_cli.envs.make import make_env
    from uges_cli.rollout.core import BatchFunction, run_episodes

    dest = video_path(path)
    check_writable(dest)
    with VideoWriter(dest, FPS) as writer:
        base = make_env(env_id, **env_options)
        cameras = _camera_names(base)
        if not {"ego", "top"} <= cameras:  # no Monolith cameras: the env's own frames
            base.close()
            # MuJoCo envs take a frame size (their default 480 pixels is slow in software
            # GL) and a camera: Gymnasium's locomotion models carry "track", which follows
            # the body, where their default free camera lets it run out of the picture.
            frame = {"width": OTHER_PIXELS, "height": OTHER_PIXELS} | (
                {"camera_name": "track"} if "track" in cameras else {})
            try:
                base = make_env(env_id, **env_options, render_mode="rgb_array", **frame)
            except UsageError:
                base = make_env(env_id, **env_options, render_mode="rgb_array")
        env = EpisodeVideo(base, writer.add, fps=FPS)
        try:
            (total,) = run_episodes([env], BatchFunction(act), lambda rec: rec.running_return, lambda _: False,
                                    seed=seed, episodes=1)
        finally:
            env.close()
        frames = writer.frames
    return dest, frames, float(total)


def _camera_names(env: gym.Env) -> set[str]:
    model = getattr(env.unwrapped, "model", None)
    return set() if model is None else {model.camera(i).name for i in range(model.ncam)}


__all__ = ["FPS", "RECORD_VIDEO_NAME", "EpisodeVideo", "VideoWriter", "action_text", "check_writable",
           "record_episode", "video_path"]
