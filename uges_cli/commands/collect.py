"""``uges collect``: roll a policy out, record a person, or import a dataset, into a Minari dataset.

Three ways in, one way out (a new dataset of the run, written atomically):

* :func:`collect` with ``policy="random"`` / ``"scripted"``: seeded rollouts;
* :func:`collect` with ``policy="human"``: the teleop recorder
  (:mod:`uges_cli.teleop`), episodes labelled ``human`` with the operator's name;
* :func:`import_dataset`: an existing Minari dataset relabelled with a source
  label (:mod:`uges_cli.data.importing`).
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.data.minari_io import DatasetStats, write_dataset
from uges_cli.envs.make import make_env
from uges_cli.envs.reference import reference_scores
from uges_cli.errors import UgesError, UsageError
from uges_cli.policies import COLLECT_POLICIES, check_policy_env, make_policy
from uges_cli.rollout import SuccessRule, collect_episodes
from uges_cli.runs import RunDir, default_author

_LABEL_RE = re.compile(r"^[A-Za-z0-9][-\w]*$")


@dataclass
class CollectConfig:
    """Options of ``uges collect``.

    Attributes:
        env: Gymnasium env id.
        policy: ``random``, ``scripted`` or ``human``.
        episodes: collect exactly this many episodes (or give ``successful``).
        successful: collect until this many successful trajectories.
        max_episodes: give up (writing nothing) after this many episodes when
            ``successful`` is not reached; default 50 x ``successful``. Not for
            ``human`` (the operator stops with Esc/Q).
        seed: base seed; episode i resets with a seed derived from (seed, i).
        env_options: keyword arguments for the env (``obs``, ``image_size``...).
        name: dataset name in the run; default the policy's name.
        force: replace a dataset of the same name.
        success_return: dense tasks: an episode succeeds when its return reaches this.
        author: recorded in the dataset; default the login name (``human``: the operator).
        operator: ``human`` only: who drives; default ``author``, else the login name.
        window_scale: ``human`` only: size of the teleop views (1.0 = 256 pixels).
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
    operator: str | None = None
    window_scale: float = 1.0

    def validate(self) -> None:
        """Raise UsageError on inconsistent options (UgesError: ``human`` without a display)."""
        if self.policy not in COLLECT_POLICIES:
            raise UsageError(f"unknown policy {self.policy!r} (known: {', '.join(COLLECT_POLICIES)})")
        if (self.episodes is None) == (self.successful is None):
            raise UsageError("give exactly one of --episodes and --successful")
        for key in ("episodes", "successful", "max_episodes"):
            v = getattr(self, key)
            if v is not None and v <= 0:
                raise UsageError(f"--{key.replace('_', '-')} must be a positive number, got {v}")
        if self.policy != "human":
            if self.operator is not None:
                raise UsageError("--operator is for --policy human (use --author for other policies)")
            if self.window_scale != 1.0:
                raise UsageError("--window-scale is for --policy human")
            return
        if self.max_episodes is not None:
            raise UsageError("--max-episodes does not apply to --policy human (the operator stops with Esc or Q)")
        if self.operator is not None and self.author is not None and self.operator != self.author:
            raise UsageError("for --policy human the operator is the author: give --operator only")
        if self.operator is not None and not self.operator.strip():
            raise UsageError("--operator must not be empty")
        if not 0 < self.window_scale <= 4:
            raise UsageError(f"--window-scale must be in (0, 4], got {self.window_scale}")
        from uges_cli.teleop import check_display

        check_display()  # before anything is made: no display, no session


