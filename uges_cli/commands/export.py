"""``uges export``: a trained policy as one self-contained file, for a robot or another runtime.

What is exported is what ``uges eval`` acts with, and nothing else:

* discrete actions (discrete CQL on QR-DQN critics): the greedy policy, the
  argmax over actions of the ensemble's mean Q (mean over quantiles, then over
  the M critics); input ``obs [B, *obs_shape]``, output ``int64 [B]``;
* continuous actions (CQL-SAC): the deterministic actor ``tanh(mu(s))`` mapped
  back to the env's action bounds; input ``float32 [B, D]``, output ``float32 [B, A]``.

The observation preprocessing the learner applies at act time is inside the
graph, so the file takes observations exactly as the env returns them: uint8
images ``[B, C, H, W]`` are scaled by 1/255 inside, states are cast to float32.
The batch size is free.

Formats:

* ``torchscript``: ``torch.jit.load(path)(obs)``, no uges needed; the policy's
  facts (env, spaces, step, source checkpoint) ride along as the extra file
  ``uges.json`` (``torch.jit.load(path, _extra_files={"uges.json": ""})``);
* ``onnx``: input ``obs``, output ``action``, batch axis dynamic, the same facts
  as the model's ``metadata_props``; needs the ``[onnx]`` extra
  (``pip install 'uges[onnx]'``: ``onnx`` and ``onnxscript``, for torch's exporter).

The file is written under a temporary name and renamed when complete; an existing
file is replaced only with ``force``.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import sys
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uges_cli.config.export import FORMATS
from uges_cli.errors import UgesError, UsageError
from uges_cli.storage.atomic import atomic_save, refuse_existing


class GreedyQPolicy(nn.Module):
    """argmax_a of the ensemble-mean Q: ``obs [B, *obs_shape] -> int64 [B]`` (as ``DiscreteCQLLearner.act``)."""

    def __init__(self, critic: nn.Module):
        super().__init__()
        self.critic = critic

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # The critic casts (states) or scales by 1/255 (uint8 images) itself.
        return self.critic.q_values(obs).mean(dim=0).argmax(dim=-1)


class DeterministicActorPolicy(nn.Module):
    """``tanh(mu(s))`` in env action units: ``float32 [B, D] -> [B, A]`` (as ``CQLSACLearner.act``)."""

    def __init__(self, actor: nn.Module, scaler: nn.Module):
        super().__init__()
        self.actor = actor
        self.scaler = scaler

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.scaler.denormalize(self.actor.deterministic(obs.float()))


@dataclass
class LoadedPolicy:
    """A checkpoint's learner, rebuilt, and what the exported file records about it."""

    learner: Any
    algo: str
    step: int
    env_id: str
    env_options: dict[str, Any]
    observation_space: Any
    action_space: Any
    checkpoint: Path

    def module(self) -> nn.Module:
        """The acting network as an ``nn.Module`` in eval mode on the CPU (a copy)."""
        learner = self.learner
        if self.algo == "discrete-cql":
            critic = copy.deepcopy(learner.critic).cpu()
            # "auto" picks a matmul layout by batch size in Python; a traced graph
            # must not bake in one batch size's choice. Every layout gives the same numbers.
            critic.impl = "batched"
            policy: nn.Module = GreedyQPolicy(critic)
        else:
            policy = DeterministicActorPolicy(copy.deepcopy(learner.actor).cpu(), copy.deepcopy(learner.scaler).cpu())
        return policy.eval().requires_grad_(False)

    def facts(self) -> dict[str, Any]:
        """What the exported file says about itself (JSON-able)."""
        obs, act = self.observation_space, self.action_space
        action = ({"type": "discrete", "n": int(act.n)} if self.algo == "discrete-cql" else
                  {"type": "box", "shape": list(act.shape), "low": np.asarray(act.low).tolist(),
                   "high": np.asarray(act.high).tolist()})
        return {
            "format": 1,
            "policy": "greedy ensemble-mean Q" if self.algo == "discrete-cql" else "deterministic actor tanh(mu)",
            "algo": self.algo,
            "step": self.step,
            "env_id": self.env_id,
            "env_options": self.env_options,
            "observation": {"shape": list(obs.shape), "dtype": str(np.dtype(obs.dtype))},
            "action": action,
            "checkpoint": str(self.checkpoint),
        }

    def example_obs(self, batch: int = 2) -> torch.Tensor:
        """Zeros of the observation's shape and dtype, for tracing."""
        return torch.as_tensor(np.zeros((batch, *self.observation_space.shape), dtype=self.observation_space.dtype))


def find_checkpoint(target: Path, step: int | None = None) -> Path:
    """The checkpoint file ``target`` names: a training run's ``last.pt`` (or its step ``step``), or a ``.pt``.

    Raises:
        UgesError: nothing to export there, or no checkpoint at that step.
        UsageError: ``step`` given with a checkpoint file.
    """
    target = Path(target)
    if target.is_file():
        if step is not None:
            raise UsageError("--checkpoint picks a step of a training run; the target is already a checkpoint file")
        return target
    if not target.is_dir():
        raise UgesError(f"no training run or checkpoint at {target}")
    if step is None:
        last = target / "last.pt"
        if not last.is_file():
            raise UgesError(f"{target} is not a training run (no last.pt)")
        return last
    if step < 0:
        raise UsageError(f"--checkpoint must be a step number >= 0, got {step}")
    path = target / "checkpoints" / f"{step:07d}.pt"
    if not path.is_file():
        steps = sorted(int(p.stem) for p in (target / "checkpoints").glob("*.pt") if p.stem.isdigit())
        have = ", ".join(str(s) for s in steps) or "none"
        raise UgesError(f"{target} has no checkpoint at step {step} (steps: {have})")
    return path


