"""``uges collect``: roll a policy out, record a person, or import a dataset, into a Minari dataset.

Three ways in, one way out (a new dataset of the run, written atomically):

* :func:`collect` with ``policy="random"`` / ``"scripted"``: seeded rollouts;
* :func:`collect` with ``policy="soa"``: the sub-optimal agent (trained here
  first unless the run already has a matching one, or ``agent`` names one),
  rolled out in ``lockstep_envs`` envs at once so that its network runs once per
  step for all of them (:func:`uges_cli.rollout.collect_episodes_lockstep`):
  QR-DQN on discrete envs (Monolith), a snapshot of a SAC training run on
  Box-action (MuJoCo) envs;
* :func:`collect` with ``policy="expert"`` (Box-action envs only): the final
  snapshot of that SAC training run, rolled out the same way;
* :func:`collect` with ``policy="human"``: the teleop recorder
  (:mod:`uges_cli.teleop`), episodes labelled ``human`` with the operator's name;
* :func:`import_dataset`: an existing Minari dataset relabelled with a source
  label (:mod:`uges_cli.data.importing`).
"""

from __future__ import annotations

import contextlib
import math
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym

from uges_cli.data.minari_io import DatasetStats, write_dataset
from uges_cli.envs import MONOLITH_ID
from uges_cli.envs.make import make_env
from uges_cli.envs.reference import reference_scores
from uges_cli.errors import UgesError, UsageError
from uges_cli.policies import COLLECT_POLICIES, check_policy_env, make_policy
from uges_cli.rollout import SuccessRule, collect_episodes, collect_episodes_lockstep
from uges_cli.runs import RunDir, default_author

_LABEL_RE = re.compile(r"^[A-Za-z0-9][-\w]*$")
#: Options of ``CollectConfig`` that only the trained agents (``--policy soa`` or ``expert``) take.
AGENT_OPTIONS = ("target", "agent", "agent_steps", "optimal", "agent_name", "device")
#: The agent options that train an agent (meaningless with ``--agent``, which uses one as it is).
TRAIN_OPTIONS = ("agent_steps", "agent_name", "device")
#: Env ids whose action space is known without making the env (True: Box, SAC; False: discrete, QR-DQN).
KNOWN_CONTINUOUS = {MONOLITH_ID: False, "HalfCheetah-v5": True, "Ant-v5": True}
DEFAULT_TARGET = 0.6


