"""MuJoCo re-creation of OffWorld Gym's Monolith sim task.

A small mobile robot in a walled arena must drive to a tall dark monolith at the
origin. The rules follow OffWorld Gym's ``OffWorldMonolithDiscreteSim``:

* four discrete actions (LEFT, RIGHT, FORWARD, BACKWARD), each a timed
  body-frame velocity command;
* sparse reward: +1 and the episode ends when the robot's centre is within
  0.40 m of the monolith; leaving the arena ends it with 0;
* 100 steps per episode (enforced by the ``TimeLimit`` of the registration);
* spawn at a uniformly random pose at least 0.50 m from the monolith.

The original is Gazebo + ROS; here the robot is a planar MuJoCo body (slide x,
slide y, hinge yaw) driven by velocity servos, and observations come from an
egocentric camera rendered headless (or from the true state, for fast tests).
"""

from __future__ import annotations

import math
import os
from enum import IntEnum
from importlib import resources
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from uges_cli.envs.renderers import keep_inherited, made_here, make_renderer

__all__ = [
    "LEFT",
    "RIGHT",
    "FORWARD",
    "BACKWARD",
    "Action",
    "ACTION_COMMANDS",
    "X_BOUNDS",
    "Y_BOUNDS",
    "MONOLITH_XY",
    "SUCCESS_RADIUS",
    "MIN_SPAWN_DISTANCE",
    "SPAWN_MARGIN",
    "MAX_DEPTH",
    "OBS_MODES",
    "MonolithEnv",
    "unicycle_step",
    "wrap_angle",
    "in_arena",
]

LEFT, RIGHT, FORWARD, BACKWARD = 0, 1, 2, 3


class Action(IntEnum):
    """The four discrete actions, numbered as in OffWorld Gym."""

    LEFT = LEFT
    RIGHT = RIGHT
    FORWARD = FORWARD
    BACKWARD = BACKWARD


# (linear m/s, angular rad/s, duration s) per action, as in the OffWorld sim.
# Turns keep a small forward speed, so they trace a short arc (radius 5.6 cm,
# 1.5 rad) rather than turning on the spot.
ACTION_COMMANDS: dict[int, tuple[float, float, float]] = {
    LEFT: (0.07, 1.25, 1.2),
    RIGHT: (0.07, -1.25, 1.2),
    FORWARD: (0.1, 0.0, 0.6),
    BACKWARD: (-0.1, 0.0, 0.6),
}

X_BOUNDS = (-1.60, 1.80)  # the robot's centre must stay inside these (metres)
Y_BOUNDS = (-1.45, 1.00)
MONOLITH_XY = (0.0, 0.0)
SUCCESS_RADIUS = 0.40
MIN_SPAWN_DISTANCE = 0.50
SPAWN_MARGIN = 0.15  # spawn this far inside the bounds
MAX_DEPTH = 5.0  # metres mapped to uint8 255 (beyond is clipped)
OBS_MODES = ("state", "depth", "rgb", "rgbd")

_CHANNELS = {"depth": 1, "rgb": 3, "rgbd": 4}
_MAX_IMAGE_SIZE = 2048
# Generous but finite limits for the state vector: the walls stop the robot
# 0.25 m outside the bounds, so 0.5 m of slack can never be exceeded.
_STATE_SLACK = 0.5


