"""What normalised scores are measured against for a dataset's runs."""

from __future__ import annotations

from typing import Any

from uges_cli.envs.reference import ReferenceScores, reference_scores


def dataset_reference_scores(metadata: dict[str, Any], env_id: str) -> ReferenceScores | None:
    """The env's reference scores where uges has them (Monolith), else the dataset's.

    MuJoCo datasets record ``ref_min_score`` / ``ref_max_score`` (the random policy
    and the expert the data was collected against), as D4RL and Minari do. None when
    neither exists: such runs report no normalised score.
    """
    own = reference_scores(env_id)
    if own is not None:
        return own
    if metadata.get("ref_min_score") is None or metadata.get("ref_max_score") is None:
        return None
    return ReferenceScores(float(metadata["ref_min_score"]), float(metadata["ref_max_score"]),
                           "dataset ref_min_score", "dataset ref_max_score", 0)
