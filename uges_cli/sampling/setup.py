"""Build a training run's sampler from its config: the one call the trainer makes.

Resolves what a sampler needs beyond its pools: UGES's rule and budget, a
``ratio`` share or the expert-batch count of ``shuffled`` and ``schedule``
matched to the UGES run of the same dataset and seed (read from that run's
decisions log), the episodes' success for ``failures-removed``, the return
weights of ``return-weighted``, and ``uncertainty-weighted``'s temperature, floor and refresh period. Torch-free, like the rest of :mod:`uges_cli.sampling`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from uges_cli.errors import UgesError, UsageError
from uges_cli.sampling import (
    EXPERT_BATCH_CONTROLS,
    Sampler,
    Threshold,
    make_sampler,
    parse_expert_ratio,
    return_weights,
)
from uges_cli.sampling.decisions import FILENAME, matched_expert_batches, matched_share


def threshold_of(cfg: Any) -> Threshold:
    """UGES's rule from a train config (options a config lacks take their defaults)."""
    return Threshold.parse(cfg.threshold, cfg.threshold_scale, quantile=getattr(cfg, "uges_quantile", 0.8),
                           window=getattr(cfg, "uges_window", 500), budget=getattr(cfg, "expert_budget", None),
                           calibration_steps=getattr(cfg, "calibration_steps", 200))


def _matched_log(target: str, run_dir_of: Callable[[str], Path], name: str) -> Path:
    path = Path(run_dir_of(target)) / FILENAME
    if not path.exists():
        raise UgesError(f"{name} is matched to the {target} run of the same dataset and seed, but {path} does not "
                        f"exist yet: train that run first (uges run orders them)")
    return path


def matched_target(cfg: Any) -> str | None:
    """The sampler whose run of the same dataset and seed ``cfg``'s sampler is matched to, if any."""
    if cfg.sampler == "ratio":
        ratio = parse_expert_ratio(cfg.expert_ratio)
        return ratio if isinstance(ratio, str) else None
    if cfg.sampler in EXPERT_BATCH_CONTROLS:
        return getattr(cfg, "match", "uges") or "uges"
    return None


def matched_values(cfg: Any, run_dir_of: Callable[[str], Path]) -> dict[str, Any]:
    """What a matched control takes from its target run, as ``config.json`` records it.

    ``{"matched_share": x}`` for ``ratio`` with ``match:``, ``{"matched_expert_batches": n}``
    for ``shuffled`` and ``schedule``, ``{}`` for every other sampler. Recorded so that a control whose
    target was trained again since (another rule, another share) is recognised as stale
    instead of being kept.

    Raises:
        UgesError: the target run has no decisions log yet.
    """
    target = matched_target(cfg)
    if target is None:
        return {}
    if cfg.sampler == "ratio":
        return {"matched_share": matched_share(_matched_log(target, run_dir_of, "--sampler ratio"))}
    log = _matched_log(target, run_dir_of, f"--sampler {cfg.sampler}")
    return {"matched_expert_batches": matched_expert_batches(log, int(cfg.steps))}


def build_sampler(cfg: Any, soa: np.ndarray, expert: np.ndarray, *, episode_of: np.ndarray | None = None,
                  rewards: np.ndarray | None = None, episode_success: Sequence[bool | None] | None = None,
                  run_dir_of: Callable[[str], Path] | None = None) -> Sampler:
    """The sampler of a resolved train config.

    Args:
        cfg: the train config (sampler, seed, batch_size, steps, n_critics, threshold, ...).
        soa, expert: the pools' transition indices.
        episode_of, rewards: per-transition episode index and reward (``return-weighted``,
            ``failures-removed``).
        episode_success: per-episode success, None where not recorded (``failures-removed``).
        run_dir_of: sampler name -> the training run folder of that sampler on the
            same dataset and seed (``ratio`` with ``match:``, ``shuffled``, ``schedule``).

    Raises:
        UsageError: bad options. UgesError: the run to match has no decisions log yet.
    """
    name = cfg.sampler
    kw: dict[str, Any] = {"n_critics": cfg.n_critics}
    ratio = parse_expert_ratio(cfg.expert_ratio)
    if name == "ratio" and isinstance(ratio, str):
        if run_dir_of is None:
            raise UsageError(f"--expert-ratio match:{ratio} needs the {ratio} run of the same dataset and seed")
        ratio = matched_share(_matched_log(ratio, run_dir_of, "--sampler ratio"))
    if name in EXPERT_BATCH_CONTROLS:
        target = matched_target(cfg)
        if run_dir_of is None:
            raise UsageError(f"--sampler {name} needs the {target} run of the same dataset and seed")
        kw["total_steps"] = int(cfg.steps)
        kw["n_expert_batches"] = matched_expert_batches(_matched_log(target, run_dir_of, f"--sampler {name}"),
                                                        int(cfg.steps))
        if name == "schedule":
            kw["schedule"] = getattr(cfg, "schedule", "decaying")
    if name == "failures-removed":
        if episode_of is None or episode_success is None:
            raise UsageError("--sampler failures-removed needs the dataset's episodes and their success")
        kw.update(episode_of=episode_of, episode_success=episode_success)
    if name == "return-weighted":
        if episode_of is None or rewards is None:
            raise UsageError("--sampler return-weighted needs the dataset's episodes and rewards")
        kw["probabilities"] = return_weights(episode_of, rewards, getattr(cfg, "rw_temperature", 0.1))
    if name == "uncertainty-weighted":
        kw.update(uw_temperature=getattr(cfg, "uw_temperature", 1.0), expert_floor=getattr(cfg, "expert_floor", 0.1),
                  uw_refresh_every=getattr(cfg, "uw_refresh_every", 100))
    return make_sampler(name, soa, expert, cfg.batch_size, cfg.seed, threshold=threshold_of(cfg),
                        expert_ratio=ratio if isinstance(ratio, float) else 0.5, **kw)