@dataclass
class CollectConfig:
    """Options of ``uges collect``.

    Attributes:
        env: Gymnasium env id.
        policy: ``random``, ``scripted``, ``human``, ``soa`` or ``expert`` (Box-action envs).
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
        target: ``soa`` only: the fraction of optimal to train the agent to, in
            (0, 1]; default 0.6 (accepted band: target..target + 0.15 of optimal).
            On Box-action envs: the normalised share (R - R_random) / (R_ref -
            R_random) of the SAC snapshot chosen as the SOA (same band rule).
        agent: ``soa``/``expert``: use this trained agent (QR-DQN: an ``agent.pt``
            or its folder; SAC: the agent folder or its ``agent.json``); nothing is trained.
        agent_steps: ``soa``/``expert``: training budget in env steps (default
            100,000 for QR-DQN, 1,000,000 for SAC).
        optimal: ``soa``/``expert``: the optimal mean return (QR-DQN default: the
            env's reference, for Monolith the scripted expert's measured success
            rate); SAC: R_ref of the share (default: the trained expert's measured
            mean return), e.g. a D4RL reference score.
        agent_name: ``soa``/``expert``: the agent's folder in ``RUN/agents/`` (default
            ``soa`` for QR-DQN, ``sac`` for SAC). A QR-DQN agent there is reused when
            it was trained for the same env, env options, target and optimal; a SAC
            agent when it was trained for the same env, env options, seed and
            budget; another one there is an error.
        device: SAC only: torch device of the training (default ``cpu``).
        lockstep_envs: ``soa``/``expert``: episodes rolled out side by side (one batched
            forward pass per step for all of them); 1 = one env, one forward pass per step.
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
    target: float | None = None
    agent: str | None = None
    agent_steps: int | None = None
    optimal: float | None = None
    agent_name: str | None = None
    device: str | None = None
    lockstep_envs: int = 16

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
        self._validate_agent()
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

    def _validate_agent(self) -> None:
        given = [f"--{k.replace('_', '-')}" for k in AGENT_OPTIONS if getattr(self, k) is not None]
        if self.policy not in ("soa", "expert"):
            if given:
                raise UsageError(f"{', '.join(given)}: only for --policy soa or expert")
            return
        if self.policy == "expert" and self.env == MONOLITH_ID:
            raise UsageError(f"--policy expert is a SAC agent for MuJoCo envs (HalfCheetah-v5, Ant-v5); "
                             f"the expert of {MONOLITH_ID} is --policy scripted")
        if self.policy == "expert" and self.target is not None:
            raise UsageError("--target: only for --policy soa (the expert is the final snapshot of the training)")
        t = self.target
        if t is not None and (not isinstance(t, (int, float)) or not math.isfinite(t) or not 0 < t <= 1):
            raise UsageError(f"--target must be a fraction of optimal in (0, 1], got {t}")
        if self.agent is not None:
            train_only = [f"--{k.replace('_', '-')}" for k in TRAIN_OPTIONS if getattr(self, k) is not None]
            if train_only:
                raise UsageError(f"{', '.join(train_only)}: these train an agent; --agent uses one as it is")
        if self.agent_steps is not None and self.agent_steps <= 0:
            raise UsageError(f"--agent-steps must be a positive number, got {self.agent_steps}")
        if self.optimal is not None and not math.isfinite(self.optimal):
            raise UsageError(f"--optimal must be a finite mean return, got {self.optimal}")
        if self.device is not None and not self.device.strip():
            raise UsageError("--device must not be empty")
        continuous = KNOWN_CONTINUOUS.get(self.env)
        if continuous is not None:
            self.check_agent_kind(continuous)
        if self.agent_name is not None and not _LABEL_RE.match(self.agent_name):
            raise UsageError(f"--agent-name must be a word of letters, digits, '-' or '_', got {self.agent_name!r}")
        if self.lockstep_envs < 1:
            raise UsageError(f"lockstep_envs must be >= 1, got {self.lockstep_envs}")

    def check_agent_kind(self, continuous: bool) -> None:
        """The checks of ``soa``/``expert`` that depend on the agent: SAC (Box actions) or QR-DQN (discrete).

        Raises:
            UsageError: ``expert`` on a discrete env; for QR-DQN, ``--target`` or
                ``--optimal`` with ``--agent`` (they train one), an ``--optimal`` that
                is not positive, or ``--device``.
        """
        if self.policy not in ("soa", "expert") or continuous:
            return  # SAC: --target and --optimal choose a snapshot, also of a given --agent
        if self.policy == "expert":
            raise UsageError(f"--policy expert is a SAC agent and needs continuous (Box) actions; {self.env} has "
                             f"discrete ones (use --policy soa or scripted)")
        if self.agent is not None:
            train_only = [f"--{k}" for k in ("target", "optimal") if getattr(self, k) is not None]
            if train_only:
                raise UsageError(f"{', '.join(train_only)}: these train an agent; --agent uses one as it is")
        if self.optimal is not None and self.optimal <= 0:
            raise UsageError(f"--optimal must be a positive mean return, got {self.optimal}")
        if self.device is not None:
            raise UsageError("--device: only for SAC agents (MuJoCo envs); the QR-DQN SOA trains on the CPU")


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
        self.successful += int(ep.success)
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
    name = cfg.name or cfg.policy
    dest = run.dataset_path(name)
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
        elif cfg.policy in ("soa", "expert") and continuous:
            actor, sac_facts, reference, sac_notes = prepare_sac_agent(cfg, run, env, on_train)
            notes.extend(sac_notes)
            facts["sac_agent"] = sac_facts
            policy = make_policy(cfg.policy, env, agent=actor)
            episodes = _rollout_lockstep(cfg, env, policy, cfg.policy, rule, count, stack)
            extra_meta = {"sac_agent": sac_facts, "acting": "stochastic"}
            description = _sac_description(cfg, sac_facts, reference)
        elif cfg.policy == "soa":
            agent, soa_facts, soa_notes = prepare_soa_agent(cfg, run, env, on_train)
            notes.extend(soa_notes)
            facts["soa_agent"] = soa_facts
            policy = make_policy("soa", env, agent=agent)
            episodes = _rollout_lockstep(cfg, env, policy, "soa", rule, count, stack)
            extra_meta = {"soa_agent": soa_facts}
            description = (f"soa policy on {cfg.env}: a QR-DQN agent trained online to "
                           f"{soa_facts['target']:g} x optimal (measured mean return "
                           f"{soa_facts['measured_success']:.3f}; optimal {soa_facts['optimal']:g} = "
                           f"{soa_facts['optimal_means']}), acting epsilon-greedy with epsilon "
                           f"{soa_facts['rollout_epsilon']:g}; collected by uges.")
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
        refs = reference_scores(cfg.env) if reference is None else None
        if reference is not None:
            ref_min, ref_max, ref_described = reference.random_return, reference.ref_return, reference.describe()
        else:
            ref_min, ref_max = (refs.min_score, refs.max_score) if refs else (None, None)
            ref_described = refs.describe() if refs else None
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
            )
        except RuntimeError as exc:  # --successful not reached within --max-episodes
            raise UgesError(str(exc)) from None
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


# --------------------------------------------------------------------------- soa


def _rollout_lockstep(cfg: CollectConfig, env: Any, policy: Any, source: str, rule: SuccessRule,
                      count: _EpisodeCounter, stack: contextlib.ExitStack) -> Iterator[Any]:
    """A trained agent's episodes from ``cfg.lockstep_envs`` envs side by side (``env`` and copies).

    The copies and the one-thread setting are released by ``stack`` once the episodes are written.
    """
    max_eps = cfg.max_episodes
    if cfg.successful is not None and max_eps is None:
        max_eps = 50 * cfg.successful
    envs = [env] + [make_env(cfg.env, **cfg.env_options) for _ in range(cfg.lockstep_envs - 1)]
    stack.callback(lambda: [e.close() for e in envs[1:]])
    stack.enter_context(_torch_threads(1))  # see collect_episodes_lockstep
    return collect_episodes_lockstep(
        envs, policy, seed=cfg.seed, source=source, success_rule=rule,
        episodes=cfg.episodes, successful=cfg.successful, max_episodes=max_eps,
        on_episode=count,
    )


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch CPU threads, then restore the previous number."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run_relative(path: Path, run: RunDir) -> str:
    """``path`` relative to the run directory when it lies inside it, else absolute."""
    p = Path(path).absolute()
    try:
        return str(p.relative_to(run.path.absolute()))
    except ValueError:
        return str(p)


def _agent_mismatch(meta: dict[str, Any], env: Any, target: float, optimal: float | None) -> list[str]:
    """How an agent's recorded setup differs from what a collection asks for (empty: it matches)."""
    from uges_cli.agents.qrdqn_online import _env_facts

    env_id, obs_mode, obs_shape, _ = _env_facts(env)
    out = []
    if meta.get("env_id") != env_id:
        out.append(f"env {meta.get('env_id')} there, {env_id} now")
    if meta.get("obs_mode") != obs_mode:
        out.append(f"obs {meta.get('obs_mode')} there, {obs_mode} now")
    elif list(meta.get("obs_shape", [])) != list(obs_shape):
        out.append(f"observations {tuple(meta.get('obs_shape', []))} there, {obs_shape} now")
    if not math.isclose(float(meta.get("target", -1)), target, abs_tol=1e-9):
        out.append(f"target {meta.get('target')} there, {target:g} now")
    if optimal is None and meta.get("optimal_given"):
        out.append(f"optimal {meta.get('optimal')} (given) there, the reference optimum now")
    elif optimal is not None and not math.isclose(float(meta.get("optimal", -1)), optimal, abs_tol=1e-9):
        out.append(f"optimal {meta.get('optimal')} there, {optimal:g} now")
    return out