def wrap_angle(angle: float) -> float:
    """Wrap an angle in radians to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def in_arena(x: float, y: float, margin: float = 0.0) -> bool:
    """Whether (x, y) lies inside the arena bounds shrunk by ``margin`` metres."""
    return (
        X_BOUNDS[0] + margin <= x <= X_BOUNDS[1] - margin
        and Y_BOUNDS[0] + margin <= y <= Y_BOUNDS[1] - margin
    )


def unicycle_step(x: float, y: float, yaw: float, action: int) -> tuple[float, float, float]:
    """Ideal (exact unicycle) pose after executing ``action`` from (x, y, yaw).

    This is the motion the physics is built to reproduce; the scripted expert
    uses it to look one action ahead, and the tests compare the simulator with it.
    Returns (x, y, yaw) with yaw wrapped to [-pi, pi).
    """
    v, w, t = ACTION_COMMANDS[int(action)]
    dyaw = w * t
    if abs(dyaw) < 1e-12:
        return x + v * t * math.cos(yaw), y + v * t * math.sin(yaw), wrap_angle(yaw)
    r = v / w
    nyaw = yaw + dyaw
    return (
        x + r * (math.sin(nyaw) - math.sin(yaw)),
        y - r * (math.cos(nyaw) - math.cos(yaw)),
        wrap_angle(nyaw),
    )


def _check_size(name: str, value: Any) -> int:
    # bool is an int subclass; True as an image size is surely a mistake.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r} ({type(value).__name__})")
    if not 1 <= int(value) <= _MAX_IMAGE_SIZE:
        raise ValueError(f"{name} must be in [1, {_MAX_IMAGE_SIZE}], got {value}")
    return int(value)


class MonolithEnv(gym.Env):
    """Drive a small robot to the monolith (OffWorld Gym Monolith, in MuJoCo).

    Args:
        obs: observation mode. ``"state"`` (default): float32 vector
            ``[x, y, cos(yaw), sin(yaw), distance, cos(bearing), sin(bearing)]``,
            bearing being the monolith's angle in the robot frame (0 = ahead,
            positive = to the left). ``"depth"`` / ``"rgb"`` / ``"rgbd"``:
            uint8 egocentric camera images, channel-first ``(C, H, W)`` with C =
            1 / 3 / 4 (rgbd is rgb then depth). Depth maps metres linearly onto
            0..255 over ``[0, MAX_DEPTH]`` (far = 255).
        image_size: side of the square camera images, in pixels.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns a
            top-down view of the whole arena).
        render_size: side of the square ``render()`` frames, in pixels.

    ``info`` on reset and step: ``{"is_success": bool, "distance": float}``.
    The raw env never truncates; ``gymnasium.make("uges/Monolith-v0")`` adds the
    100-step ``TimeLimit``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        obs: str = "state",
        image_size: int = 48,
        render_mode: str | None = None,
        render_size: int = 256,
    ) -> None:
        if obs not in OBS_MODES:
            raise ValueError(f"obs must be one of {OBS_MODES}, got {obs!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.obs_mode = obs
        self.image_size = _check_size("image_size", image_size)
        self.render_size = _check_size("render_size", render_size)
        self.render_mode = render_mode

        xml = resources.files("uges_cli.envs").joinpath("assets", "monolith.xml")
        with resources.as_file(xml) as path:
            self.model = mujoco.MjModel.from_xml_path(str(path))
        # The offscreen framebuffer must be at least as large as any frame we draw.
        vis = self.model.vis.global_
        vis.offwidth = max(vis.offwidth, self.image_size, self.render_size)
        vis.offheight = max(vis.offheight, self.image_size, self.render_size)
        self.data = mujoco.MjData(self.model)

        def jnt_qpos(name: str) -> int:
            return int(self.model.jnt_qposadr[self.model.joint(name).id])

        self._qx, self._qy, self._qyaw = jnt_qpos("robot_x"), jnt_qpos("robot_y"), jnt_qpos("robot_yaw")
        self._ux = self.model.actuator("drive_x").id
        self._uy = self.model.actuator("drive_y").id
        self._uyaw = self.model.actuator("drive_yaw").id
        self._dt = float(self.model.opt.timestep)
        self._substeps = {a: int(round(t / self._dt)) for a, (_, _, t) in ACTION_COMMANDS.items()}

        self.action_space = spaces.Discrete(len(Action))
        if obs == "state":
            max_dist = math.hypot(
                max(abs(b) for b in X_BOUNDS) + _STATE_SLACK, max(abs(b) for b in Y_BOUNDS) + _STATE_SLACK
            )
            low = np.array(
                [X_BOUNDS[0] - _STATE_SLACK, Y_BOUNDS[0] - _STATE_SLACK, -1, -1, 0, -1, -1], dtype=np.float32
            )
            high = np.array(
                [X_BOUNDS[1] + _STATE_SLACK, Y_BOUNDS[1] + _STATE_SLACK, 1, 1, max_dist, 1, 1], dtype=np.float32
            )
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            shape = (_CHANNELS[obs], self.image_size, self.image_size)
            self.observation_space = spaces.Box(0, 255, shape=shape, dtype=np.uint8)

        # Renderers need a GL context, so they are made on first use: state-mode
        # envs without render() never touch OpenGL at all. A GL context belongs to the
        # process that made it: an env copied into a forked child makes its own there
        # (uges_cli.envs.renderers says when a child may render at all).
        self._ego_renderer: mujoco.Renderer | None = None
        self._top_renderer: mujoco.Renderer | None = None
        self._renderer_pid: int | None = None

    # ------------------------------------------------------------------ pose
    def robot_pose(self) -> tuple[float, float, float]:
        """The robot's true pose ``(x, y, yaw)``, yaw wrapped to [-pi, pi)."""
        q = self.data.qpos
        return float(q[self._qx]), float(q[self._qy]), wrap_angle(float(q[self._qyaw]))

    def set_robot_pose(self, x: float, y: float, yaw: float) -> None:
        """Teleport the robot to ``(x, y, yaw)`` at rest (for tests and tools).

        The episode state is not otherwise changed; call ``reset`` with
        ``options={"robot_pose": (x, y, yaw)}`` to start an episode there instead.
        """
        self.data.qpos[self._qx] = x
        self.data.qpos[self._qy] = y
        self.data.qpos[self._qyaw] = wrap_angle(yaw)
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        # Recompute body and camera poses so the next render sees the new pose.
        mujoco.mj_forward(self.model, self.data)

    def _distance(self) -> float:
        x, y, _ = self.robot_pose()
        return math.hypot(MONOLITH_XY[0] - x, MONOLITH_XY[1] - y)

    # ------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode at a random pose (or ``options["robot_pose"]``)."""
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        pose = (options or {}).get("robot_pose")
        if pose is None:
            pose = self._sample_spawn_pose()
        x, y, yaw = (float(p) for p in pose)
        self.set_robot_pose(x, y, yaw)
        distance = self._distance()
        return self._get_obs(), {"is_success": False, "distance": distance}

    def _sample_spawn_pose(self) -> tuple[float, float, float]:
        # Rejection sampling keeps the spawn uniform over the allowed region
        # (the 0.5 m disc around the monolith is a small part of the arena).
        rng = self.np_random
        while True:
            x = rng.uniform(X_BOUNDS[0] + SPAWN_MARGIN, X_BOUNDS[1] - SPAWN_MARGIN)
            y = rng.uniform(Y_BOUNDS[0] + SPAWN_MARGIN, Y_BOUNDS[1] - SPAWN_MARGIN)
            if math.hypot(x - MONOLITH_XY[0], y - MONOLITH_XY[1]) >= MIN_SPAWN_DISTANCE:
                break
        yaw = rng.uniform(-math.pi, math.pi)
        return float(x), float(y), float(yaw)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Execute one discrete action (a timed velocity command), then stop."""
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; expected an int in [0, {self.action_space.n})")
        action = int(action)
        v, w, _ = ACTION_COMMANDS[action]
        qpos, ctrl = self.data.qpos, self.data.ctrl
        half_turn = 0.5 * w * self._dt
        ctrl[self._uyaw] = w
        for _ in range(self._substeps[action]):
            # The servos track world-frame x/y velocities, so the body-frame
            # command is re-projected every substep. Using the heading at the
            # middle of the substep makes each substep move along the exact
            # chord of the unicycle arc, not the tangent at its start.
            heading = qpos[self._qyaw] + half_turn
            ctrl[self._ux] = v * math.cos(heading)
            ctrl[self._uy] = v * math.sin(heading)
            mujoco.mj_step(self.model, self.data)
        # A discrete command ends with the robot at rest (as the real base
        # controller stops between commands); zeroing the small residual
        # velocity keeps the pose-only state Markov and each action independent
        # of the previous one.
        self.data.qvel[:] = 0.0
        ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)  # sync body/camera poses for rendering

        x, y, _ = self.robot_pose()
        distance = math.hypot(MONOLITH_XY[0] - x, MONOLITH_XY[1] - y)
        # Success is checked first: reaching the monolith is never undone by
        # also being out of bounds (it cannot be with these bounds, but the order
        # is the rule).
        success = distance <= SUCCESS_RADIUS
        terminated = success or not in_arena(x, y)
        reward = 1.0 if success else 0.0
        return self._get_obs(), reward, terminated, False, {"is_success": success, "distance": distance}

    # --------------------------------------------------------- observations
    def _get_obs(self) -> np.ndarray:
        if self.obs_mode == "state":
            return self._state_obs()
        renderer = self._ego()
        renderer.update_scene(self.data, camera="ego")
        planes = []
        if self.obs_mode in ("rgb", "rgbd"):
            renderer.disable_depth_rendering()
            planes.append(renderer.render().transpose(2, 0, 1))  # HWC -> CHW
        if self.obs_mode in ("depth", "rgbd"):
            renderer.enable_depth_rendering()
            depth = renderer.render()  # metres along the optical axis
            renderer.disable_depth_rendering()
            scaled = np.rint(np.clip(depth * (255.0 / MAX_DEPTH), 0.0, 255.0)).astype(np.uint8)
            planes.append(scaled[None])
        # A fresh contiguous array each call: callers may keep old observations.
        return np.ascontiguousarray(np.concatenate(planes, axis=0))

    def _state_obs(self) -> np.ndarray:
        x, y, yaw = self.robot_pose()
        dx, dy = MONOLITH_XY[0] - x, MONOLITH_XY[1] - y
        distance = math.hypot(dx, dy)
        bearing = math.atan2(dy, dx) - yaw
        return np.array(
            [x, y, math.cos(yaw), math.sin(yaw), distance, math.cos(bearing), math.sin(bearing)],
            dtype=np.float32,
        )

    def _ego(self) -> mujoco.Renderer:
        self._forget_inherited_renderers()
        if self._ego_renderer is None:
            self._ego_renderer = self._make_renderer(self.image_size)
        return self._ego_renderer

    def _make_renderer(self, size: int) -> mujoco.Renderer:
        renderer = make_renderer(self.model, size)
        self._renderer_pid = os.getpid()
        return renderer

    def _forget_inherited_renderers(self) -> None:
        # Renderers a fork copied from the parent are the parent's: never drawn with nor
        # closed here (closing would free GL objects through a context this process does
        # not own). They are set aside, and new ones made on first use.
        if self._renderer_pid is not None and not made_here(self._renderer_pid):
            for renderer in (self._ego_renderer, self._top_renderer):
                if renderer is not None:
                    keep_inherited(renderer)
            self._ego_renderer = self._top_renderer = None
            self._renderer_pid = None

    def render(self) -> np.ndarray | None:
        """Top-down RGB view of the whole arena (H x W x 3 uint8) in ``rgb_array`` mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'.")
            return None
        self._forget_inherited_renderers()
        if self._top_renderer is None:
            self._top_renderer = self._make_renderer(self.render_size)
        self._top_renderer.update_scene(self.data, camera="top")
        return self._top_renderer.render()

    def close(self) -> None:
        """Free the GL renderers. Safe to call more than once."""
        self._forget_inherited_renderers()
        for name in ("_ego_renderer", "_top_renderer"):
            renderer = getattr(self, name, None)
            if renderer is not None:
                renderer.close()
                setattr(self, name, None)
