"""The agent a collection rolls out (``--policy soa`` or ``expert``): given, reused from the run, or trained now.

:func:`prepare_agent` is what ``uges collect`` calls: it picks QR-DQN (discrete
actions, Monolith) or SAC (Box actions, MuJoCo), finds the agent (``--agent``,
else a matching one in ``RUN/agents/<name>``, else it trains one there), and
returns it with the facts a dataset and the run manifest record about it, the
dataset description, and notes for the user.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from uges_cli.agents import qrdqn_online, sac_online
from uges_cli.agents.qrdqn_agent import AGENT_FILE, agent_file, env_facts, load_agent
from uges_cli.agents.sac_agent import AGENT_JSON, DEFAULT_TOLERANCE, Reference, load_sac_agent
from uges_cli.config.collect import DEFAULT_TARGET, CollectConfig
from uges_cli.errors import UgesError
from uges_cli.run.run_dir import RunDir
from uges_cli.storage.atomic import file_sha256
from uges_cli.storage.run_paths import run_relative


@dataclass
class PreparedAgent:
    """What a collection needs to know about its agent."""

    agent: Any
    """What :func:`uges_cli.rollout.policies.make_policy` takes: a loaded ``SOAAgent`` or the chosen ``SACActor``."""
    key: str
    """Where its facts go in the dataset's metadata and the manifest entry (``soa_agent``, ``sac_agent``)."""
    facts: dict[str, Any]
    description: str
    """The dataset description: who acted, and how well."""
    extra_meta: dict[str, Any]
    """Added to the dataset's uges metadata."""
    reference: Reference | None = None
    """SAC: the R_random / R_ref of the normalised share (the dataset's reference scores)."""
    notes: list[str] = field(default_factory=list)


def prepare_agent(cfg: CollectConfig, run: RunDir, env: Any, continuous: bool,
                  on_train: Callable[[dict], None] | None = None) -> PreparedAgent:
    """The agent for ``cfg.policy`` (``soa`` or ``expert``) in ``env``: SAC when ``continuous``, else QR-DQN.

    Raises:
        UsageError: bad options (``--optimal`` not above R_random...).
        UgesError: an agent for another setup, training out of budget, or no snapshot in the band.
    """
    if continuous:
        actor, facts, reference, notes = prepare_sac_agent(cfg, run, env, on_train)
        return PreparedAgent(actor, "sac_agent", facts, _sac_description(cfg, facts, reference),
                             {"sac_agent": facts, "acting": "stochastic"}, reference, notes)
    agent, facts, notes = prepare_soa_agent(cfg, run, env, on_train)
    description = (f"soa policy on {cfg.env}: a QR-DQN agent trained online to "
                   f"{facts['target']:g} x optimal (measured mean return "
                   f"{facts['measured_success']:.3f}; optimal {facts['optimal']:g} = "
                   f"{facts['optimal_means']}), acting epsilon-greedy with epsilon "
                   f"{facts['rollout_epsilon']:g}; collected by uges.")
    return PreparedAgent(agent, "soa_agent", facts, description, {"soa_agent": facts}, None, notes)


def _run_relative(path: Path, run: RunDir) -> str:
    """``path`` relative to the run directory when it lies inside it, else absolute."""
    return run_relative(path, run.path)


def _agent_mismatch(meta: dict[str, Any], env: Any, target: float, optimal: float | None) -> list[str]:
    """How an agent's recorded setup differs from what a collection asks for (empty: it matches)."""
    env_id, obs_mode, obs_shape, _ = env_facts(env)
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
            soa = qrdqn_online.SOAConfig(env=cfg.env, env_options=dict(cfg.env_options), target=target,
                                         optimal=cfg.optimal, seed=cfg.seed)
            if cfg.agent_steps is not None:
                soa.agent_steps = int(cfg.agent_steps)
            result = qrdqn_online.train_soa(soa, folder, on_progress=on_train)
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
    (:func:`uges_cli.agents.sac_agent.select_soa`), recorded in the agent's
    ``agent.json`` unless the agent was given with ``--agent``.

    Returns:
        The snapshot's :class:`~uges_cli.agents.sac_agent.SACActor`, the facts
        recorded with the dataset and in the manifest, the
        :class:`~uges_cli.agents.sac_agent.Reference`, and notes for the user.

    Raises:
        UsageError: bad options (``--optimal`` not above R_random...).
        UgesError: an agent for another setup, or no snapshot in the band.
    """
    notes: list[str] = []
    scfg = sac_online.SACAgentConfig(env=cfg.env, env_options=dict(cfg.env_options), seed=cfg.seed,
                                     device=cfg.device or "cpu")
    if cfg.agent_steps is not None:
        scfg.agent_steps = int(cfg.agent_steps)
    if cfg.agent is not None:
        agent = load_sac_agent(cfg.agent)
        how = "given (--agent)"
    else:
        folder = run.agent_dir(cfg.agent_name or "sac")
        if (folder / AGENT_JSON).is_file():
            agent = load_sac_agent(folder)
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
        selection = agent.choose_soa(target, DEFAULT_TOLERANCE, reference)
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
        "still_return": (m.get("still") or {}).get("return_mean"),
        "acting": "stochastic: tanh(mu + std * noise), the noise drawn from a generator seeded per episode",
    }
    if cfg.policy == "soa":
        facts.update(target=selection["target"], tolerance=selection["tolerance"], band=selection["band"],
                     tried=selection["tried"])
        notes.append(f"soa = the snapshot at step {chosen['step']:,} of {m['agent_steps']:,}: share "
                     f"{chosen['confirm_share']:.3f} on fresh episodes (band {selection['band'][0]:.2f}.."
                     f"{selection['band'][1]:.2f}; {reference.short()})")
    else:
        still = m.get("still")
        beside = (f"; zero actions return {still['return_mean']:.1f} on the same episodes" if still else "")
        notes.append(f"expert = the final snapshot (step {chosen['step']:,}): mean return "
                     f"{chosen['confirm_return']:.1f}, share {chosen['confirm_share']:.3f} ({reference.short()})"
                     f"{beside}")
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