def prepare_soa_agent(cfg: CollectConfig, run: RunDir, env: Any,
                      on_train: Callable[[dict], None] | None = None) -> tuple[Any, dict[str, Any], list[str]]:
    """The SOA to collect with: ``cfg.agent``, else a matching one in ``RUN/agents/<name>``, else train it.

    An agent already in ``RUN/agents/<name>/agent.pt`` is reused when it was
    trained for the same env id, observation mode and shape, target and optimal
    (the reference one, or the same ``--optimal``); the seed and ``--agent-steps``
    do not matter. An unfinished training there (``training.pt``) is resumed.

    Returns:
        The loaded agent, the facts recorded with the dataset, and notes for the user.

    Raises:
        UgesError: the agent is for another setup, or training ran out of budget.
    """
    from uges_cli.agents.qrdqn_online import (AGENT_FILE, SOAConfig, agent_file, file_sha256, load_agent,
                                              train_soa)

    notes: list[str] = []
    if cfg.agent is not None:
        path = agent_file(cfg.agent)
        agent = load_agent(path)
        agent.check_env(env, what=f"{cfg.env} here")
        how = "given (--agent)"
    else:
        folder = run.agent_dir(cfg.agent_name or "soa")
        target = DEFAULT_TARGET if cfg.target is None else float(cfg.target)
        path = folder / AGENT_FILE
        if path.is_file():
            agent = load_agent(path)
            diff = _agent_mismatch(agent.meta, env, target, cfg.optimal)
            if diff:
                raise UgesError(f"{folder} holds an agent for another setup ({'; '.join(diff)}): give --agent-name "
                                f"NAME to train another, --agent {folder} to collect with it as it is, or remove it")
            how = "reused"
            notes.append(f"reused the agent in {folder} (measured success {agent.meta['measured_success']:.3f}, "
                         f"target {target:g} x optimal {agent.meta['optimal']:g}); --agent-name trains another")
        else:
            soa = SOAConfig(env=cfg.env, env_options=dict(cfg.env_options), target=target, optimal=cfg.optimal,
                            seed=cfg.seed)
            if cfg.agent_steps is not None:
                soa.agent_steps = int(cfg.agent_steps)
            result = train_soa(soa, folder, on_progress=on_train)
            agent = load_agent(result.path)
            how = "resumed and trained" if result.resumed else "trained"
            notes.append(f"{how} the agent in {folder}: {result.env_steps:,} env steps in {result.seconds:.0f} s, "
                         f"measured success {result.measured_success:.3f} (band {result.band[0]:.3f}.."
                         f"{result.band[1]:.3f})")
    m = agent.meta
    facts = {
        "path": _run_relative(path, run),
        "sha256": file_sha256(path),
        "how": how,
        "env_id": m["env_id"],
        "env_options": m.get("env_options", {}),
        "obs_mode": m.get("obs_mode"),
        "measured_success": m["measured_success"],
        "measured_success_means": m.get("measured_success_means"),
        "selection_success": m.get("selection_success"),
        "target": m["target"],
        "band": m.get("band"),
        "optimal": m["optimal"],
        "optimal_means": m["optimal_means"],
        "rollout_epsilon": m.get("rollout_epsilon", 0.0),
        "train_env_steps": m.get("train_env_steps"),
        "train_seconds": m.get("train_seconds"),
        "checkpoint_step": m.get("checkpoint_step"),
    }
    return agent, facts, notes