@dataclass
class CollectResult:
    """What ``collect`` or ``import_dataset`` produced.

    Attributes:
        path: the new dataset's folder.
        content_hash: its content hash.
        stats: its counts.
        seconds: time spent producing the episodes and writing them.
        notes: things the user should know (the operator quit early...).
    """

    path: Path
    content_hash: str
    stats: DatasetStats
    seconds: float
    notes: list[str] = field(default_factory=list)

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
        UgesError: the dataset exists (without force), ``successful`` was not
            reached, no display for ``human``, or the operator kept nothing.
    """
    cfg.validate()
    name = cfg.name or cfg.policy
    dest = run.dataset_path(name)
    if dest.exists() and not cfg.force:
        raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
    env = make_env(cfg.env, **cfg.env_options)
    human = cfg.policy == "human"
    notes: list[str] = []
    facts: dict[str, Any] = {}
    try:
        rule = SuccessRule(cfg.success_return)
        counts = {"episodes": 0, "successful": 0, "steps": 0}

        def count(ep) -> None:
            counts["episodes"] += 1
            counts["successful"] += int(ep.success)
            counts["steps"] += ep.length
            if on_episode is not None:
                on_episode(counts["episodes"], counts["successful"], counts["steps"])

        author = cfg.author or default_author()
        extra_meta: dict[str, Any] = {}
        if human:
            from uges_cli import teleop

            check_policy_env("human", env)
            operator = (cfg.operator or cfg.author or default_author()).strip()
            author = operator
            summary = teleop.TeleopSummary()
            episodes = teleop.record_demonstrations(
                env, operator=operator, seed=cfg.seed, success_rule=rule, episodes=cfg.episodes,
                successful=cfg.successful, window_scale=cfg.window_scale, summary=summary, on_episode=count,
            )
            extra_meta = {"operator": operator, "teleop": {"keys": dict(teleop.KEY_HELP), "one_press_one_step": True}}
            description = (f"human demonstrations on {cfg.env} by {operator}, teleoperated with the keyboard "
                           f"(one key press = one step); recorded by uges.")
        else:
            policy = make_policy(cfg.policy, env)
            max_eps = cfg.max_episodes
            if cfg.successful is not None and max_eps is None:
                max_eps = 50 * cfg.successful
            episodes = collect_episodes(
                env, policy, seed=cfg.seed, source=cfg.policy, success_rule=rule,
                episodes=cfg.episodes, successful=cfg.successful, max_episodes=max_eps,
                on_episode=count,
            )
            description = f"{cfg.policy} policy on {cfg.env}: {COLLECT_POLICIES[cfg.policy]}; collected by uges."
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
                description=description,
                author=author,
                ref_min_score=refs.min_score if refs else None,
                ref_max_score=refs.max_score if refs else None,
                uges_metadata={
                    "source_policy": cfg.policy,
                    "seed": cfg.seed,
                    "success_rule": rule.describe(),
                    "env_options": dict(cfg.env_options),
                    "reference_scores": refs.describe() if refs else None,
                    **extra_meta,
                },
                force=cfg.force,
            )
        except RuntimeError as exc:  # --successful not reached within --max-episodes
            raise UgesError(str(exc)) from None
        seconds = time.perf_counter() - t0
    finally:
        env.close()
    if human:
        facts["teleop"] = summary.to_dict()
        if summary.quit_early:
            notes.append(f"the operator quit early: kept {summary.kept} episodes ({summary.successful} successful) "
                         f"of the {cfg.episodes or cfg.successful} asked for")
    run.record(
        "collect",
        config=asdict(cfg),
        outputs={"dataset": str(dest.relative_to(run.path)), "content_hash": digest},
        stats=stats.to_dict(),
        **facts,
    )
    return CollectResult(dest, digest, stats, seconds, notes)


# --------------------------------------------------------------------------- import


@dataclass
class ImportConfig:
    """Options of ``uges collect --import``.

    Attributes:
        source: a dataset folder, or a Minari id under the local Minari root.
        label: the ``source`` label every imported episode gets (``human``, ``soa``...).
        env: check the spaces against this env (default: the env spec the
            dataset records, if any) and record its spec in the copy.
        env_options: keyword arguments for that env (``obs``, ``image_size``...).
        name: dataset name in the run; default the label.
        force: replace a dataset of the same name.
        success_return: an episode succeeds when its return reaches this
            (otherwise see :mod:`uges_cli.data.importing`).
        author: recorded in the copy; default the source's author, else the login name.
    """

    source: str
    label: str
    env: str | None = None
    env_options: dict[str, Any] = field(default_factory=dict)
    name: str | None = None
    force: bool = False
    success_return: float | None = None
    author: str | None = None

    def validate(self) -> None:
        """Raise UsageError on bad options."""
        if not self.source or not str(self.source).strip():
            raise UsageError("--import needs a dataset path or a Minari dataset id")
        if not self.label or not _LABEL_RE.match(self.label):
            raise UsageError(
                f"--label must be a word of letters, digits, '-' or '_' (e.g. human, soa), got {self.label!r}"
            )


def _author_of(meta: dict[str, Any]) -> str | None:
    a = meta.get("author")
    if isinstance(a, (list, tuple, set)):
        a = ", ".join(sorted(str(x) for x in a))
    return str(a) if a else None


def import_dataset(
    cfg: ImportConfig,
    run: RunDir,
    on_start: Callable[[int], None] | None = None,
    on_episode: Callable[[int, int, int], None] | None = None,
) -> CollectResult:
    """Copy the Minari dataset ``cfg.source`` into ``run``, every episode labelled ``cfg.label``.

    The spaces are checked against the env first (``cfg.env``, else the env spec
    the dataset records); the copy keeps the source's reference scores and env
    spec (``cfg.env``'s spec when given), and its uges metadata records where it
    came from with the source's content hash (or a sha256 of its files).
    Episodes stream one at a time; nothing is written unless all of them are.

    Args:
        cfg: the options.
        run: the run directory.
        on_start: called with the number of episodes to import, once the source is checked.
        on_episode: called after each episode with (episodes, successful, steps) so far.

    Raises:
        UsageError: bad options, or an env that cannot be made.
        UgesError: no such dataset, the spaces do not fit the env, the source is
            empty or unreadable, or the destination exists (without force).
    """
    from uges_cli.data import importing

    cfg.validate()
    name = cfg.name or cfg.label
    dest = run.dataset_path(name)
    if dest.exists() and not cfg.force:
        raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
    src = importing.resolve_source(cfg.source)
    reader = src.reader
    if reader.total_episodes == 0:
        raise UgesError(f"{src.path} holds no episodes; nothing to import")
    env, env_from = importing.env_for_check(reader, cfg.env, cfg.env_options)
    try:
        importing.check_fits_env(reader, env)
        # The env the user named (or configured) is the one the copy is for; else the source's own.
        user_env = cfg.env is not None or bool(cfg.env_options)
        env_spec = env.spec if user_env and env is not None else importing.recorded_env_spec(reader)
    finally:
        if env is not None:
            env.close()
    env_id = env_spec.id if env_spec is not None else None
    meta = reader.metadata
    if "ref_min_score" in meta and "ref_max_score" in meta:
        ref_min, ref_max, ref_from = float(meta["ref_min_score"]), float(meta["ref_max_score"]), "the source"
    else:
        refs = reference_scores(env_id) if env_id else None
        ref_min, ref_max = (refs.min_score, refs.max_score) if refs else (None, None)
        ref_from = refs.describe() if refs else None
    origin = {**src.describe(), **importing.source_fingerprint(src), "source_env_id": reader.env_id,
              "env_checked_against": f"{env_id} ({env_from})" if env_from != "none" else "none"}
    if on_start is not None:
        on_start(reader.total_episodes)

    rule = SuccessRule(cfg.success_return)
    tally = importing.SuccessTally()
    counts = {"episodes": 0, "successful": 0, "steps": 0}

    def count(ep) -> None:
        counts["episodes"] += 1
        counts["successful"] += int(ep.success)
        counts["steps"] += ep.length
        if on_episode is not None:
            on_episode(counts["episodes"], counts["successful"], counts["steps"])

    old_description = str(meta.get("description", "")).strip()
    description = (f"{reader.dataset_id} imported by uges from {cfg.source}, every episode labelled "
                   f"source={cfg.label}." + (f" Original description: {old_description}" if old_description else ""))
    t0 = time.perf_counter()
    digest, stats = write_dataset(
        dest,
        importing.relabelled_episodes(reader, cfg.label, rule, tally=tally, on_episode=count),
        observation_space=reader.observation_space,
        action_space=reader.action_space,
        env_spec=env_spec,
        algorithm_name=str(meta.get("algorithm_name") or cfg.label),
        description=description,
        author=cfg.author or _author_of(meta) or default_author(),
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        uges_metadata={
            "source_policy": cfg.label,
            "imported_from": origin,
            "success_rule": importing.describe_success(rule),
            "env_options": dict(env_spec.kwargs) if env_spec is not None else {},
            "reference_scores": ref_from,
        },
        force=cfg.force,
    )
    seconds = time.perf_counter() - t0
    run.record(
        "collect",
        config={"import": asdict(cfg)},
        inputs={"imported_from": origin},
        outputs={"dataset": str(dest.relative_to(run.path)), "content_hash": digest},
        stats=stats.to_dict(),
        success_decided_by=tally.to_dict(),
    )
    return CollectResult(dest, digest, stats, seconds)
