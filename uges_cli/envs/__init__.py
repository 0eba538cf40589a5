"""Gymnasium environments of uges; importing this registers ``uges/Monolith-v0``."""

import os

# Must run before anything imports mujoco: MuJoCo picks its OpenGL backend at
# import time, and these machines are headless, so camera observations and
# render() go through EGL on Mesa (llvmpipe) rather than a missing X display.
# setdefault keeps a user's explicit choice (e.g. MUJOCO_GL=osmesa or glfw).
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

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