# --------------------------------------------------------------------------- sac (soa and expert on MuJoCo)


def prepare_sac_agent(cfg: CollectConfig, run: RunDir, env: Any, on_train: Callable[[dict], None] | None = None
                      ) -> tuple[Any, dict[str, Any], Any, list[str]]:
    """The SAC snapshot to collect with, for ``--policy soa`` or ``expert`` on a Box-action env.

    The agent is ``cfg.agent``, else the one in ``RUN/agents/<name>`` (default
    ``sac``) when it was trained for the same env id, env options, seed and
    budget (another one there is an error), else it is trained there now
    (:func:`uges_cli.agents.sac_online.train_sac`). The reference of the share is
    ``--optimal`` or the expert's measured return; ``expert`` is the final
    snapshot, ``soa`` the earliest confirmed one in the band of ``--target``
    (:func:`uges_cli.agents.sac_online.select_soa`), recorded in the agent's
    ``agent.json`` unless the agent was given with ``--agent``.

    Returns:
        The snapshot's :class:`~uges_cli.agents.sac_online.SACActor`, the facts
        recorded with the dataset and in the manifest, the
        :class:`~uges_cli.agents.sac_online.Reference`, and notes for the user.

    Raises:
        UsageError: bad options (``--optimal`` not above R_random...).
        UgesError: an agent for another setup, or no snapshot in the band.
    """
    from uges_cli.agents import sac_online
    from uges_cli.agents.qrdqn_online import file_sha256

    notes: list[str] = []
    scfg = sac_online.SACAgentConfig(env=cfg.env, env_options=dict(cfg.env_options), seed=cfg.seed,
                                     device=cfg.device or "cpu")
    if cfg.agent_steps is not None:
        scfg.agent_steps = int(cfg.agent_steps)
    if cfg.agent is not None:
        agent = sac_online.load_sac_agent(cfg.agent)
        how = "given (--agent)"
    else:
        folder = run.agent_dir(cfg.agent_name or "sac")
        if (folder / sac_online.AGENT_JSON).is_file():
            agent = sac_online.load_sac_agent(folder)
            diff = agent.mismatch(scfg.identity(env.spec.id if env.spec is not None else cfg.env))
            if diff:
                raise UgesError(f"{folder} holds a SAC agent for another setup ({'; '.join(diff)}): give --agent-name "
                                f"NAME to train another, --agent {folder} to collect with it as it is, or remove it")
            how = "reused"
            notes.append(f"reused the SAC agent in {folder} ({agent.meta['agent_steps']:,} env steps, seed "
                         f"{agent.meta['seed']}); --agent-name trains another")
        else:
            agent = sac_online.train_sac(scfg, folder, on_progress=on_train, optimal=cfg.optimal)
            how = "trained"
            m = agent.meta
            notes.append(f"trained the SAC agent in {folder}: {m['agent_steps']:,} env steps in "
                         f"{m['train_seconds']:.0f} s ({m['env_steps_per_s']:.0f} env steps/s with updates); "
                         f"expert mean return {m['expert']['confirm_return']:.1f}, random "
                         f"{m['random']['return_mean']:.1f}")
    agent.check_env(env, what=f"{cfg.env} here")
    reference = agent.reference(cfg.optimal)
    if cfg.policy == "expert":
        selection = agent.expert_selection(reference)
        selection["confirm_episodes"] = int(agent.meta["expert"]["confirm_episodes"])
        rule = "the final snapshot of the training (the whole --agent-steps budget)"
    else:
        target = DEFAULT_TARGET if cfg.target is None else float(cfg.target)
        selection = agent.choose_soa(target, sac_online.DEFAULT_TOLERANCE, reference)
        rule = agent.meta["soa_rule"]
    if how != "given (--agent)":
        agent.record_selection(selection)
    chosen = selection["chosen"]
    snapshot_path = agent.dir / chosen["file"]
    m = agent.meta
    facts = {
        "path": _run_relative(agent.dir, run),
        "how": how,
        "algorithm": m["algorithm"],
        "role": cfg.policy,
        "env_id": m["env_id"],
        "env_options": m.get("env_options", {}),
        "seed": m["seed"],
        "agent_steps": m["agent_steps"],
        "train_seconds": m.get("train_seconds"),
        "env_steps_per_s": m.get("env_steps_per_s"),
        "snapshot_step": chosen["step"],
        "snapshot_file": _run_relative(snapshot_path, run),
        "snapshot_sha256": file_sha256(snapshot_path),
        "selection_rule": rule,
        "eval_return": chosen["eval_return"],
        "eval_share": chosen["eval_share"],
        "confirm_return": chosen["confirm_return"],
        "confirm_share": chosen["confirm_share"],
        "confirm_episodes": selection["confirm_episodes"],
        "reference": reference.describe(),
        "acting": "stochastic: tanh(mu + std * noise), the noise drawn from a generator seeded per episode",
    }
    if cfg.policy == "soa":
        facts.update(target=selection["target"], tolerance=selection["tolerance"], band=selection["band"],
                     tried=selection["tried"])
        notes.append(f"soa = the snapshot at step {chosen['step']:,} of {m['agent_steps']:,}: share "
                     f"{chosen['confirm_share']:.3f} on fresh episodes (band {selection['band'][0]:.2f}.."
                     f"{selection['band'][1]:.2f}; {reference.short()})")
    else:
        notes.append(f"expert = the final snapshot (step {chosen['step']:,}): mean return "
                     f"{chosen['confirm_return']:.1f}, share {chosen['confirm_share']:.3f} ({reference.short()})")
    return agent.actor(chosen["step"]), facts, reference, notes


