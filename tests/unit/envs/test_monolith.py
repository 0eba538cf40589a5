"""Tests of the MuJoCo Monolith environment (uges/Monolith-v0)."""

from __future__ import annotations

import importlib
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uges_cli.envs
from uges_cli.envs import MONOLITH_ID
from uges_cli.envs.monolith import (
    ACTION_COMMANDS,
    BACKWARD,
    FORWARD,
    LEFT,
    MIN_SPAWN_DISTANCE,
    RIGHT,
    SPAWN_MARGIN,
    X_BOUNDS,
    Y_BOUNDS,
    Action,
    MonolithEnv,
    unicycle_step,
    wrap_angle,
)


@pytest.fixture
def env():
    e = MonolithEnv()
    e.reset(seed=0)
    yield e
    e.close()


def _angle_diff(a: float, b: float) -> float:
    return abs(wrap_angle(a - b))


# ----------------------------------------------------------------- registration
def test_registration_and_reimport_are_quiet():
    assert MONOLITH_ID == "uges/Monolith-v0"
    assert MONOLITH_ID in gym.registry
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second register() would warn
        importlib.reload(uges_cli.envs)
        importlib.reload(uges_cli.envs)
    spec = gym.spec(MONOLITH_ID)
    assert spec.max_episode_steps == 100
    assert spec.entry_point == "uges_cli.envs.monolith:MonolithEnv"


def test_action_constants():
    assert (LEFT, RIGHT, FORWARD, BACKWARD) == (0, 1, 2, 3)
    assert [int(a) for a in Action] == [0, 1, 2, 3]
    assert Action.LEFT == LEFT and Action.BACKWARD == BACKWARD


# ---------------------------------------------------------------------- motion
@pytest.mark.parametrize("action", [LEFT, RIGHT, FORWARD, BACKWARD])
@pytest.mark.parametrize("yaw", [0.0, 2.0, -2.9])
def test_each_action_follows_the_ideal_unicycle(env, action, yaw):
    start = (0.8, -0.6, yaw)
    env.set_robot_pose(*start)
    env.step(action)
    x, y, new_yaw = env.robot_pose()
    ix, iy, iyaw = unicycle_step(*start, action)
    assert math.hypot(x - ix, y - iy) < 2e-3  # metres
    assert _angle_diff(new_yaw, iyaw) < 5e-3  # radians


def test_action_directions_and_magnitudes(env):
    def moved(action, yaw=0.0):
        env.set_robot_pose(0.8, -0.6, yaw)
        env.step(action)
        x, y, new_yaw = env.robot_pose()
        return x - 0.8, y + 0.6, wrap_angle(new_yaw - yaw)

    dx, dy, dyaw = moved(FORWARD)
    assert dx == pytest.approx(0.06, abs=2e-3) and abs(dy) < 1e-3 and abs(dyaw) < 1e-3
    dx, dy, dyaw = moved(BACKWARD)
    assert dx == pytest.approx(-0.06, abs=2e-3) and abs(dy) < 1e-3 and abs(dyaw) < 1e-3
    # LEFT turns counter-clockwise by 1.25 rad/s * 1.2 s, arcing forward and left.
    dx, dy, dyaw = moved(LEFT)
    assert dyaw == pytest.approx(1.5, abs=5e-3)
    assert dx > 0.04 and dy > 0.04
    dx, dy, dyaw = moved(RIGHT)
    assert dyaw == pytest.approx(-1.5, abs=5e-3)
    assert dx > 0.04 and dy < -0.04
    # Heading matters: FORWARD facing +y moves along +y.
    dx, dy, _ = moved(FORWARD, yaw=math.pi / 2)
    assert dy == pytest.approx(0.06, abs=2e-3) and abs(dx) < 1e-3


def test_action_sequence_tracks_ideal_model(env):
    rng = np.random.default_rng(3)
    pose = (0.9, -0.7, 0.4)
    env.set_robot_pose(*pose)
    for action in rng.integers(0, 4, size=30):
        env.step(int(action))
        pose = unicycle_step(*pose, int(action))
    x, y, yaw = env.robot_pose()
    assert math.hypot(x - pose[0], y - pose[1]) < 1e-2
    assert _angle_diff(yaw, pose[2]) < 3e-2


def test_invalid_action_raises(env):
    with pytest.raises(ValueError):
        env.step(4)
    with pytest.raises(ValueError):
        env.step(-1)


