"""Learning algorithms: loss functions of tensors, and learners that own networks."""

from uges_cli.algos.cql import (
    DiscreteCQLConfig,
    DiscreteCQLLearner,
    discrete_cql_penalty,
    ensemble_sigma,
)
from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner, continuous_cql_gap, reduce_ensemble
from uges_cli.algos.qrdqn import (
    gather_action_quantiles,
    gather_actions,
    q_values,
    qr_targets,
    quantile_huber_loss,
    quantile_midpoints,
)

__all__ = [
    "CQLSACConfig",
    "CQLSACLearner",
    "continuous_cql_gap",
    "reduce_ensemble",
    "DiscreteCQLConfig",
    "DiscreteCQLLearner",
    "discrete_cql_penalty",
    "ensemble_sigma",
    "gather_action_quantiles",
    "gather_actions",
    "q_values",
    "qr_targets",
    "quantile_huber_loss",
    "quantile_midpoints",
]
