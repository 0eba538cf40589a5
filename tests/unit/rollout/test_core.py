"""The rollout core: the same episodes from one env or several, in index order, with the stopping rules."""

import numpy as np
import pytest

from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError
from uges_cli.rollout.core import SuccessRule, TooFewSuccesses, collect_episodes, episode_seed
from uges_cli.rollout.evaluation import evaluate
from uges_cli.rollout.policies import RandomPolicy

ENV = "uges/Monolith-v0"


class SeededRandom:
    """A batch policy drawing each episode's actions from that episode's generator."""

    def act_batch(self, obs, rngs):
        return np.array([rng.integers(4) for rng in rngs])


def episodes(n_envs, **kw):
    envs = [make_env(ENV, obs="state") for _ in range(n_envs)]
    try:
        return [(e.seed, e.actions.tolist(), e.success) for e in
                collect_episodes(envs, SeededRandom(), seed=3, source="soa", success_rule=SuccessRule(), **kw)]
    finally:
        for e in envs:
            e.close()


def test_several_envs_give_the_episodes_of_one_in_index_order():
    one = episodes(1, successful=4)
    assert [s for s, _, _ in one] == [episode_seed(3, i) for i in range(len(one))]
    assert sum(ok for *_, ok in one) == 4 and one[-1][2]  # stops at the 4th success
    assert episodes(5, successful=4) == one
    assert episodes(3, episodes=6) == episodes(1, episodes=6)


def test_too_few_successes_is_a_user_error_naming_the_option():
    with pytest.raises(TooFewSuccesses, match="raise --max-episodes") as e:
        episodes(2, successful=50, max_episodes=3)
    assert isinstance(e.value, UgesError) and "after 3 episodes" in str(e.value)


def test_evaluation_runs_the_collection_episodes_of_the_same_seeds():
    env = make_env(ENV, obs="state")
    collected = list(collect_episodes(env, RandomPolicy(env), seed=9, source="random", success_rule=SuccessRule(),
                                      episodes=4))
    env.close()
    steps = [0] * 4  # replay each episode's recorded actions; the batch holds the live episodes in index order

    def replay(obs):
        live = [i for i in range(4) if steps[i] < collected[i].length]
        assert len(live) == len(obs)
        actions = [collected[i].actions[steps[i]] for i in live]
        for i in live:
            steps[i] += 1
        return actions

    res = evaluate(replay, ENV, {"obs": "state"}, 4, seed=9)
    assert res.returns == [e.episode_return for e in collected]
    assert res.lengths == [e.length for e in collected]
    assert res.successes == [e.success for e in collected]