# ------------------------------------------------------- reward and termination
def test_success_within_radius(env):
    # 0.45 m away facing the monolith: one FORWARD (0.06 m) lands at 0.39 m.
    obs, info = env.reset(options={"robot_pose": (0.45, 0.0, math.pi)})
    assert info == {"is_success": False, "distance": pytest.approx(0.45)}
    obs, reward, terminated, truncated, info = env.step(FORWARD)
    assert reward == 1.0 and terminated and not truncated
    assert info["is_success"] is True and info["distance"] <= 0.40


def test_no_success_outside_radius(env):
    env.reset(options={"robot_pose": (0.0, 0.52, -math.pi / 2)})
    _, reward, terminated, _, info = env.step(FORWARD)  # ends at 0.46 m
    assert reward == 0.0 and not terminated and info["is_success"] is False
    assert info["distance"] == pytest.approx(0.46, abs=3e-3)


@pytest.mark.parametrize(
    "pose",
    [
        (X_BOUNDS[1] - 0.03, -0.5, 0.0),  # east, facing out
        (X_BOUNDS[0] + 0.03, -0.5, math.pi),  # west
        (0.8, Y_BOUNDS[1] - 0.03, math.pi / 2),  # north
        (0.8, Y_BOUNDS[0] + 0.03, -math.pi / 2),  # south
    ],
)
def test_leaving_the_arena_terminates_with_zero(env, pose):
    env.reset(options={"robot_pose": pose})
    _, reward, terminated, truncated, info = env.step(FORWARD)
    assert terminated and not truncated and reward == 0.0
    assert info["is_success"] is False


def test_truncation_at_exactly_100_steps():
    env = gym.make(MONOLITH_ID)
    env.reset(seed=0, options={"robot_pose": (1.2, -0.8, 0.3)})
    for t in range(1, 101):
        # Forward/backward in place: never terminates.
        _, reward, terminated, truncated, _ = env.step(FORWARD if t % 2 else BACKWARD)
        assert not terminated and reward == 0.0
        assert truncated == (t == 100), t
    env.close()


def test_raw_env_never_truncates(env):
    env.reset(options={"robot_pose": (1.2, -0.8, 0.3)})
    for t in range(120):
        _, _, terminated, truncated, _ = env.step(FORWARD if t % 2 else BACKWARD)
        assert not terminated and not truncated


# --------------------------------------------------------------- resets, seeds
def test_info_keys_match_between_reset_and_step(env):
    _, info0 = env.reset(seed=1)
    _, _, _, _, info1 = env.step(LEFT)
    assert set(info0) == set(info1) == {"is_success", "distance"}
    assert isinstance(info0["is_success"], bool) and isinstance(info0["distance"], float)
    assert isinstance(info1["is_success"], bool) and isinstance(info1["distance"], float)


