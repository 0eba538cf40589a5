"""Online evaluation: run a policy for E episodes and summarise returns and success.

The E episodes run side by side in E env copies so that the policy is called
once per step for all of them (one batched forward pass instead of E). Episode
seeds are fixed (``EVAL_SEED``) and do not depend on the training seed, so every
run evaluated with the same settings faces the same start states: comparisons
between samplers and seeds are paired.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from uges_cli.envs.make import make_env
from uges_cli.envs.reference import reference_scores
from uges_cli.rollout.core import BatchFunction, EpisodeRecorder, SuccessRule, run_episodes

#: Base seed of evaluation episodes (episode i resets with episode_seed(EVAL_SEED, i)).
EVAL_SEED = 1_000_003
#: Base seed of final evaluations (``uges eval``): starts that no training run saw,
#: neither in its data (collection seeds) nor in its training-time evaluations
#: (``EVAL_SEED``); SeedSequence makes the two bases' episode seeds unrelated.
HELD_OUT_SEED = 2_000_029
#: ``uges eval --starts``: which start states the final evaluation uses.
EVAL_STARTS = {"held-out": HELD_OUT_SEED, "training": EVAL_SEED}


@dataclass
class EvalResult:
    """Summary of E evaluation episodes."""

    episodes: int
    return_mean: float
    return_std: float
    success_rate: float | None
    """Share of successful episodes; None where success is not defined (a dense task without a threshold)."""
    length_mean: float
    normalized_score: float | None
    returns: list[float]
    lengths: list[int]
    successes: list[bool | None]

    def to_dict(self, with_episodes: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not with_episodes:
            for k in ("returns", "lengths", "successes"):
                d.pop(k)
        return d


#: The keys of an evaluation result (``RUN/eval/<name>.json``) that uges reads, and their JSON types.
EVAL_RESULT_FIELDS: dict[str, Any] = {
    "train_run": str, "checkpoint": str, "step": int, "env_id": str, "env_options": dict, "sampler": str,
    "seed": int, "dataset": str, "eval_seed": int, "starts": str, "episodes": int, "return_mean": (int, float),
    "return_std": (int, float), "success_rate": (int, float), "length_mean": (int, float),
    "normalized_score": (int, float), "returns": list, "lengths": list, "successes": list, "video": dict,
}


def read_eval_result(path) -> dict[str, Any]:
    """An evaluation result: a JSON object in UTF-8 whose known keys have their types.

    Raises:
        UgesError: one line naming the file and what is wrong.
    """
    from uges_cli.storage.textfiles import check_fields, read_json_object

    return check_fields(read_json_object(path, "evaluation result"), path, "evaluation result",
                        **EVAL_RESULT_FIELDS)


def _outcome(rule: SuccessRule) -> Callable[[EpisodeRecorder], tuple[float, int, bool | None]]:
    """(return, length, success) of a finished evaluation episode; success None where the rule defines none."""
    def finish(rec: EpisodeRecorder) -> tuple[float, int, bool | None]:
        ok = rule(rec.running_return, rec.last_info, rec.complete)
        return rec.running_return, rec.t, None if ok is None else bool(ok)
    return finish


def success_rate_of(successes: list[bool | None]) -> float | None:
    """The share of successes (an undefined one counts as none); None when no episode's success is defined.

    The same rule as a dataset's (:class:`uges_cli.data.dataset_stats.DatasetStats`).
    """
    if all(s is None for s in successes):
        return None
    return float(np.array([bool(s) for s in successes], dtype=bool).mean())


def success_text(rate: float | None, digits: int = 0) -> str:
    """A success rate as printed: a percentage, or ``n/a`` where success is not defined."""
    return "n/a" if rate is None else f"{rate:.{digits}%}"


def evaluate(
    act: Callable[[np.ndarray], np.ndarray],
    env_id: str,
    env_options: dict[str, Any],
    episodes: int,
    seed: int = EVAL_SEED,
    success_rule: SuccessRule | None = None,
    envs: list | None = None,
    refs=None,
) -> EvalResult:
    """Run ``act`` (a batch of observations -> a batch of actions) for ``episodes`` episodes.

    Args:
        act: the policy, called on ``[k, *obs_shape]`` arrays of the k live episodes.
        env_id, env_options: the env to evaluate in.
        episodes: how many episodes.
        seed: base seed of the episodes' resets.
        success_rule: how success is decided (default: the env's ``is_success``).
        envs: env copies to reuse (at least ``episodes`` of them); made and closed here if None.
            One env per episode, so that the policy's batch is every live episode.
        refs: reference scores for ``normalized_score`` (a ``ReferenceScores``);
            default the env's own (:func:`uges_cli.envs.reference.reference_scores`).
    """
    rule = success_rule or SuccessRule()
    own = envs is None
    envs = envs if envs is not None else [make_env(env_id, **env_options) for _ in range(episodes)]
    try:
        # All episodes start at once, one per env copy: the policy sees one batch per step.
        done = list(run_episodes(envs[:episodes], BatchFunction(act), _outcome(rule), lambda o: bool(o[2]),
                                 seed=seed, episodes=episodes))
    finally:
        if own:
            for e in envs:
                e.close()
    returns = np.array([o[0] for o in done], dtype=np.float64)
    lengths = np.array([o[1] for o in done], dtype=np.int64)
    success = [o[2] for o in done]
    refs = refs if refs is not None else reference_scores(env_id)
    mean = float(returns.mean())
    return EvalResult(
        episodes=episodes,
        return_mean=mean,
        return_std=float(returns.std()),
        success_rate=success_rate_of(success),
        length_mean=float(lengths.mean()),
        normalized_score=refs.normalize(mean) if refs else None,
        returns=returns.tolist(),
        lengths=lengths.tolist(),
        successes=success,
    )
