"""Which learner trains on a dataset, and building it from a resolved train config.

The train and eval commands both need this (eval rebuilds the learner of a
checkpoint), so it lives here rather than in either command.
"""

from __future__ import annotations

from typing import Any

from uges_cli.errors import UsageError


def algo_for(action_space) -> str:
    """The learner for an action space: ``discrete-cql`` (Discrete) or ``cql-sac`` (1-D Box)."""
    if hasattr(action_space, "n"):
        return "discrete-cql"
    shape = getattr(action_space, "shape", None)
    if hasattr(action_space, "low") and shape is not None and len(shape) == 1:
        return "cql-sac"
    raise UsageError(f"uges trains on Discrete or 1-D Box actions, not {action_space}")


def make_learner(cfg: Any, obs_shape: tuple[int, ...], action_space):
    """The learner of a resolved train config (``algo`` decided, learner defaults filled).

    Args:
        cfg: a resolved ``TrainConfig`` (any object with its fields).
        obs_shape: shape of one observation.
        action_space: the dataset's action space.
    """
    if cfg.algo == "bc":
        from uges_cli.algos.bc import BCConfig, BehaviourCloning

        if len(obs_shape) != 1:
            raise UsageError(f"bc trains on state vectors; these observations have shape {obs_shape}")
        bc = BCConfig(hidden_sizes=tuple(cfg.hidden), lr=cfg.lr, seed=cfg.seed, device=cfg.device)
        if hasattr(action_space, "n"):
            return BehaviourCloning(obs_shape[0], n_actions=int(action_space.n), config=bc)
        return BehaviourCloning(obs_shape[0], low=action_space.low, high=action_space.high, config=bc)
    if cfg.algo == "discrete-cql":
        from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner

        return DiscreteCQLLearner(obs_shape, int(action_space.n), DiscreteCQLConfig(
            n_critics=cfg.n_critics, n_quantiles=cfg.n_quantiles, lr=cfg.lr, gamma=cfg.gamma,
            alpha=cfg.alpha, target_update_interval=cfg.target_update_interval, hidden_sizes=tuple(cfg.hidden),
            precision=cfg.precision, seed=cfg.seed, device=cfg.device))
    from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner

    if len(obs_shape) != 1:
        raise UsageError(f"cql-sac trains on state vectors; these observations have shape {obs_shape}")
    return CQLSACLearner(obs_shape[0], action_space.low, action_space.high, CQLSACConfig(
        n_critics=cfg.n_critics, hidden_sizes=tuple(cfg.hidden), actor_lr=cfg.actor_lr, critic_lr=cfg.lr,
        alpha_lr=1e-4 if cfg.auto_alpha else 0.0, alpha_threshold=cfg.alpha_threshold,
        conservative_weight=cfg.alpha, n_action_samples=cfg.n_action_samples, gamma=cfg.gamma,
        actor_reduction=cfg.actor_reduction, bc_steps=cfg.actor_bc_steps, precision=cfg.precision, seed=cfg.seed,
        device=cfg.device))
