"""The reference scores are measured constants: measuring them again gives the same numbers."""

import pytest

from uges_cli.envs import MONOLITH_ID
from uges_cli.envs.make import make_env
from uges_cli.envs.reference import REFERENCE_SCORES, reference_scores
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.rollout.policies import make_policy


@pytest.mark.parametrize("env_id", sorted(REFERENCE_SCORES))
def test_reference_scores_measure_again_exactly(env_id):
    """All of the recorded episodes (about a second on Monolith states), so the check is exact."""
    refs = REFERENCE_SCORES[env_id]
    measured = {}
    for policy in (refs.min_policy, refs.max_policy):
        env = make_env(env_id, **refs.measured_with)
        try:
            eps = list(collect_episodes(env, make_policy(policy, env), seed=refs.seed, source=policy,
                                        success_rule=SuccessRule(), episodes=refs.episodes))
        finally:
            env.close()
        measured[policy] = sum(e.episode_return for e in eps) / refs.episodes
    assert (measured[refs.min_policy], measured[refs.max_policy]) == (refs.min_score, refs.max_score)


def test_lookup_runs_no_episodes_and_knows_only_measured_envs():
    assert reference_scores(MONOLITH_ID) is REFERENCE_SCORES[MONOLITH_ID]
    assert reference_scores("HalfCheetah-v5") is None
    assert reference_scores(MONOLITH_ID).normalize(0.18) == 0.0
    assert reference_scores(MONOLITH_ID).normalize(1.0) == pytest.approx(100.0)
