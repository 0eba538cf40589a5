"""A dataset loaded once into contiguous tensors; a batch is one indexing operation.

Observations are kept as the dataset stores them (uint8 images stay uint8, four
times smaller than float; encoders scale them) and, as in
:mod:`uges_cli.data.transitions`, once per episode row: ``next_obs`` is the row
after ``obs``.

Each transition belongs to D_SOA or D_H by its episode's ``role`` (written by
``uges mix``); datasets made elsewhere fall back to the ``source`` label
(``soa`` -> D_SOA; ``human``, ``scripted``, ``expert`` -> D_H).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uges_cli.data.minari_read import open_dataset
from uges_cli.data.transitions import Transitions, flatten, read_flat_of
from uges_cli.data.validate import check_all, check_transitions

EXPERT_SOURCES = ("human", "scripted", "expert")
SOA_SOURCES = ("soa",)


@dataclass
class RoleInfo:
    """How transitions were split into D_SOA and D_H, for messages and logs."""

    soa: np.ndarray
    expert: np.ndarray
    unassigned: int
    how: str


def split_roles(roles: list[str | None], sources: list[str], episode_of: np.ndarray) -> RoleInfo:
    """Indices of D_SOA and D_H transitions from per-episode roles or source labels."""
    per_episode = []
    used_roles = any(r is not None for r in roles)
    for role, source in zip(roles, sources):
        if used_roles:
            per_episode.append(role if role in ("soa", "expert") else None)
        elif source in SOA_SOURCES:
            per_episode.append("soa")
        elif source in EXPERT_SOURCES:
            per_episode.append("expert")
        else:
            per_episode.append(None)
    ep_role = np.array([{"soa": 0, "expert": 1}.get(r, -1) for r in per_episode], dtype=np.int8)
    t_role = ep_role[episode_of]
    return RoleInfo(
        soa=np.flatnonzero(t_role == 0),
        expert=np.flatnonzero(t_role == 1),
        unassigned=int((t_role == -1).sum()),
        how="episode role (from uges mix)" if used_roles else "episode source label",
    )


class ReplayData:
    """Transitions as tensors on ``device``, sampled by index arrays.

    Attributes:
        observations: ``[rows, *obs_shape]`` all episode observations, dataset dtype.
        obs_index: ``[N]`` int64 row of each transition's observation.
        actions: ``[N]`` int64 (discrete) or ``[N, act_dim]`` float32.
        rewards, terminated: ``[N]`` float32.
        roles: the D_SOA / D_H split.
    """

    def __init__(self, transitions: Transitions, roles: RoleInfo, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.n = len(transitions)
        self.observations = torch.as_tensor(transitions.observations, device=self.device)
        if self.observations.dtype == torch.float64:
            self.observations = self.observations.float()
        self.obs_index = torch.as_tensor(transitions.obs_index, device=self.device)
        acts = torch.as_tensor(transitions.actions, device=self.device)
        self.actions = acts.long() if not torch.is_floating_point(acts) else acts.float()
        self.rewards = torch.as_tensor(transitions.rewards, device=self.device).float()
        self.terminated = torch.as_tensor(transitions.terminated, device=self.device).float()
        self.roles = roles
        self.transitions = transitions

    @classmethod
    def from_dataset(cls, path: Path, device: str | torch.device = "cpu") -> "ReplayData":
        """Read the dataset at ``path`` once and keep it as tensors."""
        reader = open_dataset(path)
        where = f"dataset {Path(path).name}"
        try:
            flat = read_flat_of(reader)  # one pass over the file, straight into the final arrays
        except (OSError, KeyError, TypeError, ValueError):
            flat = None  # an unusual or damaged file: the Minari path below reads it or says what is wrong
        if flat is None:  # what the fast path does not read: through Minari, episode by episode
            default_source = str(reader.metadata.get("algorithm_name", "unknown"))
            metas = reader.episode_metadata()
            episodes = list(reader.iter_episodes())
            # At the door of training: counts, spaces, NaN/inf, and a dataset with no episodes.
            check_all(episodes, reader.observation_space, reader.action_space, where)
            t = flatten(episodes)
            sources = [str(m.get("source", default_source)) for m in metas]
            ep_roles = [m.get("role") for m in metas]
        else:
            t, sources, ep_roles = flat.transitions, flat.sources, flat.roles
            check_transitions(t, flat.lengths, reader.observation_space, reader.action_space, where)
        roles = split_roles(ep_roles, sources, t.episode)
        out = cls(t, roles, device)
        out.reader = reader
        return out

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """The transitions at ``idx`` as a dict of tensors (obs, actions, rewards, next_obs, terminated)."""
        i = torch.as_tensor(idx, device=self.device)
        rows = self.obs_index[i]
        return {
            "obs": self.observations[rows],
            "actions": self.actions[i],
            "rewards": self.rewards[i],
            "next_obs": self.observations[rows + 1],
            "terminated": self.terminated[i],
        }
