"""Behaviour cloning: the reference every offline learner is checked against.

An offline RL learner that does worse than imitating its own data has failed a
sanity check before any claim about samplers (Fu et al. 2020, D4RL; Kumar et al.
2022, "When should we prefer offline RL over behavioral cloning?"). This is the
plain form, as in d3rlpy's ``BC`` and ``DiscreteBC``:

- discrete actions: an MLP ``state -> logits``, cross-entropy on the data's
  actions, greedy (argmax) actions;
- continuous actions: an MLP ``state -> tanh(mean)`` in normalised action units,
  mean squared error on the data's (normalised) actions, the mean as the action.

Which data it imitates is the sampler's choice, as for any learner:
``--sampler naive`` clones the whole mix, ``soa-only`` the agent's data,
``expert-only`` the human data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from uges_cli.nets.continuous import ActionScaler
from uges_cli.nets.ensemble import VectorizedMLP

__all__ = ["BCConfig", "BehaviourCloning"]


@dataclass
class BCConfig:
    """Options of :class:`BehaviourCloning`. Defaults: d3rlpy's BC (Adam, lr 1e-3)."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP widths."""
    lr: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of the initialisation."""
    device: str = "cpu"
    """Torch device."""


class BehaviourCloning:
    """Behaviour cloning for a ``Discrete`` (``n_actions``) or a 1-D ``Box`` (``low``/``high``) action space.

    Args:
        obs_dim: D, the length of a state vector.
        n_actions: A for discrete actions, else None.
        low, high: the Box bounds for continuous actions, else None.
        config: options.
    """

    def __init__(self, obs_dim: int, n_actions: int | None = None, low: Sequence[float] | None = None,
                 high: Sequence[float] | None = None, config: BCConfig | None = None):
        if (n_actions is None) == (low is None):
            raise ValueError("give n_actions (discrete) or low and high (continuous)")
        self.config = config = config or BCConfig()
        self.device = torch.device(config.device)
        self.discrete = n_actions is not None
        out = int(n_actions) if self.discrete else len(np.asarray(low))
        gen = torch.Generator().manual_seed(config.seed)
        self.policy = VectorizedMLP(1, int(obs_dim), config.hidden_sizes, out, generator=gen).to(self.device)
        self.scaler = None if self.discrete else ActionScaler(low, high).to(self.device)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.lr,
                                          fused=self.device.type in ("cpu", "cuda"))
        self.num_updates = 0

    def _out(self, obs: Tensor) -> Tensor:
        """``[B, D] -> [B, out]``: logits, or the tanh mean in normalised units."""
        y = self.policy(obs.to(self.device).float())[0]
        return y if self.discrete else torch.tanh(y)

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One gradient step on ``obs`` and ``actions``; returns ``loss``, the training fit
        (``accuracy`` of the greedy action, or ``mse``) and ``sigma`` 0.0 (one network: no spread)."""
        obs, actions = batch["obs"], batch["actions"].to(self.device)
        out = self._out(obs)
        if self.discrete:
            loss = torch.nn.functional.cross_entropy(out, actions.long())
            fit_name, fit = "accuracy", (out.detach().argmax(-1) == actions.long()).float().mean()
        else:
            loss = torch.nn.functional.mse_loss(out, self.scaler.normalize(actions.float()))
            fit_name, fit = "mse", loss.detach()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.num_updates += 1
        loss_v, fit_v = torch.stack([loss.detach(), fit]).tolist()
        return {"loss": loss_v, fit_name: fit_v, "sigma": 0.0}

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        """``[B, D] ->`` int64 ``[B]`` (discrete) or ``[B, A]`` env actions (continuous)."""
        out = self._out(obs)
        return out.argmax(-1) if self.discrete else self.scaler.denormalize(out)

    def state_dict(self) -> dict:
        """Policy, optimizer and update count (loads with ``torch.load(weights_only=True)``)."""
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "num_updates": int(self.num_updates)}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
