"""Gymnasium environments of uges; importing this registers ``uges/Monolith-v0``."""

import os

# Must run before anything imports mujoco: MuJoCo picks its OpenGL backend at
# import time, and these machines are headless, so camera observations and
# render() go through EGL on Mesa (llvmpipe) rather than a missing X display.
# setdefault keeps a user's explicit choice (e.g. MUJOCO_GL=osmesa or glfw).
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe rasterises on the calling thread: a process forked after rendering
# (gymnasium's async vector envs) then renders too instead of waiting forever for
# the parent's worker threads, and these small frames render faster without them
# (uges_cli.envs.renderers). Read when the first renderer opens the display.
os.environ.setdefault("LP_NUM_THREADS", "0")

import sys  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402

# Gymnasium's HalfCheetah and Ant models use the compiler attribute `settotalmass`,
# which MuJoCo 3.4+ reports as deprecated every time such an env is made: dozens of
# identical lines on stderr per command, about files uges does not own. That one
# message is dropped; every other MuJoCo warning still goes to stderr as before.
_IGNORED_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def _mujoco_warning(message: str) -> None:
    if not any(message.startswith(m) for m in _IGNORED_WARNINGS):
        print(f"WARNING: {message}", file=sys.stderr)


if mujoco.get_mju_user_warning() is None:  # leave a handler someone else installed
    mujoco.set_mju_user_warning(_mujoco_warning)

MONOLITH_ID = "uges/Monolith-v0"

# Registering an id twice makes Gymnasium warn, and this module can be imported
# again (reloads, test runners), so register only once.
if MONOLITH_ID not in gym.registry:
    gym.register(
        id=MONOLITH_ID,
        entry_point="uges_cli.envs.monolith:MonolithEnv",
        max_episode_steps=100,  # OffWorld Gym's episode length; TimeLimit truncates
    )

__all__ = ["MONOLITH_ID"]
