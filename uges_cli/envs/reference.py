"""Reference scores for normalised returns (0 = random policy, 100 = the reference optimum).

As D4RL and Minari do, a dataset records ``ref_min_score`` (a random policy's mean
return) and ``ref_max_score`` (the best known policy's). For Monolith they were
measured, not assumed, and are kept here as constants so that looking them up
costs nothing: the random policy and the scripted expert each ran ``EPISODES``
seeded episodes (reset seeds ``episode_seed(SEED, i)``) in ``state`` mode. The
expert reads the true pose and the random policy ignores observations, so the
observation mode (and image size) does not change either return: one entry holds
for every Monolith option. The sparse reward makes the mean return equal to the
success rate. ``tests/unit/envs/test_reference.py`` measures them again and
fails when the env or the policies give other numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    seed: int | None = None
    """Base seed of the measuring episodes (None: not measured by uges, e.g. a dataset's own)."""
    measured_with: dict = field(default_factory=dict, compare=False, hash=False)
    """The env options of the measurement."""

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


#: The measured reference scores, by env id (valid for every option of that env; see the module docstring).
REFERENCE_SCORES: dict[str, ReferenceScores] = {
    MONOLITH_ID: ReferenceScores(min_score=0.18, max_score=1.0, min_policy="random", max_policy="scripted",
                                 episodes=EPISODES, seed=SEED, measured_with={"obs": "state"}),
}


def reference_scores(env_id: str) -> ReferenceScores | None:
    """The reference scores of ``env_id``, or None where uges knows none."""
    return REFERENCE_SCORES.get(env_id)
