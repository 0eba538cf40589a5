"""The human-like Monolith demonstrator: success in its band, seeded, imperfect and varied."""

import gymnasium as gym
import numpy as np
import pytest

import uges_cli.envs  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.envs.monolith_expert import ScriptedMonolithExpert
from uges_cli.envs.monolith_human import HumanModelMonolith, HumanModelParams


def _episode(env, policy, seed, pose=None):
    obs, _ = env.reset(seed=seed, options={"robot_pose": pose} if pose else None)
    policy.reset(seed)
    actions = []
    for _ in range(100):
        actions.append(policy(obs))
        obs, _, term, trunc, info = env.step(actions[-1])
        if term or trunc:
            break
    return bool(info["is_success"]), actions


@pytest.fixture(scope="module")
def env():
    e = gym.make("uges/Monolith-v0")
    yield e
    e.close()


def test_success_rate_is_human_like_over_200_episodes(env):
    human, expert = HumanModelMonolith(env), ScriptedMonolithExpert(env)
    results = [_episode(env, human, 50_000 + i) for i in range(200)]
    rate = np.mean([ok for ok, _ in results])
    assert 0.90 <= rate <= 0.96  # the model's target band: a skilled but imperfect operator
    human_len = np.mean([len(a) for ok, a in results if ok])
    expert_len = np.mean([len(_episode(env, expert, 50_000 + i)[1]) for i in range(40)])
    assert human_len > 1.3 * expert_len  # hesitations, overshoots and detours cost steps


def test_episodes_are_seeded_and_paths_vary(env):
    human = HumanModelMonolith(env)
    pose = (1.2, -0.9, 2.0)
    a = _episode(env, human, 7, pose)[1]
    assert _episode(env, human, 7, pose)[1] == a  # same seed, same episode
    paths = {tuple(_episode(env, human, s, pose)[1]) for s in range(8)}
    assert len(paths) >= 6  # same start, different seeds: different paths


def test_a_perfect_operator_is_the_scripted_expert(env):
    perfect = HumanModelMonolith(env, HumanModelParams(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    expert = ScriptedMonolithExpert(env)
    for seed in range(5):
        assert _episode(env, perfect, seed)[1] == _episode(env, expert, seed)[1]
