"""The modelled Monolith operators: each near its calibrated success, each its own style, none asking the expert."""

import gymnasium as gym
import numpy as np
import pytest

import uges_cli.envs  # noqa: F401  (registers uges/Monolith-v0)
from uges_cli.config.collect import OPERATOR_NAMES
from uges_cli.envs import monolith_expert
from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT
from uges_cli.envs.monolith_human import HumanModelMonolith
from uges_cli.envs.monolith_operators import OPERATORS, Operator, OperatorPool, operator_for_seed
from uges_cli.rollout.core import episode_seed

EPISODES = 60  # per operator: a binomial sd of about 0.05 at these rates
BASE_SEED = 7  # not the calibration's seed 0: the rates must hold on other starts too


def _episode(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    actions = []
    while True:
        actions.append(policy(obs))
        obs, _, term, trunc, info = env.step(actions[-1])
        if term or trunc:
            return bool(info["is_success"]), actions


@pytest.fixture(scope="module")
def env():
    e = gym.make("uges/Monolith-v0")
    yield e
    e.close()


@pytest.fixture(scope="module")
def runs(env):
    """``{name: [(success, actions)] * EPISODES}`` for every operator, on the same starts."""
    seeds = [episode_seed(BASE_SEED, i) for i in range(EPISODES)]
    return {name: [_episode(env, Operator(env, style), s) for s in seeds] for name, style in OPERATORS.items()}


def _style(results):
    """Success, action shares, and two style measures over an operator's episodes."""
    actions = np.concatenate([a for _, a in results])
    turns = after_forward = left = 0
    for _, a in results:
        for j, x in enumerate(a):
            if x in (LEFT, RIGHT):
                turns += 1
                left += x == LEFT
                after_forward += j > 0 and a[j - 1] == FORWARD
    return {"success": np.mean([ok for ok, _ in results]), "share": np.bincount(actions, minlength=4) / len(actions),
            "turn_after_forward": after_forward / turns, "left_of_turns": left / turns}


def test_the_options_name_the_operators():
    assert OPERATOR_NAMES == tuple(OPERATORS)
    assert len(OPERATORS) >= 3


@pytest.mark.parametrize("name", list(OPERATORS))
def test_success_lies_near_the_calibrated_rate(runs, name):
    calibrated = OPERATORS[name].success
    assert 0.75 <= calibrated <= 0.90  # what the operators were calibrated to (200 episodes of seed 0)
    rate = _style(runs[name])["success"]
    assert abs(rate - calibrated) <= 0.12, (name, rate, calibrated)


def test_the_operators_drive_in_styles_of_their_own(runs):
    s = {name: _style(r) for name, r in runs.items()}
    # quick arcs while driving: far more of its turns come straight after a forward press
    assert s["quick"]["turn_after_forward"] > s["careful"]["turn_after_forward"] + 0.1
    # hesitant turns left when the monolith is behind; the others have no side
    assert s["hesitant"]["left_of_turns"] > 0.65
    assert all(0.4 < s[n]["left_of_turns"] < 0.6 for n in ("careful", "quick"))
    # hesitant pauses and nudges back and forth; quick never backs up
    assert s["hesitant"]["share"][BACKWARD] > 0.03 and s["quick"]["share"][BACKWARD] == 0
    assert s["hesitant"]["share"][BACKWARD] > 2 * s["careful"]["share"][BACKWARD]


def test_no_operator_asks_the_scripted_expert(env, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the scripted expert's planner was called")

    # _cost is what expert_action looks up at call time, so a bound copy of expert_action fails too.
    monkeypatch.setattr(monolith_expert, "expert_action", refuse)
    monkeypatch.setattr(monolith_expert, "_cost", refuse)
    with pytest.raises(AssertionError, match="planner was called"):
        _episode(env, HumanModelMonolith(env), 1)  # the patch bites: the plan-follower does ask it
    pool = OperatorPool(env)
    for i in range(6):
        ok, actions = _episode(env, pool, episode_seed(3, i))
        assert actions and all(a in (LEFT, RIGHT, FORWARD, BACKWARD) for a in actions)


def test_episodes_are_seeded_and_the_mix_labels_each_one(env):
    pool = OperatorPool(env)
    seeds = [episode_seed(5, i) for i in range(60)]
    drivers = [pool.episode_labels(s)["operator"] for s in seeds]
    assert all(min(drivers.count(n), 60 - drivers.count(n)) >= 10 for n in OPERATORS)  # a mix, none rare
    for s, who in list(zip(seeds, drivers))[:6]:
        mixed = _episode(env, pool, s)
        assert pool.current is pool.operators[who]
        assert _episode(env, pool, s) == mixed  # same seed, same episode
        alone = _episode(env, Operator(env, OPERATORS[who]), s)
        assert alone == mixed  # the choice draws on a stream of its own
    assert operator_for_seed(["quick"], 123) == "quick"
    assert {OperatorPool(env, ["careful", "quick"]).episode_labels(s)["operator"] for s in seeds} == {"careful",
                                                                                                    "quick"}


@pytest.mark.parametrize("names", [["bob"], [], ["careful", "bob"]])
def test_an_unknown_operator_is_refused(env, names):
    with pytest.raises(ValueError, match="operators must be some of careful, quick, hesitant"):
        OperatorPool(env, names)
