"""``uges collect``: roll a policy out, record a person, or import a dataset, into a Minari dataset.

Three ways in, one way out (a new dataset of the run, written atomically):

* :func:`collect` with ``policy="random"`` / ``"scripted"``: seeded rollouts;
* :func:`collect` with ``policy="soa"``: the sub-optimal agent (trained here
  first unless the run already has a matching one, or ``agent`` names one),
  rolled out in ``lockstep_envs`` envs at once so that its network runs once per
  step for all of them (:func:`uges_cli.rollout.core.collect_episodes`), prepared by
  :func:`uges_cli.agents.prepare.prepare_agent`:
  QR-DQN on discrete envs (Monolith), a snapshot of a SAC training run on
  Box-action (MuJoCo) envs;
* :func:`collect` with ``policy="expert"`` (Box-action envs only): the final
  snapshot of that SAC training run, rolled out the same way;
* :func:`collect` with ``policy="human"``: the teleop recorder
  (:mod:`uges_cli.rollout.teleop`), episodes labelled ``human`` with the operator's name;
* :func:`import_dataset`: an existing Minari dataset relabelled with a source
  label (:mod:`uges_cli.data.importing`).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym

from uges_cli.agents.online import torch_threads
from uges_cli.agents.prepare import prepare_agent
from uges_cli.config.collect import CollectConfig, ImportConfig  # noqa: E402  (the options live in uges_cli.config)
from uges_cli.data.dataset_stats import DatasetStats
from uges_cli.data.minari_write import write_dataset
from uges_cli.data.validate import checked
from uges_cli.envs.make import make_env
from uges_cli.envs.reference import reference_scores
from uges_cli.errors import UgesError
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.rollout.policies import COLLECT_POLICIES, check_policy_env, make_policy
from uges_cli.run.run_dir import RunDir, default_author
from uges_cli.storage.run_paths import relativize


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


class _EpisodeCounter:
    """Counts episodes as they stream by and reports (episodes, successful, steps) so far."""

    def __init__(self, on_episode: Callable[[int, int, int], None] | None):
        self.on_episode = on_episode
        self.episodes = self.successful = self.steps = 0

    def __call__(self, ep) -> None:
        self.episodes += 1
        self.successful += int(bool(ep.success))  # None (not defined) is not a success
        self.steps += ep.length
        if self.on_episode is not None:
            self.on_episode(self.episodes, self.successful, self.steps)


def collect(
    cfg: CollectConfig,
    run: RunDir,
    on_episode: Callable[[int, int, int], None] | None = None,
    on_train: Callable[[dict], None] | None = None,
) -> CollectResult:
    """Collect episodes with ``cfg.policy`` into a new dataset of ``run``.

    Args:
        cfg: the options.
        run: the run directory.
        on_episode: called after each episode with (episodes, successful, steps) so far.
        on_train: ``soa``/``expert``: training progress records (see
            :func:`uges_cli.agents.qrdqn_online.train_soa` and
            :func:`uges_cli.agents.sac_online.train_sac`), when an agent is trained.

    Returns:
        Where the dataset went and what is in it.

    Raises:
        UsageError: bad options, unknown env or policy.
        UgesError: the dataset exists (without force), ``successful`` was not
            reached, no display for ``human``, or the operator kept nothing;
            ``soa``: an agent for another env, observation mode, target or
            optimal, or training that ran out of budget; SAC (``soa``/``expert``
            on Box-action envs): an agent for another env, options, seed or
            budget, or no snapshot in the band.
    """
    cfg.validate()
    cfg.check_env()  # the env exists, takes the options and has the policy; --successful can count
    name = cfg.name or cfg.policy
    dest = run.dataset_path(name)
    run.prepare_to_write()  # a damaged manifest is refused before anything is collected
    if dest.exists() and not cfg.force:
        raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
    env = make_env(cfg.env, **cfg.env_options)
    human = cfg.policy == "human"
    notes: list[str] = []
    facts: dict[str, Any] = {}
    reference = None  # SAC agents: the R_random / R_ref of the normalised share
    stack = contextlib.ExitStack()  # the agents' extra envs and torch threads
    try:
        continuous = isinstance(env.action_space, gym.spaces.Box)
        cfg.check_agent_kind(continuous)
        rule = SuccessRule(cfg.success_return)
        count = _EpisodeCounter(on_episode)

        author = cfg.author or default_author()
        extra_meta: dict[str, Any] = {}
        if human:
            from uges_cli.rollout import teleop

            check_policy_env("human", env)
            operator = (cfg.operator or cfg.author or default_author()).strip()
            author = operator
            summary = teleop.TeleopSummary()
            device = cfg.device or "keyboard"
            episodes = teleop.record_demonstrations(
                env, operator=operator, seed=cfg.seed, success_rule=rule, episodes=cfg.episodes,
                successful=cfg.successful, window_scale=cfg.window_scale, device=device, hold=cfg.hold,
                summary=summary, on_episode=count,
            )
            controls = {"keys": dict(teleop.KEY_HELP)}  # the keys work with a gamepad too
            if device == "gamepad":
                controls["gamepad"] = dict(teleop.GAMEPAD_HELP)
            extra_meta = {"operator": operator,
                          "teleop": {"device": device, **controls, "one_press_one_step": True}}
            how = ("a gamepad (one d-pad press or stick push = one step)" if device == "gamepad"
                   else "the keyboard (one key press = one step)")
            description = f"human demonstrations on {cfg.env} by {operator}, teleoperated with {how}; recorded by uges."
        elif cfg.policy in ("soa", "expert"):
            prepared = prepare_agent(cfg, run, env, continuous, on_train)
            notes.extend(prepared.notes)
            facts[prepared.key] = prepared.facts
            reference = prepared.reference
            policy = make_policy(cfg.policy, env, agent=prepared.agent)
            # A trained agent's network runs once per step for all envs, on one torch
            # thread (the batches are small; a second thread only adds synchronisation).
            envs = [env] + [make_env(cfg.env, **cfg.env_options) for _ in range(cfg.lockstep_envs - 1)]
            stack.callback(lambda: [e.close() for e in envs[1:]])
            stack.enter_context(torch_threads(1))
            episodes = _rollout(cfg, envs, policy, rule, count)
            extra_meta, description = prepared.extra_meta, prepared.description
            if not continuous:  # the offline agents are evaluated greedily: report the SOA that way too
                description = _with_greedy(policy, cfg, prepared, description, notes)
        elif cfg.policy == "human-model":
            policy = make_policy(cfg.policy, env, human_model=cfg.human_model, operators=cfg.operator_names())
            episodes = _rollout(cfg, [env], policy, rule, count)
            extra_meta, line = _human_model_facts(cfg)
            description = f"{cfg.policy} policy on {cfg.env}: {line}; collected by uges."
        else:
            episodes = _rollout(cfg, [env], make_policy(cfg.policy, env), rule, count)
            description = f"{cfg.policy} policy on {cfg.env}: {COLLECT_POLICIES[cfg.policy]}; collected by uges."
        refs = reference_scores(cfg.env) if reference is None else None
        if reference is not None:
            ref_min, ref_max, ref_described = reference.random_return, reference.ref_return, reference.describe()
        else:
            ref_min, ref_max = (refs.min_score, refs.max_score) if refs else (None, None)
            ref_described = refs.describe() if refs else None
        t0 = time.perf_counter()
        digest, stats = write_dataset(
            dest,
            episodes,
            observation_space=env.observation_space,
            action_space=env.action_space,
            env_spec=env.spec,
            algorithm_name=cfg.policy,
            description=description,
            author=author,
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            uges_metadata={
                "source_policy": cfg.policy,
                "seed": cfg.seed,
                "success_rule": rule.describe(),
                "env_options": dict(cfg.env_options),
                "reference_scores": ref_described,
                **extra_meta,
            },
            force=cfg.force,
            dataset_id=run.dataset_id_of(dest),
        )
        seconds = time.perf_counter() - t0
    finally:
        stack.close()
        env.close()
    if reference is not None:  # what the data itself scored, for the manifest
        facts["sac_agent"] = {**facts["sac_agent"], "data_return_mean": stats.mean_return,
                              "data_share": reference.share(stats.mean_return)}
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


def _human_model_facts(cfg: CollectConfig) -> tuple[dict[str, Any], str]:
    """The uges metadata and the description line of a ``human-model`` collection.

    The plan-follower's line is the policy's line of earlier releases; the operators'
    names each operator with its habits (each episode's ``operator`` label says who drove).
    """
    from uges_cli.rollout.policies import PLAN_FOLLOWER

    if cfg.human_model == "plan-follower":
        return {"human_model": "plan-follower"}, PLAN_FOLLOWER
    from uges_cli.envs.monolith_operators import OPERATORS

    names = cfg.operator_names()
    styles = {n: OPERATORS[n].summary for n in names}
    who = "; ".join(f"{n} ({text})" for n, text in styles.items())
    line = (f"a modelled human operator, not reading the scripted expert's plan: {who}" if len(names) == 1 else
            f"modelled human operators, none reading the scripted expert's plan, one drawn per episode from its "
            f"seed and named in its operator label: {who}")
    return {"human_model": "operators", "operators": styles}, line


def _with_greedy(policy: Any, cfg: CollectConfig, prepared: Any, description: str, notes: list[str]) -> str:
    """Measure the Monolith SOA greedily, record it next to its epsilon-greedy score, and say so."""
    from uges_cli.rollout.policies import soa_greedy_scores

    greedy = soa_greedy_scores(policy, cfg.env, dict(cfg.env_options))
    prepared.facts["greedy"] = greedy  # the dataset's soa_agent metadata and the manifest entry
    eps = prepared.facts.get("rollout_epsilon", 0.0)
    line = (f"greedy (epsilon 0, as offline agents are evaluated) it scores mean return {greedy['return_mean']:.3f}, "
            f"success {greedy['success_rate']:.0%} over {greedy['episodes']} evaluation episodes; the data is "
            f"epsilon-greedy (epsilon {eps:g}, measured mean return {prepared.facts['measured_success']:.3f})")
    notes.append(f"SOA: {line}")
    return f"{description.rstrip('.')}; {line}."


def _rollout(cfg: CollectConfig, envs: list, policy: Any, rule: SuccessRule,
             count: _EpisodeCounter) -> Iterator[Any]:
    """The episodes of ``policy`` in ``envs``, with ``--max-episodes`` defaulting to 50 x ``--successful``."""
    max_eps = cfg.max_episodes
    if cfg.successful is not None and max_eps is None:
        max_eps = 50 * cfg.successful
    return collect_episodes(envs, policy, seed=cfg.seed, source=cfg.policy, success_rule=rule,
                            episodes=cfg.episodes, successful=cfg.successful, max_episodes=max_eps, on_episode=count)


# --------------------------------------------------------------------------- import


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
    run.prepare_to_write()
    if dest.exists() and not cfg.force:
        raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
    from uges_cli.data import lerobot_format

    if lerobot_format.is_lerobot_dir(Path(cfg.source).expanduser()):
        return _import_lerobot(cfg, run, dest, on_start, on_episode)
    if cfg.reward is not None:
        raise UgesError(f"--reward is for LeRobot datasets (a folder with meta/info.json); {cfg.source} is a "
                        "Minari dataset, whose rewards are its own")
    src = importing.resolve_source(cfg.source)
    reader = src.reader
    if reader.total_episodes == 0:
        raise UgesError(f"{src.path} holds no episodes; nothing to import")
    env, env_from = importing.env_for_check(reader, cfg.env, cfg.env_options)
    try:
        # The copy's spaces: the env's where the dataset fits it through a lossless cast.
        obs_space, act_space = importing.check_fits_env(reader, env)
        cast = importing.casts(reader, obs_space, act_space)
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
              "env_checked_against": f"{env_id} ({env_from})" if env_from != "none" else "none",
              **({"cast": cast} if cast else {})}
    origin = relativize(origin, run.path)  # a source inside the run: relative to it (storage.run_paths)
    if on_start is not None:
        on_start(reader.total_episodes)

    rule = SuccessRule(cfg.success_return)
    tally = importing.SuccessTally()
    count = _EpisodeCounter(on_episode)

    old_description = str(meta.get("description", "")).strip()
    description = (f"{reader.dataset_id} imported by uges from {cfg.source}, every episode labelled "
                   f"source={cfg.label}." + (f" Original description: {old_description}" if old_description else ""))
    t0 = time.perf_counter()
    digest, stats = write_dataset(
        dest,
        # Checked at the door: every episode, before it is written (the copy appears only if all pass).
        checked(importing.cast_episodes(
                    _with_operator(importing.relabelled_episodes(reader, cfg.label, rule, tally=tally,
                                                                 on_episode=count), cfg.operator),
                    obs_space, act_space, cast),
                obs_space, act_space, f"dataset {cfg.source}"),
        observation_space=obs_space,
        action_space=act_space,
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
        dataset_id=run.dataset_id_of(dest),
    )
    seconds = time.perf_counter() - t0
    _record_import(run, cfg, origin, dest, digest, stats, tally)
    return CollectResult(dest, digest, stats, seconds)


def _record_import(run: RunDir, cfg: Any, origin: str, dest: Path, digest: str, stats: Any, tally: Any) -> None:
    """The manifest entry of an import (Minari or LeRobot)."""
    run.record(
        "collect",
        config={"import": asdict(cfg)},
        inputs={"imported_from": origin},
        outputs={"dataset": str(dest.relative_to(run.path)), "content_hash": digest},
        stats=stats.to_dict(),
        success_decided_by=tally.to_dict(),
    )


def _with_operator(episodes: Iterator[Any], operator: str | None) -> Iterator[Any]:
    """``episodes`` with ``operator`` as their operator label (``--operator``), else as they are."""
    for ep in episodes:
        if operator is not None:
            ep.extra = {**(ep.extra or {}), "operator": operator}
        yield ep


def _import_lerobot(
    cfg: ImportConfig,
    run: RunDir,
    dest: Path,
    on_start: Callable[[int], None] | None,
    on_episode: Callable[[int, int, int], None] | None,
) -> CollectResult:
    """``import_dataset`` of a LeRobot v3 folder (:mod:`uges_cli.data.lerobot_format`).

    The spaces are the env's (``cfg.env``), else the ones uges recorded when it
    exported the dataset, else unbounded Boxes of the frames' shapes; rewards are
    ``next.reward``, or ``cfg.reward``'s rule (one of them is required).
    """
    from uges_cli.data import importing
    from uges_cli.data import lerobot_format as lr

    path = Path(cfg.source).expanduser()
    src = lr.open_lerobot(path)
    if not src.has(lr.REWARD) and cfg.reward is None:
        raise UgesError(f"{path} has no rewards (no next.reward feature): say what they are with --reward "
                        f"success-at-end ({lr.REWARD_RULES['success-at-end']}) or --reward zero")
    env_spec = src.recorded_env_spec()
    if cfg.env is not None or cfg.env_options:
        env = make_env(cfg.env or (env_spec.id if env_spec is not None else "uges/Monolith-v0"), **cfg.env_options)
        try:
            obs_space, act_space, env_spec = env.observation_space, env.action_space, env.spec
        finally:
            env.close()
        env_from = "--env"
    elif (recorded := src.recorded_spaces()) is not None:
        (obs_space, act_space), env_from = recorded, "the spaces uges recorded in meta/uges.json"
    else:
        (obs_space, act_space), env_from = lr.data_spaces(src), "none (unbounded spaces of the frames' shapes)"
    env_id = env_spec.id if env_spec is not None else None
    refs = reference_scores(env_id) if env_id else None
    origin = relativize({**src.describe(), "ref": cfg.source, "env_checked_against": env_from,
                         **({"reward_rule": f"{cfg.reward}: {lr.REWARD_RULES[cfg.reward]}"} if cfg.reward else {})},
                        run.path)
    notes = [] if src.sidecar is not None else [
        "the observation after each episode's last frame is not in a LeRobot dataset: it repeats the last one"]
    if src.ignored:
        notes.append(f"left out (uges imports state observations): {', '.join(src.ignored)}")
    if on_start is not None:
        on_start(src.total_episodes)
    tally = importing.SuccessTally()
    count = _EpisodeCounter(on_episode)
    episodes = lr.lerobot_episodes(src, obs_space, act_space, label=cfg.label, operator=cfg.operator,
                                   reward_rule=cfg.reward, success_return=cfg.success_return, tally=tally,
                                   on_episode=count)
    description = (f"LeRobot dataset {src.dataset_id} ({src.info.get('codebase_version')}, "
                   f"{src.info.get('fps')} fps) imported by uges from {cfg.source}, every episode labelled "
                   f"source={cfg.label}" + (f", operator={cfg.operator}" if cfg.operator else "") + ".")
    t0 = time.perf_counter()
    digest, stats = write_dataset(
        dest,
        checked(episodes, obs_space, act_space, f"dataset {cfg.source}"),
        observation_space=obs_space,
        action_space=act_space,
        env_spec=env_spec,
        algorithm_name=cfg.label,
        description=description,
        author=cfg.author or cfg.operator or default_author(),
        ref_min_score=refs.min_score if refs else None,
        ref_max_score=refs.max_score if refs else None,
        uges_metadata={
            "source_policy": cfg.label,
            "imported_from": origin,
            "success_rule": "uges label (meta/uges.json), else next.success at the last frame, else "
                            + ("every episode (--reward success-at-end)" if cfg.reward == "success-at-end" else
                               f"return >= {cfg.success_return:g}" if cfg.success_return is not None else
                               "not defined"),
            "env_options": dict(env_spec.kwargs) if env_spec is not None else {},
            "reference_scores": refs.describe() if refs else None,
            **({"operator": cfg.operator} if cfg.operator else {}),
        },
        force=cfg.force,
        dataset_id=run.dataset_id_of(dest),
    )
    seconds = time.perf_counter() - t0
    _record_import(run, cfg, origin, dest, digest, stats, tally)
    return CollectResult(dest, digest, stats, seconds, notes)