def _sac_description(cfg: CollectConfig, f: dict[str, Any], reference: Any) -> str:
    """The dataset description of a SAC collection: who acted, and the reference, in words."""
    ref = (f"normalised share = (R - R_random) / (R_ref - R_random) with R_random = {reference.random_return:.1f} "
           f"({reference.random_means}) and R_ref = {reference.ref_return:.1f} ({reference.ref_means})")
    trained = f"a SAC agent trained online on {f['env_id']} for {f['agent_steps']:,} env steps (seed {f['seed']})"
    if cfg.policy == "expert":
        who = (f"expert policy on {cfg.env}: the final snapshot of {trained}, mean return "
               f"{f['confirm_return']:.1f} on {f['confirm_episodes']} fresh episodes (share {f['confirm_share']:.3f})")
    else:
        lo, hi = f["band"]
        who = (f"soa policy on {cfg.env}: the snapshot at step {f['snapshot_step']:,} of {trained}, the earliest "
               f"whose share is in {lo:.2f}..{hi:.2f} (target {f['target']:g}); mean return "
               f"{f['confirm_return']:.1f} on {f['confirm_episodes']} fresh episodes (share {f['confirm_share']:.3f})")
    return f"{who}; {ref}; acting stochastically (sampled actions, seeded per episode); collected by uges."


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
    count = _EpisodeCounter(on_episode)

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
