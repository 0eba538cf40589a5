"""A trained sub-optimal agent (SOA): its file ``agent.pt``, loading it, acting with it.

``agent.pt`` holds the accepted QR-DQN learner's weights, its config and the facts
of its training (env, observation mode, measured success, target, band, optimal);
:func:`uges_cli.agents.qrdqn_online.train_soa` writes it and every file loads with
``torch.load(weights_only=True)``. It holds nothing that depends on the clock, so
the same seed gives the same bytes (the sha256 a dataset records of its agent is
reproducible); the training's wall time is in the sidecar ``config.json``
(:data:`TIMING_FACTS`), and :func:`load_agent` reads it from there (an ``agent.pt``
that holds timings itself still loads, the sidecar's values taking precedence).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.errors import UgesError
from uges_cli.storage.checkpoints import torch_load
from uges_cli.storage.textfiles import check_fields, read_json_object

AGENT_FORMAT = "uges-soa-agent"
AGENT_VERSION = 1
AGENT_FILE = "agent.pt"
#: The agent's JSON sidecar, next to ``agent.pt`` (written by ``train_soa``).
CONFIG_FILE = "config.json"
#: Facts measured by the clock: written to ``config.json``, never to ``agent.pt`` (its bytes stay reproducible).
TIMING_FACTS = ("train_seconds",)


def describe_env(env_id: str, env_options: dict[str, Any]) -> str:
    opts = ", ".join(f"{k}={v}" for k, v in sorted(env_options.items()))
    return f"{env_id} ({opts})" if opts else env_id


def env_facts(env: gym.Env) -> tuple[str | None, str | None, tuple[int, ...], str]:
    """(env id, observation mode or None, obs shape, obs dtype) of a made env."""
    spec = env.spec
    obs_mode = getattr(env.unwrapped, "obs_mode", None)
    space = env.observation_space
    return (spec.id if spec is not None else None, obs_mode, tuple(int(d) for d in space.shape),
            str(np.dtype(space.dtype)))


class SOAAgent:
    """A trained SOA: its learner and what it was trained for.

    Attributes:
        learner: the ``DiscreteCQLLearner`` (alpha = 0).
        meta: the agent file's facts (``env_id``, ``env_options``, ``obs_mode``,
            ``obs_shape``, ``measured_success``, ``target``, ``optimal``...).
        path: the agent file.
    """

    def __init__(self, learner: DiscreteCQLLearner, meta: dict[str, Any], path: Path | None = None):
        self.learner = learner
        self.meta = meta
        self.path = path
        self.n_actions = int(meta["n_actions"])
        self.rollout_epsilon = float(meta.get("rollout_epsilon", 0.0))

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, epsilon: float = 0.0,
                  rng: np.random.Generator | None = None) -> np.ndarray:
        """Greedy (or epsilon-greedy) actions: ``[k, *obs_shape] -> int64 [k]``."""
        actions = self.learner.act(torch.as_tensor(np.asarray(obs))).cpu().numpy()
        if epsilon > 0:
            rng = rng or np.random.default_rng()
            explore = rng.random(len(actions)) < epsilon
            if explore.any():
                actions[explore] = rng.integers(0, self.n_actions, size=int(explore.sum()))
        return actions

    def folded_greedy(self, probes: int = 512) -> Callable[[np.ndarray], np.ndarray] | None:
        """For state vectors: the greedy policy with the quantile mean folded into the last layer.

        ``Q = mean_n z_n`` and ``z = h W + b`` is linear, so ``Q = h mean_n(W) + mean_n(b)``:
        the head shrinks from ``A x N`` outputs to ``A`` (4 x 200 -> 4 for Monolith),
        most of the network's work. Returns ``obs [k, D] -> int64 [k]``, or None for
        images or a network of another shape. It is checked against
        ``learner.act`` on ``probes`` random states at build time (None if any
        argmax differs: the two sum in different orders, so they agree to float
        rounding only).
        """
        critic = self.learner.critic
        mlp = getattr(critic, "mlp", None)
        if getattr(critic, "encoder", True) is not None or mlp is None or len(self.meta.get("obs_shape", [])) != 1:
            return None
        try:
            m, a, n = int(critic.n_members), int(critic.n_actions), int(critic.n_quantiles)
            ws = [layer.weight.detach().clone() for layer in mlp.layers]  # [M, in, out]
            bs = [layer.bias.detach().clone() for layer in mlp.layers]  # [M, 1, out]
            ws[-1] = ws[-1].reshape(m, ws[-1].shape[1], a, n).mean(-1)  # [M, in, A]
            bs[-1] = bs[-1].reshape(m, 1, a, n).mean(-1)  # [M, 1, A]
        except (AttributeError, RuntimeError, TypeError):
            return None
        last = len(ws) - 1
        if m == 1:  # plain 2-D matmuls
            w2, b2 = [w[0] for w in ws], [b[0, 0] for b in bs]

            def act(obs: np.ndarray) -> np.ndarray:
                h = torch.from_numpy(np.asarray(obs, dtype=np.float32))
                for i in range(last + 1):
                    h = torch.addmm(b2[i], h, w2[i])
                    if i < last:
                        h = torch.relu_(h)
                return h.argmax(-1).numpy()
        else:
            def act(obs: np.ndarray) -> np.ndarray:
                h = torch.from_numpy(np.asarray(obs, dtype=np.float32))
                h = h.expand(m, *h.shape)
                for i in range(last + 1):
                    h = torch.baddbmm(bs[i], h, ws[i])
                    if i < last:
                        h = torch.relu_(h)
                return h.mean(0).argmax(-1).numpy()

        rng = np.random.default_rng(0)
        probe = rng.uniform(-2.0, 2.0, size=(probes, *self.meta["obs_shape"])).astype(np.float32)
        with torch.inference_mode():
            same = np.array_equal(act(probe), self.learner.act(torch.from_numpy(probe)).cpu().numpy())
        return act if same else None

    def check_env(self, env: gym.Env, what: str = "this env") -> None:
        """Raise a one-line UgesError when ``env`` is not the env (and observation mode) it was trained on."""
        env_id, obs_mode, obs_shape, obs_dtype = env_facts(env)
        m = self.meta
        trained = describe_env(m["env_id"], m.get("env_options", {}))
        where = f"the agent {self.path}" if self.path else "the agent"
        if env_id != m["env_id"]:
            raise UgesError(f"{where} was trained on {trained}, not on {env_id}; train one for {env_id} "
                            f"(drop --agent) or collect in {m['env_id']}")
        if obs_mode != m.get("obs_mode"):
            raise UgesError(f"{where} was trained on {trained} with obs={m.get('obs_mode')}, but {what} has "
                            f"obs={obs_mode}; pass --obs {m.get('obs_mode')} or train an agent for obs={obs_mode}")
        if list(obs_shape) != list(m["obs_shape"]) or obs_dtype != m["obs_dtype"]:
            raise UgesError(f"{where} was trained on {trained} with observations {tuple(m['obs_shape'])} "
                            f"{m['obs_dtype']}, but {what} gives {obs_shape} {obs_dtype} "
                            f"(a different --image-size?)")
        n = getattr(env.action_space, "n", None)
        if n is None or int(n) != self.n_actions:
            raise UgesError(f"{where} has {self.n_actions} actions, {what} has {env.action_space}")


def agent_file(path: Path | str) -> Path:
    """``path`` itself, or ``path/agent.pt`` when it is a folder."""
    p = Path(path)
    return p / AGENT_FILE if p.is_dir() else p


def load_agent(path: Path | str, device: str = "cpu") -> SOAAgent:
    """Load an agent file (or the agent folder holding ``agent.pt``).

    Raises:
        UgesError: no such file, not a uges SOA agent, or unreadable.
    """
    p = agent_file(path)
    if not p.is_file():
        raise UgesError(f"no agent at {path} (expected an agent.pt file or a folder holding one)")
    state = torch_load(p, "agent file", device)
    if not isinstance(state, dict) or state.get("format") != AGENT_FORMAT:
        raise UgesError(f"{p} is not a uges SOA agent file (made by `uges collect --policy soa`)")
    check_fields(state, p, "agent file", version=int, learner_config=dict, obs_shape=(list, tuple), n_actions=int,
                 learner=dict, obs_dtype=str, env_id=str)
    missing = [k for k in ("learner_config", "obs_shape", "n_actions", "learner") if k not in state]
    if missing or not all(isinstance(n, int) and n > 0 for n in state["obs_shape"]):
        what = f"has no {', '.join(missing)}" if missing else f"has obs_shape {state['obs_shape']!r}"
        raise UgesError(f"agent file {p} {what} (the file is damaged, or not made by this uges)")
    if state.get("version", 0) > AGENT_VERSION:
        raise UgesError(f"{p} is agent format {state.get('version')}; this uges reads up to {AGENT_VERSION}")
    meta = {**{k: v for k, v in state.items() if k != "learner"}, **_timing_facts(p.parent / CONFIG_FILE)}
    try:
        lcfg = DiscreteCQLConfig(**{**state["learner_config"], "device": device})
        learner = DiscreteCQLLearner(tuple(state["obs_shape"]), int(state["n_actions"]), lcfg)
    except (TypeError, ValueError) as exc:
        raise UgesError(f"agent file {p}: its learner config does not fit this uges ({str(exc)[:200]}; "
                        f"the file is damaged, or not made by this uges)") from None
    try:
        learner.load_state_dict(state["learner"])
    except (KeyError, RuntimeError) as exc:
        raise UgesError(f"{p}: the networks do not match its own config ({str(exc).splitlines()[0][:200]})") from None
    learner.critic.eval()
    return SOAAgent(learner, meta, p)



def _timing_facts(sidecar: Path) -> dict[str, Any]:
    """The :data:`TIMING_FACTS` recorded in the agent's ``config.json`` (none if it is missing).

    A copied ``agent.pt`` without its sidecar still loads; it just has no timings. A
    sidecar that is there but damaged is a one-line error naming it.
    """
    if not sidecar.exists():
        return {}
    config = read_json_object(sidecar, "agent config")  # present but damaged: one line naming it
    return {k: config[k] for k in TIMING_FACTS if k in config}