def load_policy_module(path: Path) -> LoadedPolicy:
    """Rebuild the learner of a ``uges train`` checkpoint on the CPU, as ``uges eval`` does.

    Raises:
        UgesError: unreadable checkpoint, one without an env, or one that does not fit its env.
    """
    from uges_cli.algos.factory import algo_for, make_learner
    from uges_cli.config.saved_runs import checkpoint_config
    from uges_cli.config.train import TrainConfig
    from uges_cli.envs.make import make_env
    from uges_cli.storage.checkpoints import load_checkpoint

    state = load_checkpoint(path, required=("config", "learner", "step"), hint="", what="checkpoint")
    saved = checkpoint_config(state, path)
    env_id, env_options = saved.get("env_id"), dict(saved.get("env_options") or {})
    if not env_id:
        raise UgesError(f"{path}: its config records no env_id")
    known = {f.name for f in fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in saved.items() if k in known})
    cfg.device = "cpu"
    env = make_env(env_id, **env_options)
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    cfg.algo = saved.get("algo") or "discrete-cql"  # checkpoints from before continuous control
    if cfg.algo == "bc":
        raise UgesError(f"{path} is a behaviour-cloning checkpoint; export writes CQL critics and actors only")
    if cfg.algo != algo_for(act_space):
        raise UgesError(f"{path} is a {cfg.algo} checkpoint, which cannot act in {env_id} ({act_space} actions)")
    # The exported graph computes in float32: bfloat16 convolutions are a training speed-up
    # on some CPUs, and ONNX runtimes do not all run them.
    cfg.precision = "fp32"
    learner = make_learner(cfg, tuple(obs_space.shape), act_space)
    try:
        learner.load_state_dict(state["learner"])
    except (RuntimeError, KeyError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise UgesError(f"{path} does not fit {env_id} with observations {obs_space.shape} ({first})") from None
    return LoadedPolicy(learner, cfg.algo, int(state["step"]), env_id, env_options, obs_space, act_space, Path(path))


def default_output(train_dir: Path, fmt: str, step: int | None) -> Path:
    """``RUN/train/NAME/policy.pt`` (or ``.onnx``); ``policy-STEP.*`` for ``--checkpoint STEP``."""
    stem = "policy" if step is None else f"policy-{step}"
    return train_dir / f"{stem}{FORMATS[fmt]}"


def _save_torchscript(policy: nn.Module, example: torch.Tensor, facts: dict[str, Any], dest: Path) -> None:
    # torch 2.13 marks TorchScript deprecated in favour of torch.export; it is still what
    # d3rlpy exports and what C++ (libtorch) and most robot stacks load, so it stays.
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(policy, (example,), check_trace=False)
    extra = {"uges.json": json.dumps(facts, indent=2)}

    def write(tmp: str) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.save(traced, tmp, _extra_files=extra)

    atomic_save(dest, write, what="exported policy")


def _save_onnx(policy: nn.Module, example: torch.Tensor, facts: dict[str, Any], dest: Path) -> None:
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch's exporter needs it)
    except ImportError:
        raise UgesError("--format onnx needs the onnx and onnxscript packages: pip install 'uges[onnx]'") from None

    def write(tmp: str) -> None:
        batch = torch.export.Dim("batch", min=1)
        # The exporter reports progress on stdout and logs warnings about packages it
        # does not need (torchvision); stdout is for the path of what was made.
        quiet = logging.getLogger("torch.onnx")
        level = quiet.level
        quiet.setLevel(logging.ERROR)
        try:
            with contextlib.redirect_stdout(sys.stderr), torch.no_grad():
                program = torch.onnx.export(policy, (example,), input_names=["obs"], output_names=["action"],
                                            dynamic_shapes=({0: batch},), dynamo=True, verbose=False,
                                            external_data=False)
        finally:
            quiet.setLevel(level)
        model = program.model_proto
        for key, value in {"uges": json.dumps(facts), "uges.policy": facts["policy"],
                           "uges.env_id": facts["env_id"]}.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save_model(model, tmp)

    atomic_save(dest, write, what="exported policy")


def export_policy(target: Path, fmt: str, out: Path | None = None, step: int | None = None,
                  force: bool = False) -> Path:
    """Export the policy of a training run (or checkpoint file) ``target`` as ``fmt``; returns the file.

    Raises:
        UsageError: an unknown format, or ``step`` with a checkpoint file.
        UgesError: nothing to export, an unreadable checkpoint, an existing output
            (without ``force``), or a missing extra.
    """
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    ckpt = find_checkpoint(Path(target), step)
    train_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    dest = Path(out) if out is not None else default_output(train_dir, fmt, step)
    if dest.is_dir():
        raise UsageError(f"--out {dest} is a folder; give a file name")
    refuse_existing(dest, force, "exported policy")
    if not dest.parent.is_dir():
        raise UgesError(f"folder {dest.parent} does not exist")
    loaded = load_policy_module(ckpt)
    policy, example, facts = loaded.module(), loaded.example_obs(), loaded.facts()
    (_save_torchscript if fmt == "torchscript" else _save_onnx)(policy, example, facts, dest)
    return dest


__all__ = ["FORMATS", "GreedyQPolicy", "DeterministicActorPolicy", "LoadedPolicy", "export_policy",
           "find_checkpoint", "load_policy_module", "default_output"]
