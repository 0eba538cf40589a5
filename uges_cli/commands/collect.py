"""``uges collect``: roll a policy out and store the episodes as a Minari dataset."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.data.minari_io import DatasetStats, write_dataset
from uges_cli.envs.make import make_env
from uges_cli.envs.reference import reference_scores
from uges_cli.errors import UgesError, UsageError
from uges_cli.policies import COLLECT_POLICIES, make_policy
from uges_cli.rollout import SuccessRule, collect_episodes
from uges_cli.runs import RunDir, default_author


@dataclass
class CollectConfig:
    """Options of ``uges collect``.

    Attributes:
        env: Gymnasium env id.
        policy: ``random`` or ``scripted``.
        episodes: collect exactly this many episodes (or give ``successful``).
        successful: collect until this many successful trajectories.
        max_episodes: give up (writing nothing) after this many episodes when
            ``successful`` is not reached; default 50 x ``successful``.
        seed: base seed; episode i resets with a seed derived from (seed, i).
        env_options: keyword arguments for the env (``obs``, ``image_size``...).
        name: dataset name in the run; default the policy's name.
        force: replace a dataset of the same name.
        success_return: dense tasks: an episode succeeds when its return reaches this.
        author: recorded in the dataset; default the login name.
    """

    env: str = "uges/Monolith-v0"
    policy: str = "scripted"
    episodes: int | None = None
    successful: int | None = None
    max_episodes: int | None = None
    seed: int = 0
    env_options: dict[str, Any] = field(default_factory=dict)
    name: str | None = None
    force: bool = False
    success_return: float | None = None
    author: str | None = None

    def validate(self) -> None:
        """Raise UsageError on inconsistent options."""
        if self.policy not in COLLECT_POLICIES:
            raise UsageError(f"unknown policy {self.policy!r} (known: {', '.join(COLLECT_POLICIES)})")
        if (self.episodes is None) == (self.successful is None):
            raise UsageError("give exactly one of --episodes and --successful")
        for key in ("episodes", "successful", "max_episodes"):
            v = getattr(self, key)
            if v is not None and v <= 0:
                raise UsageError(f"--{key.replace('_', '-')} must be a positive number, got {v}")


@dataclass
class CollectResult:
    """What ``collect`` produced."""

    path: Path
    content_hash: str
    stats: DatasetStats
    seconds: float

    @property
    def steps_per_s(self) -> float:
        return self.stats.steps / self.seconds if self.seconds > 0 else float("nan")


def collect(
    cfg: CollectConfig,
    run: RunDir,
    on_episode: Callable[[int, int, int], None] | None = None,
) -> CollectResult:
    """Collect episodes with ``cfg.policy`` into a new dataset of ``run``.

    Args:
        cfg: the options.
        run: the run directory.
        on_episode: called after each episode with (episodes, successful, steps) so far.

    Returns:
        Where the dataset went and what is in it.

    Raises:
        UsageError: bad options, unknown env or policy.
        UgesError: the dataset exists (without force), or ``successful`` was not reached.
    """
    cfg.validate()
    name = cfg.name or cfg.policy
    dest = run.dataset_path(name)
    if dest.exists() and not cfg.force:
        raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
    env = make_env(cfg.env, **cfg.env_options)
    try:
        policy = make_policy(cfg.policy, env)
        rule = SuccessRule(cfg.success_return)
        max_eps = cfg.max_episodes
        if cfg.successful is not None and max_eps is None:
            max_eps = 50 * cfg.successful
        counts = {"episodes": 0, "successful": 0, "steps": 0}

        def count(ep) -> None:
            counts["episodes"] += 1
            counts["successful"] += int(ep.success)
            counts["steps"] += ep.length
            if on_episode is not None:
                on_episode(counts["episodes"], counts["successful"], counts["steps"])

        episodes = collect_episodes(
            env, policy, seed=cfg.seed, source=cfg.policy, success_rule=rule,
            episodes=cfg.episodes, successful=cfg.successful, max_episodes=max_eps,
            on_episode=count,
        )
        refs = reference_scores(cfg.env)
        t0 = time.perf_counter()
        try:
            digest, stats = write_dataset(
                dest,
                episodes,
                observation_space=env.observation_space,
                action_space=env.action_space,
                env_spec=env.spec,
                algorithm_name=cfg.policy,
                description=f"{cfg.policy} policy on {cfg.env}: {COLLECT_POLICIES[cfg.policy]}; collected by uges.",
                author=cfg.author or default_author(),
                ref_min_score=refs.min_score if refs else None,
                ref_max_score=refs.max_score if refs else None,
                uges_metadata={
                    "source_policy": cfg.policy,
                    "seed": cfg.seed,
                    "success_rule": rule.describe(),
                    "env_options": dict(cfg.env_options),
                    "reference_scores": refs.describe() if refs else None,
                },
                force=cfg.force,
            )
        except RuntimeError as exc:  # --successful not reached within --max-episodes
            raise UgesError(str(exc)) from None
        seconds = time.perf_counter() - t0
    finally:
        env.close()
    run.record(
        "collect",
        config=asdict(cfg),
        outputs={"dataset": str(dest.relative_to(run.path)), "content_hash": digest},
        stats=stats.to_dict(),
    )
    return CollectResult(dest, digest, stats, seconds)
