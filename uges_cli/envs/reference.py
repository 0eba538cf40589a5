"""Reference scores for normalised returns (0 = random policy, 100 = the reference optimum).

As D4RL and Minari do, a dataset records ``ref_min_score`` (a random policy's mean
return) and ``ref_max_score`` (the best known policy's). For Monolith they are
measured here, not assumed: the random policy and the scripted expert each run
``EPISODES`` seeded episodes in ``state`` mode (the expert reads the true pose, so
the observation mode does not change its return). The sparse reward makes the
mean return equal to the success rate.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from uges_cli.envs import MONOLITH_ID

EPISODES = 100
SEED = 12345


@dataclass(frozen=True)
class ReferenceScores:
    """Mean returns of the reference policies, and how they were measured."""

    min_score: float
    max_score: float
    min_policy: str
    max_policy: str
    episodes: int

    def describe(self) -> dict:
        return {
            "ref_min_score": f"{self.min_policy} policy, mean return over {self.episodes} episodes",
            "ref_max_score": f"{self.max_policy} policy, mean return over {self.episodes} episodes",
            "min": self.min_score,
            "max": self.max_score,
        }

    def normalize(self, episode_return: float) -> float:
        """Normalised score: 0 = ``min_score``, 100 = ``max_score``."""
        span = self.max_score - self.min_score
        return 100.0 * (episode_return - self.min_score) / span if span else float("nan")


@functools.lru_cache(maxsize=None)
def reference_scores(env_id: str) -> ReferenceScores | None:
    """The reference scores of ``env_id``, or None where uges knows none."""
    if env_id != MONOLITH_ID:
        return None
    from uges_cli.envs.make import make_env
    from uges_cli.policies import make_policy
    from uges_cli.rollout import SuccessRule, collect_episodes

    means = {}
    for name in ("random", "scripted"):
        env = make_env(MONOLITH_ID, obs="state")
        try:
            eps = collect_episodes(env, make_policy(name, env), seed=SEED, source=name,
                                   success_rule=SuccessRule(), episodes=EPISODES)
            means[name] = sum(e.episode_return for e in eps) / EPISODES
        finally:
            env.close()
    return ReferenceScores(means["random"], means["scripted"], "random", "scripted", EPISODES)