def test_spawn_distribution(env):
    yaws = []
    for seed in range(400):
        obs, info = env.reset(seed=seed)
        x, y, yaw = env.robot_pose()
        assert X_BOUNDS[0] + SPAWN_MARGIN <= x <= X_BOUNDS[1] - SPAWN_MARGIN
        assert Y_BOUNDS[0] + SPAWN_MARGIN <= y <= Y_BOUNDS[1] - SPAWN_MARGIN
        assert info["distance"] >= MIN_SPAWN_DISTANCE
        assert -math.pi <= yaw < math.pi
        assert obs in env.observation_space
        yaws.append(yaw)
    # Headings cover the circle (all four quadrants).
    assert len({int((y + math.pi) // (math.pi / 2)) for y in yaws}) == 4


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        out.append(obs)
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("obs_mode", ["state", "depth"])
def test_same_seed_same_episode(obs_mode):
    actions = [LEFT, FORWARD, FORWARD, RIGHT, BACKWARD, FORWARD, LEFT, FORWARD]
    env_a, env_b = MonolithEnv(obs=obs_mode), MonolithEnv(obs=obs_mode)
    run_a, run_b = _rollout(env_a, 7, actions), _rollout(env_b, 7, actions)
    assert len(run_a) == len(run_b)
    for oa, ob in zip(run_a, run_b):
        assert oa.dtype == ob.dtype and np.array_equal(oa, ob)  # bit-identical
    # Re-seeding the same env replays it too, and another seed differs.
    assert all(np.array_equal(o1, o2) for o1, o2 in zip(run_a, _rollout(env_a, 7, actions)))
    assert not np.array_equal(run_a[0], _rollout(env_a, 8, actions)[0])
    env_a.close()
    env_b.close()


# --------------------------------------------------------------- observations
def test_state_observation(env):
    obs, info = env.reset(options={"robot_pose": (1.0, 0.0, math.pi / 2)})
    assert obs.dtype == np.float32 and obs.shape == (7,)
    assert np.all(np.isfinite(env.observation_space.low))
    assert np.all(np.isfinite(env.observation_space.high))
    x, y, c, s, d, cb, sb = obs
    assert (x, y) == pytest.approx((1.0, 0.0))
    assert (c, s) == pytest.approx((0.0, 1.0), abs=1e-6)
    assert d == pytest.approx(1.0) == pytest.approx(info["distance"])
    # Facing +y at (1, 0): the monolith is 90 degrees to the left.
    assert (cb, sb) == pytest.approx((0.0, 1.0), abs=1e-6)
    obs, _ = env.reset(options={"robot_pose": (1.0, 0.0, 0.0)})
    assert (obs[5], obs[6]) == pytest.approx((-1.0, 0.0), abs=1e-6)  # straight behind


@pytest.mark.parametrize(
    "obs_mode, size, channels",
    [("depth", 48, 1), ("rgb", 48, 3), ("rgbd", 48, 4), ("depth", 32, 1), ("rgbd", 20, 4)],
)
def test_image_shapes_and_dtypes(obs_mode, size, channels):
    env = MonolithEnv(obs=obs_mode, image_size=size)
    assert env.observation_space.shape == (channels, size, size)
    assert env.observation_space.dtype == np.uint8
    obs, _ = env.reset(seed=0)
    assert obs.shape == (channels, size, size) and obs.dtype == np.uint8
    assert obs in env.observation_space
    obs2, *_ = env.step(LEFT)
    assert obs2.shape == obs.shape and obs2 is not obs
    env.close()


def test_images_are_informative_and_show_the_monolith():
    env = MonolithEnv(obs="rgbd", image_size=48)
    facing, _ = env.reset(options={"robot_pose": (0.7, 0.0, math.pi)})
    away, _ = env.reset(options={"robot_pose": (0.7, 0.0, 0.0)})
    for img in (facing, away):
        for channel in img:
            assert channel.std() > 1.0  # not a constant frame
    centre = (slice(20, 28), slice(20, 28))
    depth_facing, depth_away = facing[3][centre].mean(), away[3][centre].mean()
    # Camera 0.14 m ahead of the centre, monolith face 0.075 m from its centre:
    # 0.485 m ahead (~25/255). Facing away, the centre ray meets the east wall
    # (inner face x = 2.05) 1.21 m ahead (~62/255).
    assert depth_facing == pytest.approx(0.485 / 5.0 * 255, abs=3)
    assert depth_away == pytest.approx(1.21 / 5.0 * 255, abs=3)
    # The monolith is the darkest object, the walls light.
    rgb_facing = facing[:3][(slice(None),) + centre].mean()
    rgb_away = away[:3][(slice(None),) + centre].mean()
    assert rgb_facing < 60 and rgb_away > rgb_facing + 60
    env.close()


# ----------------------------------------------------------------- env checker
@pytest.mark.parametrize("obs_mode", ["state", "depth"])
def test_check_env(obs_mode):
    env = gym.make(MONOLITH_ID, obs=obs_mode, image_size=32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


# ------------------------------------------------------------ render and close
def test_render_rgb_array():
    env = MonolithEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    assert frame.std() > 1.0
    env.close()
    small = MonolithEnv(obs="depth", render_mode="rgb_array", render_size=96)
    small.reset(seed=0)
    assert small.render().shape == (96, 96, 3)
    small.close()


def test_close_twice_and_before_use():
    MonolithEnv().close()
    env = MonolithEnv(obs="depth", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    env.close()
    env.close()


# -------------------------------------------------------------- bad arguments
@pytest.mark.parametrize(
    "kwargs",
    [
        {"obs": "gray"},
        {"obs": None},
        {"image_size": 0},
        {"image_size": -5},
        {"image_size": 4.5},
        {"image_size": "48"},
        {"image_size": True},
        {"render_mode": "human"},
        {"render_size": 0},
        {"render_size": 10**6},
    ],
)
def test_bad_kwargs_raise_value_error(kwargs):
    with pytest.raises(ValueError):
        MonolithEnv(**kwargs)


def test_action_commands_table():
    # The OffWorld sim's commands: (linear, angular, duration).
    assert ACTION_COMMANDS[LEFT] == (0.07, 1.25, 1.2)
    assert ACTION_COMMANDS[RIGHT] == (0.07, -1.25, 1.2)
    assert ACTION_COMMANDS[FORWARD] == (0.1, 0.0, 0.6)
    assert ACTION_COMMANDS[BACKWARD] == (-0.1, 0.0, 0.6)
