"""Tests of the scripted Monolith expert."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from uges_cli.envs import MONOLITH_ID
from uges_cli.envs.monolith import (
    BACKWARD,
    FORWARD,
    LEFT,
    RIGHT,
    X_BOUNDS,
    Y_BOUNDS,
    MonolithEnv,
    in_arena,
    unicycle_step,
)
from uges_cli.envs.monolith_expert import ScriptedMonolithExpert, expert_action


def _run_episode(env, expert, seed=None, options=None):
    obs, info = env.reset(seed=seed, options=options)
    expert.reset(seed=seed)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        steps += 1
        if terminated or truncated:
            return bool(info["is_success"]), steps


def test_expert_action_is_a_pure_valid_function():
    rng = np.random.default_rng(0)
    for _ in range(200):
        pose = (rng.uniform(*X_BOUNDS), rng.uniform(*Y_BOUNDS), rng.uniform(-math.pi, math.pi))
        a = expert_action(*pose)
        assert isinstance(a, int) and a in (LEFT, RIGHT, FORWARD, BACKWARD)
        assert expert_action(*pose) == a


def test_expert_turns_toward_and_drives_at_the_monolith():
    assert expert_action(1.2, 0.0, math.pi) == FORWARD  # facing it
    assert expert_action(1.2, 0.0, math.pi + 0.2) == FORWARD  # nearly on course
    assert expert_action(1.2, 0.0, -math.pi / 2) == RIGHT  # heading -y: monolith on the right
    assert expert_action(1.2, 0.0, math.pi / 2) == LEFT  # heading +y: monolith on the left


@pytest.mark.parametrize(
    "pose",
    [
        (X_BOUNDS[1] - 0.04, -0.4, 0.0),  # east wall, facing out
        (X_BOUNDS[0] + 0.04, -0.4, math.pi),  # west
        (0.9, Y_BOUNDS[1] - 0.04, math.pi / 2),  # north
        (0.9, Y_BOUNDS[0] + 0.04, -math.pi / 2),  # south
        (X_BOUNDS[1] - 0.05, Y_BOUNDS[1] - 0.05, math.pi / 4),  # corner, facing out
        (X_BOUNDS[0] + 0.05, Y_BOUNDS[0] + 0.05, -3 * math.pi / 4),
    ],
)
def test_expert_never_leaves_the_arena_from_near_a_wall(pose):
    # Closer to the walls than any spawn, facing out: the first action must not
    # exit, and the episode must still succeed.
    nx, ny, _ = unicycle_step(*pose, expert_action(*pose))
    assert in_arena(nx, ny)
    env = MonolithEnv()
    success, steps = _run_episode(env, ScriptedMonolithExpert(env), options={"robot_pose": pose})
    assert success and steps <= 40
    env.close()


def test_expert_success_rate_and_episode_length(capsys):
    env = gym.make(MONOLITH_ID)  # wrapped (TimeLimit etc.): expert uses env.unwrapped
    expert = ScriptedMonolithExpert(env)
    results = [_run_episode(env, expert, seed=seed) for seed in range(100)]
    env.close()
    success_rate = np.mean([s for s, _ in results])
    mean_len = np.mean([n for _, n in results])
    with capsys.disabled():
        print(f"\n[monolith expert] success {success_rate:.2f} over 100 seeds, mean episode length {mean_len:.1f}")
    assert success_rate >= 0.95
    assert mean_len < 25  # short episodes: ~12-13 steps on average


def test_expert_works_with_camera_observations():
    env = gym.make(MONOLITH_ID, obs="depth", image_size=24)
    expert = ScriptedMonolithExpert(env)
    for seed in range(3):
        success, _ = _run_episode(env, expert, seed=seed)
        assert success
    env.close()

