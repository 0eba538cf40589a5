"""A finished SAC training run: its snapshots, the reference of a share, and the snapshot chosen as the SOA.

* **the reference**: a normalised share, as D4RL normalises scores::

      share(R) = (R - R_random) / (R_ref - R_random)

  ``R_random`` is the measured mean return of uniformly random actions;
  ``R_ref`` is ``--optimal`` when given (a D4RL reference score, say), else the
  measured mean return of the trained expert (the final snapshot) on
  ``confirm_episodes`` fresh episodes.
* **the expert** (``--policy expert``): the final snapshot.
* **the SOA** (``--policy soa --target T``): the earliest snapshot whose
  evaluated share lies in ``[T, T + 0.15]`` and whose share on fresh episodes
  does too (the band rule of :func:`uges_cli.agents.online.first_confirmed`).
  Choosing is done after training, so one training run serves any target and
  reference, and every choice is recorded in ``agent.json`` (``selections``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from uges_cli.agents.online import first_confirmed
from uges_cli.algos.cql_sac import policy_from_state
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.evaluation import EVAL_SEED, evaluate
from uges_cli.storage.atomic import atomic_write_json, to_json
from uges_cli.storage.checkpoints import torch_load
from uges_cli.storage.textfiles import check_fields, read_json_object

AGENT_FORMAT = "uges-sac-agent"
AGENT_VERSION = 1
SNAPSHOT_FORMAT = "uges-sac-snapshot"
AGENT_JSON = "agent.json"
#: Base seed of confirmation episodes (fresh: unrelated to EVAL_SEED's through SeedSequence).
CONFIRM_SEED = EVAL_SEED + 1
#: Width of the SOA's accepted band above the target, in share units (as the QR-DQN SOA's).
DEFAULT_TOLERANCE = 0.15
#: What ``agent.json`` must match for an agent to be reused (see ``SACAgent.mismatch``).
IDENTITY = ("env_id", "env_options", "seed", "agent_steps")


def plain(obj: Any) -> Any:
    """``obj`` as JSON stores it (tuples become lists, numpy scalars numbers)."""
    return json.loads(to_json(obj))



# --------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class Reference:
    """The two returns that normalise a return into a share, and what each one is.

    ``share(R) = (R - random_return) / (ref_return - random_return)``: 0 = the
    random policy, 1 = the reference (D4RL's normalised score / 100).
    """

    random_return: float
    random_means: str
    ref_return: float
    ref_means: str
    ref_given: bool

    def share(self, episode_return: float) -> float:
        return (float(episode_return) - self.random_return) / (self.ref_return - self.random_return)

    def describe(self) -> dict[str, Any]:
        return {
            "share": "(R - R_random) / (R_ref - R_random), as D4RL normalises scores (x 100)",
            "R_random": self.random_return,
            "R_random_means": self.random_means,
            "R_ref": self.ref_return,
            "R_ref_means": self.ref_means,
            "R_ref_given": self.ref_given,
        }

    def short(self) -> str:
        return f"R_random {self.random_return:.1f}, R_ref {self.ref_return:.1f} ({self.ref_means})"


def resolve_reference(random_rec: dict[str, Any], expert_rec: dict[str, Any] | None,
                      optimal: float | None) -> Reference:
    """The reference of a share: ``optimal`` when given, else the expert's confirmed return.

    Args:
        random_rec: ``agent.json``'s ``random`` record (``return_mean``, ``means``).
        expert_rec: its ``expert`` record (``confirm_return``, ``step``, ``confirm_episodes``); used
            when ``optimal`` is None.
        optimal: ``--optimal`` (a D4RL reference score, say), or None.

    Raises:
        UsageError: ``optimal`` is not above R_random.
        UgesError: the expert's return is not above R_random (it learned nothing).
    """
    r_random = float(random_rec["return_mean"])
    if optimal is not None:
        if not math.isfinite(optimal) or optimal <= r_random:
            raise UsageError(f"--optimal {optimal:g} must be above the random policy's mean return "
                             f"{r_random:.1f} (the share divides by R_ref - R_random)")
        return Reference(r_random, random_rec["means"], float(optimal), "given by the user (--optimal)", True)
    if expert_rec is None:
        raise UgesError("the agent records no expert return; give --optimal R_ref")
    r_ref = float(expert_rec["confirm_return"])
    if r_ref <= r_random:
        raise UgesError(f"the trained expert's mean return {r_ref:.1f} is not above the random policy's "
                        f"{r_random:.1f}: it learned nothing usable; train longer (a larger --agent-steps) or "
                        f"give --optimal R_ref")
    means = (f"mean return of the trained expert (the final SAC snapshot, step {int(expert_rec['step']):,}, "
             f"deterministic actions) over {int(expert_rec['confirm_episodes'])} fresh seeded episodes")
    return Reference(r_random, random_rec["means"], r_ref, means, False)


def select_soa(snapshots: Sequence[dict[str, Any]], reference: Reference, target: float, tolerance: float,
               confirm: Callable[[dict[str, Any]], float], where: str = "the agent") -> dict[str, Any]:
    """The SOA: the earliest snapshot whose share is in ``[target, target + tolerance]``, confirmed.

    Snapshots are tried in step order; one whose evaluated share (``return_mean``)
    is in the band is confirmed by ``confirm(snapshot)``, its mean return on fresh
    episodes, whose share must be in the band too; the first confirmed one is chosen.

    Returns:
        The selection record: ``role``, ``target``, ``tolerance``, ``band``,
        ``reference`` (described), ``chosen`` (step, file, eval and confirmed
        return and share) and ``tried`` (every confirmation made).

    Raises:
        UgesError: no snapshot is in the band, or none is confirmed; one line
            saying what was reached and what to change.
    """
    lo, hi = float(target), float(target) + float(tolerance)
    ordered = sorted(snapshots, key=lambda s: int(s["step"]))
    confirmed: dict[int, float] = {}  # step -> confirmed mean return

    def confirm_share(snap: dict[str, Any]) -> float:
        confirmed[int(snap["step"])] = c = float(confirm(snap))
        return reference.share(c)

    chosen, attempts = first_confirmed(ordered, lambda s: reference.share(s["return_mean"]), confirm_share, lo, hi)
    tried = [{"step": int(snap["step"]), "file": snap.get("file"), "eval_return": float(snap["return_mean"]),
              "eval_share": reference.share(snap["return_mean"]), "confirm_return": confirmed[int(snap["step"])],
              "confirm_share": cs, "accepted": ok} for snap, cs, ok in attempts]
    if chosen is None:
        raise UgesError(_no_soa_message(ordered, reference, lo, hi, tried, where))
    return {"role": "soa", "target": float(target), "tolerance": float(tolerance), "band": [lo, hi],
            "reference": reference.describe(), "chosen": tried[-1], "tried": tried}


def _no_soa_message(snapshots: Sequence[dict], reference: Reference, lo: float, hi: float, tried: list[dict],
                    where: str) -> str:
    head = f"no snapshot of {where} is in the band {lo:.2f}..{hi:.2f} of the reference ({reference.short()})"
    if not snapshots:
        return f"{head}: it has no snapshots"
    shares = [(int(s["step"]), reference.share(s["return_mean"])) for s in snapshots]
    best_step, best = max(shares, key=lambda x: x[1])
    if tried:
        got = ", ".join(f"step {t['step']:,}: {t['eval_share']:.2f} -> {t['confirm_share']:.2f}" for t in tried)
        return (f"{head}: the in-band snapshots were not confirmed on fresh episodes ({got}); change --target "
                f"(a band the agent passes more slowly) or --agent-steps")
    if best < lo:
        return (f"{head}: the best snapshot reached share {best:.2f} (step {best_step:,} of "
                f"{snapshots[-1]['step']:,}), below the band; train longer (a larger --agent-steps) or lower --target")
    first_step, first = shares[0]
    if first > hi:
        return (f"{head}: every snapshot is above the band (the first, step {first_step:,}, at {first:.2f}); "
                f"raise --target")
    below = [(s, v) for s, v in shares if v < lo]
    above = [(s, v) for s, v in shares if v > hi and s > below[-1][0]] if below else []
    jump = (f" from {below[-1][1]:.2f} (step {below[-1][0]:,}) to {above[0][1]:.2f} (step {above[0][0]:,})"
            if below and above else "")
    return (f"{head}: the shares jumped over the band{jump}; change --target, or --agent-steps (snapshots come every "
            f"agent_steps / 40 env steps)")


# --------------------------------------------------------------------------- acting


class SACActor:
    """A snapshot's policy, for evaluation and collection: state vectors in, env-unit actions out.

    Attributes:
        actor: the ``TanhGaussianActor``; scaler: its ``ActionScaler``.
        meta: facts about the snapshot (``step``, ``env_id``, ``obs_dim``, ``action_low``...).
    """

    def __init__(self, actor: torch.nn.Module, scaler: torch.nn.Module, meta: dict[str, Any]):
        self.actor = actor
        self.scaler = scaler
        self.meta = meta
        self.obs_dim = int(meta["obs_dim"])
        self.act_dim = int(meta["act_dim"])
        self.low = np.asarray(meta["action_low"], dtype=np.float32)
        self.high = np.asarray(meta["action_high"], dtype=np.float32)

    @torch.inference_mode()
    def deterministic(self, obs: np.ndarray) -> np.ndarray:
        """``tanh(mu)``: ``[k, D] -> [k, A]`` float32."""
        a = self.actor.deterministic(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        return np.clip(self.scaler.denormalize(a).numpy(), self.low, self.high)

    @torch.inference_mode()
    def stochastic(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Sampled actions ``tanh(mu + std * noise)`` with the caller's standard-normal ``noise [k, A]``.

        The noise comes from the caller so that each episode's draws depend only on
        its own seed (SAC's own ``sample`` draws from torch's global generator).
        """
        mu, log_std = self.actor.distribution(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        u = mu + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)
        return np.clip(self.scaler.denormalize(torch.tanh(u)).numpy(), self.low, self.high)


def space_facts(env: gym.Env, what: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(obs dim, action low, action high) of an env SAC can train on; UsageError otherwise."""
    a, o = env.action_space, env.observation_space
    if not isinstance(a, gym.spaces.Box) or len(a.shape) != 1:
        raise UsageError(f"SAC needs a continuous (1-D Box) action space; {what} has {a}")
    if not (np.all(np.isfinite(a.low)) and np.all(np.isfinite(a.high))):
        raise UsageError(f"SAC needs finite action bounds; {what} has {a}")
    if not isinstance(o, gym.spaces.Box) or len(o.shape) != 1:
        raise UsageError(f"SAC here takes state vectors (a 1-D Box observation); {what} has {o}")
    return int(o.shape[0]), np.asarray(a.low, dtype=np.float32), np.asarray(a.high, dtype=np.float32)


def env_id_of(env: gym.Env, fallback: str) -> str:
    return env.spec.id if env.spec is not None else fallback


# --------------------------------------------------------------------------- the trained agent


class SACAgent:
    """A finished training run: its ``agent.json`` and snapshot files.

    Attributes:
        meta: the parsed ``agent.json``.
        dir: the agent folder.
    """

    def __init__(self, meta: dict[str, Any], folder: Path):
        self.meta = meta
        self.dir = Path(folder)

    @property
    def json_path(self) -> Path:
        return self.dir / AGENT_JSON

    @property
    def snapshots(self) -> list[dict[str, Any]]:
        return list(self.meta["snapshots"])

    def snapshot(self, step: int) -> dict[str, Any]:
        for s in self.meta["snapshots"]:
            if int(s["step"]) == int(step):
                return s
        raise UgesError(f"{self.json_path} has no snapshot at step {step:,}")

    def actor(self, step: int) -> SACActor:
        """The policy of the snapshot at ``step`` (on the CPU)."""
        snap = self.snapshot(step)
        path = self.dir / snap["file"]
        state = torch_load(path, "SAC snapshot")
        try:
            actor, scaler = policy_from_state(state["policy"])
        except (KeyError, TypeError, RuntimeError) as exc:  # a snapshot of another shape or format
            raise UgesError(f"{path} is not a readable SAC snapshot ({str(exc).splitlines()[0][:200]})") from None
        m = self.meta
        return SACActor(actor, scaler, {"step": int(step), "env_id": m["env_id"], "obs_dim": m["obs_dim"],
                                        "act_dim": m["act_dim"], "action_low": m["action_low"],
                                        "action_high": m["action_high"]})

    def evaluate(self, step: int, episodes: int, seed: int) -> float:
        """Mean return of snapshot ``step``'s deterministic policy over ``episodes`` seeded episodes."""
        actor = self.actor(step)
        m = self.meta
        return float(evaluate(actor.deterministic, m["env_id"], m.get("env_options", {}), episodes,
                              seed=seed).return_mean)

    def mismatch(self, identity: dict[str, Any]) -> list[str]:
        """How this agent's env, env options, seed and budget differ from ``identity`` (empty: it matches)."""
        out = []
        for key in IDENTITY:
            there, now = self.meta.get(key), plain(identity.get(key))
            if there != now:
                flag = {"agent_steps": "--agent-steps", "seed": "--seed"}.get(key, key)
                out.append(f"{flag} {there} there, {now} now")
        return out

    def check_env(self, env: gym.Env, what: str = "this env") -> None:
        """Raise a one-line UgesError when ``env`` is not the env (spaces included) the agent was trained on."""
        m = self.meta
        env_id = env_id_of(env, "?")
        if env_id != m["env_id"]:
            raise UgesError(f"the SAC agent in {self.dir} was trained on {m['env_id']}, not on {env_id}; train one "
                            f"for {env_id} (drop --agent) or collect in {m['env_id']}")
        obs_dim, low, high = space_facts(env, what)
        same_bounds = np.allclose(low, m["action_low"]) and np.allclose(high, m["action_high"])
        if obs_dim != int(m["obs_dim"]) or not same_bounds:
            raise UgesError(f"the SAC agent in {self.dir} was trained with {m['obs_dim']}-D observations and "
                            f"actions in [{m['action_low']}, {m['action_high']}]; {what} differs")

    @property
    def expert_step(self) -> int:
        return int(self.meta["expert"]["step"])

    def reference(self, optimal: float | None = None) -> Reference:
        """The reference for shares: ``optimal`` when given, else the expert's confirmed return."""
        return resolve_reference(self.meta["random"], self.meta.get("expert"), optimal)

    def expert_selection(self, reference: Reference) -> dict[str, Any]:
        """The expert (the final snapshot) as a selection record, its share under ``reference``."""
        e = self.meta["expert"]
        rec = {"step": int(e["step"]), "file": e["file"], "eval_return": float(e["eval_return"]),
               "eval_share": reference.share(e["eval_return"]), "confirm_return": float(e["confirm_return"]),
               "confirm_share": reference.share(e["confirm_return"]), "accepted": True}
        return {"role": "expert", "reference": reference.describe(), "chosen": rec, "tried": []}

    def choose_soa(self, target: float, tolerance: float = DEFAULT_TOLERANCE,
                   reference: Reference | None = None) -> dict[str, Any]:
        """:func:`select_soa` over this agent's snapshots, confirming on ``confirm_episodes`` fresh episodes."""
        reference = reference or self.reference()
        n = int(self.meta["training_config"]["confirm_episodes"])
        expert = self.meta.get("expert", {})

        def confirm(snap: dict) -> float:
            if int(snap["step"]) == int(expert.get("step", -1)) and "confirm_return" in expert:
                return float(expert["confirm_return"])  # measured on the same fresh episodes already
            return self.evaluate(int(snap["step"]), n, CONFIRM_SEED)

        sel = select_soa(self.snapshots, reference, target, tolerance, confirm, where=f"the SAC agent in {self.dir}")
        sel["confirm_episodes"] = n
        return sel

    def record_selection(self, selection: dict[str, Any]) -> None:
        """Store ``selection`` in ``agent.json`` (replacing one for the same role, target and reference)."""
        def key(s: dict) -> tuple:
            ref = s.get("reference", {})
            return (s.get("role"), s.get("target"), s.get("tolerance"), ref.get("R_ref"), ref.get("R_ref_given"))

        sels = [s for s in self.meta.get("selections", []) if key(s) != key(selection)]
        sels.append(plain(selection))
        self.meta["selections"] = sels
        atomic_write_json(self.json_path, self.meta)


def load_sac_agent(path: Path | str) -> SACAgent:
    """Load a SAC agent: its folder, or its ``agent.json``.

    Raises:
        UgesError: no such agent, not a uges SAC agent, or unreadable.
    """
    p = Path(path)
    folder = p.parent if p.name == AGENT_JSON else p
    file = folder / AGENT_JSON
    if not file.is_file():
        raise UgesError(f"no SAC agent at {path} (expected an agent folder holding {AGENT_JSON}, made by "
                        f"`uges collect --policy expert|soa` on a MuJoCo env)")
    meta = read_json_object(file, "SAC agent file")
    check_fields(meta, file, "SAC agent file", version=int, env_id=str, env_options=dict, seed=int, agent_steps=int,
                 obs_dim=int, act_dim=int, action_low=list, action_high=list, snapshots=list, expert=dict,
                 random=dict, training_config=dict, selections=list)
    for i, snap in enumerate(meta.get("snapshots") or []):
        if not isinstance(snap, dict):
            raise UgesError(f"SAC agent file {file}: snapshot {i + 1} is not a JSON object (the file is damaged)")
        check_fields(snap, file, f"SAC agent file (snapshot {i + 1})", step=int, file=str)
    if meta.get("format") != AGENT_FORMAT:
        raise UgesError(f"{file} is not a uges SAC agent file")
    if int(meta.get("version", 0)) > AGENT_VERSION:
        raise UgesError(f"{file} is SAC agent format {meta.get('version')}; this uges reads up to {AGENT_VERSION}")
    return SACAgent(meta, folder)
